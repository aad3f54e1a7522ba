"""`mocpp refine RUN.json --plan-id K [--max-seconds S] [--all-front] --out RUN2.json`: improve plans of
a run (lower energy, coverage score no worse; planners/refine.py) and write them as a run file.

The problem is rebuilt from the run's recorded structure (a bundled name, or the mesh given with
`--structure`, checked against the recorded sha256) and settings, so the refined scores are comparable
with the source's. Each refined plan records the id it came from (`refined_from`).
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mocpp_app.commands.common import note
from mocpp_app.coverage.engine import ENGINE_CHOICES
from mocpp_app.errors import MocppError


def register(sub) -> None:
    p = sub.add_parser("refine", help="refine plans of a run file (lower energy, same coverage)")
    p.add_argument("run_file", metavar="RUN.json")
    p.add_argument("--plan-id", type=int, metavar="K", help="the plan to refine (its id in the run file)")
    p.add_argument("--all-front", action="store_true", help="refine every plan on the run's front")
    p.add_argument(
        "--max-seconds",
        type=float,
        default=60.0,
        metavar="S",
        help="wall-time budget of the whole command's search (shared by the plans; default 60)",
    )
    p.add_argument("--max-evaluations", type=int, default=None, metavar="N", help="candidate plans per plan")
    p.add_argument("--out", required=True, metavar="RUN2.json", help="run file to write")
    p.add_argument(
        "--structure",
        metavar="S",
        help="the run's structure (default: its recorded name; give the mesh path for a mesh file)",
    )
    p.add_argument("--engine", default="auto", choices=ENGINE_CHOICES, help="coverage engine")
    p.add_argument("--workers", type=int, default=None, help="coverage worker processes")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _problem(doc: dict[str, Any], args):
    from mocpp_app.coverage.service import default_workers
    from mocpp_app.geometry.structure import load_structure, recorded_reading
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.settings import ModelSettings

    recorded = doc["structure"]
    structure = load_structure(args.structure or recorded["name"], **recorded_reading(recorded))
    if structure.sha256.lower() != recorded["sha256"].lower():
        raise MocppError(
            f"{args.run_file}: the run was made on a mesh with sha256 {recorded['sha256'][:12]}..., "
            f"{args.structure or recorded['name']} has {structure.sha256[:12]}... (give the run's mesh "
            "with --structure)"
        )
    settings = ModelSettings.from_dict(doc["settings"])
    n = args.workers if args.workers is not None else default_workers(args.engine)
    if n < 1:
        raise MocppError(f"--workers must be at least 1, got {n}")
    return InspectionProblem(structure, settings, engine=args.engine, workers=n)


def run(args) -> int:
    from mocpp_app.commands.common import CancelOnSignal
    from mocpp_app.planners.base import PlannerResult, PlanRecord, Progress, Termination
    from mocpp_app.planners.refine import refine_plan
    from mocpp_app.planners.runner import result_hypervolume
    from mocpp_app.runs import plan_points, read_run_file, run_to_dict, show_path, write_json_with_fallback

    if args.plan_id is None and not args.all_front:
        raise MocppError("give --plan-id K (the plan to refine) or --all-front")
    if args.max_seconds is not None and not (args.max_seconds >= 0):
        raise MocppError(f"--max-seconds must be a number >= 0, got {args.max_seconds}")
    if args.max_evaluations is not None and args.max_evaluations < 1:
        raise MocppError(f"--max-evaluations must be at least 1, got {args.max_evaluations}")
    out = Path(args.out)  # checked (and locked) before the command runs: cli.main, prepare_outputs
    doc = read_run_file(args.run_file)
    plans = doc["plans"]
    if args.all_front:
        chosen = [p for p in plans if p.get("nondominated")]
        if args.plan_id is not None:
            chosen = [p for p in plans if p["id"] == args.plan_id] + [
                p for p in chosen if p["id"] != args.plan_id
            ]
        if not chosen:
            raise MocppError(f"{args.run_file}: no plan is marked on the front")
    else:
        chosen = [p for p in plans if p["id"] == args.plan_id]
        if not chosen:
            ids = [p["id"] for p in plans]
            span = f"{min(ids)}..{max(ids)}" if ids else "none"
            raise MocppError(f"{args.run_file}: no plan with id {args.plan_id} (ids {span})")
    for p in chosen:
        if len(p["waypoints"]) < 2:
            raise MocppError(f"{args.run_file}: plan {p['id']} has fewer than two waypoints")

    started = time.monotonic()
    source = doc["planner"]
    records, infos, history = [], [], []
    cancel = Termination().cancel

    def on_signal(signum: int) -> None:
        cancel.set()
        note(args, f"{signal.Signals(signum).name}: stopping the search and writing the run file")

    with CancelOnSignal(on_signal) as interrupted, _problem(doc, args) as problem:
        for n, plan in enumerate(chosen):
            left = None
            if args.max_seconds is not None:
                spent = time.monotonic() - started
                left = max(0.0, (args.max_seconds - spent) / (len(chosen) - n))

            def say(step, pid=plan["id"], last=[0.0]) -> None:  # noqa: B006 (last line's time)
                if time.monotonic() - last[0] >= 1.0:
                    last[0] = time.monotonic()
                    note(
                        args,
                        f"plan {pid}: {step.moves} moves, energy {step.energy:.4f}, coverage score "
                        f"{step.coverage_score:.6f}, {step.evaluations} candidates, "
                        f"{step.elapsed_s:.1f} s",
                    )

            res = refine_plan(
                problem,
                plan_points(problem, plan),
                max_seconds=left,
                callback=say,
                max_evaluations=args.max_evaluations,
                cancel=cancel,
            )
            note(
                args,
                f"plan {plan['id']}: energy {res.start_energy:.4f} -> {res.energy:.4f}, coverage score "
                f"{res.start_coverage_score:.6f} -> {res.coverage_score:.6f} ({res.stopped})",
            )
            records.append(PlanRecord(res.waypoints, None, res.coverage_score, res.energy, res.collisions))
            infos.append({"refined_from": plan["id"], **res.to_dict()})
            if cancel.is_set():
                break
        elapsed = time.monotonic() - started
        obj = np.array([r.objectives for r in records], dtype=float).reshape(-1, 2)
        result = PlannerResult(
            planner="refine",
            params={
                "source": str(args.run_file),
                "source_planner": source["name"],
                "source_params": source.get("params", {}),
                "plan_ids": [p["id"] for p in chosen[: len(records)]],
                "max_seconds": args.max_seconds,
                "max_evaluations": args.max_evaluations,
            },
            seed=source.get("seed") or 0,
            plans=records,
            history=history,
            evaluations=sum(i["evaluations"] for i in infos),
            runtime_s=elapsed,
            cancelled=cancel.is_set(),
            extra={"refined": infos},
        )
        ref, hv = result_hypervolume(problem, result)
        result.history.append(
            Progress(len(records), result.evaluations, elapsed, obj, obj[result.nondominated()], hv)
        )
        run_doc = run_to_dict(problem, result, ref, hv)
        for plan_dict, info in zip(run_doc["plans"], infos):
            plan_dict["refined_from"] = info["refined_from"]
        written, error = write_json_with_fallback(out, run_doc)
    if error:
        print(f"mocpp: error: {error}; the refined run is kept in {show_path(written)}", file=sys.stderr)
        return 2
    first, last = infos[0], records[0]
    e0 = first["start"][1]
    what = (
        f"plan {first['refined_from']}"
        if len(records) == 1
        else f"{len(records)} plans (first: {first['refined_from']})"
    )
    change = 100.0 * (last.energy - e0) / e0 if e0 > 0 else 0.0
    sys.stdout.write(
        f"refined {what} of {Path(args.run_file).name}: energy {e0:.4f} -> {last.energy:.4f} "
        f"({change:+.1f} %), "
        f"coverage score {first['start'][0]:.6f} -> {last.coverage_score:.6f}, "
        f"{sum(sum(i['moves'].values()) for i in infos)} moves, {result.evaluations} candidates, "
        f"hypervolume {hv:.4f}, {elapsed:.1f} s{' (cancelled)' if result.cancelled else ''} -> {out}\n"
    )
    return interrupted.exit_code if interrupted.fired else 0
