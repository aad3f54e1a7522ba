"""`mocpp experiment`: independent runs of several treatments, resumable, locally or on Dask."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from mocpp_app.commands.common import (
    CancelOnSignal,
    add_planner_params,
    add_settings_options,
    add_structure_option,
    int_at_least,
    note,
    problem_from_args,
)
from mocpp_app.errors import MocppError

DEFAULT_TREATMENTS = "nsga2-seeded,nsga2,moead,circling,sampling"


def register(sub) -> None:
    from mocpp_app.planners import load_planners

    p = sub.add_parser(
        "experiment",
        help="run treatments many times (resumable) for `mocpp report`",
        description=(
            "Runs every treatment --runs times; run i uses seed --seed + i. Each run is written to "
            "DIR/runs/<treatment>/<i>.json; rerunning the command skips finished runs."
        ),
    )
    add_structure_option(p)
    p.add_argument(
        "--treatments",
        default=DEFAULT_TREATMENTS,
        help="comma-separated: planner, planner-seeded or planner[param=value,...] "
        f"(default {DEFAULT_TREATMENTS})",
    )
    p.add_argument(
        "--runs", type=int_at_least(1, 100000), default=20, help="independent runs per treatment (default 20)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="experiment folder (created or resumed)")
    p.add_argument(
        "--set",
        dest="sweeps",
        action="append",
        default=[],
        metavar="PLANNER.PARAM=V1,V2",
        help="sweep a parameter: each value makes its own treatment, e.g. moead.neighbourhood=10,20,40",
    )
    p.add_argument(
        "--seed", type=int_at_least(0), default=0, help="seed of run 0; run i uses seed + i (default 0)"
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="send the runs to an existing dask.distributed scheduler, e.g. tcp://host:8786",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_settings_options(p)
    for action in p._actions:
        if action.dest == "workers":
            action.help = (
                "runs in parallel in a local process pool, each with one coverage worker "
                "(default 1: one run at a time, coverage on all cores)"
            )
    add_planner_params(p, load_planners())
    p.set_defaults(func=run, out_kind="dir", use_proxy=True)  # each run plans on a proxy above the budget


def run(args) -> int:
    """SIGTERM and SIGHUP end the experiment as Ctrl-C does (exit 128 + signum): finished runs are
    already on disk and rerunning the same command resumes."""
    with CancelOnSignal():
        return _run(args)


def _run(args) -> int:
    from mocpp_app.analysis.experiment import (
        Experiment,
        describe_plan,
        expand_sweeps,
        parse_treatment,
        prepare,
        run_experiment,
        split_list,
    )
    from mocpp_app.analysis.hypervolume import reference_point
    from mocpp_app.planners import load_planners

    if args.runs < 1:
        raise MocppError(f"--runs must be at least 1, got {args.runs}")
    if args.workers is not None and args.workers < 1:
        raise MocppError(f"--workers must be at least 1, got {args.workers}")
    if args.dask and args.workers:
        raise MocppError("give either --workers (local processes) or --dask (a cluster), not both")
    overrides = {}
    for cls in load_planners().values():
        for prm in cls.params:
            value = getattr(args, f"param_{prm.name}", None)
            if value is not None:
                overrides[prm.name] = value
    specs = split_list(args.treatments)
    if not specs:
        raise MocppError("--treatments is empty")
    treatments = expand_sweeps([parse_treatment(s, overrides) for s in specs], args.sweeps)

    processes = args.workers or 1
    parallel = bool(args.dask) or processes > 1
    problem = problem_from_args(args, workers=1 if parallel else None)
    structure = args.structure
    if Path(structure).suffix and Path(structure).exists():
        structure = str(Path(structure).resolve())
    exp = Experiment(
        out=Path(args.out),
        structure=structure,
        settings=problem.settings.to_dict(),
        treatments=treatments,
        runs=args.runs,
        base_seed=args.seed,
        engine=args.engine,
        reference_point=None,
        structure_info=problem.structure.describe(),
        decimate=None if problem.proxy is None else _target(args, problem.structure.triangles),
    )
    exp.reference_point = tuple(float(v) for v in reference_point(problem))
    exp = prepare(exp)
    where = f"Dask at {args.dask}" if args.dask else f"{processes} local process(es)"
    note(args, f"experiment {args.out}: {describe_plan(treatments, args.runs)} on {where}")
    note(args, f"reference point ({exp.reference_point[0]:.4g}, {exp.reference_point[1]:.4g})")

    t0 = time.monotonic()
    state: dict = {"ran": 0, "skipped": 0, "failed": 0, "bar": None}

    def run_progress(job):
        """A bar for the run going on in this process (serial runs); closed when it finishes."""
        from mocpp_app.commands.progress import PlanProgressBar

        if args.quiet:
            return None
        state["bar"] = PlanProgressBar(f"{job.treatment} #{job.index}", leave=False)
        return state["bar"]

    def progress(done: int, total: int, outcome) -> None:
        if state["bar"] is not None:
            state["bar"].close()
            state["bar"] = None
        key = "skipped" if outcome.skipped else ("failed" if outcome.error else "ran")
        state[key] += 1
        if outcome.skipped and done < total:
            return  # one line for the skipped batch, when the first real run finishes
        elapsed = time.monotonic() - t0
        left = total - done
        eta = elapsed / state["ran"] * left if state["ran"] and left else 0.0
        what = (
            "skipped"
            if outcome.skipped
            else (f"FAILED: {outcome.error}" if outcome.error else f"done in {outcome.runtime_s or 0:.1f} s")
        )
        bar = _bar(done / total)
        note(
            args,
            f"{bar} {done}/{total} runs  {outcome.job.treatment} #{outcome.job.index} {what}  "
            f"({state['skipped']} skipped, {state['failed']} failed; elapsed {_hms(elapsed)}, "
            f"eta {_hms(eta)})",
        )

    try:
        run_experiment(
            exp,
            processes=processes,
            dask_address=args.dask,
            inner_workers=problem.visibility.workers,
            progress=progress,
            problem=None if parallel else problem,
            run_progress=run_progress,
        )
    finally:
        if state["bar"] is not None:
            state["bar"].close()
        problem.close()
    elapsed = time.monotonic() - t0
    print(
        f"experiment {args.out}: {state['ran']} run(s) made, {state['skipped']} already there, "
        f"{state['failed']} failed, in {_hms(elapsed)}; next: mocpp report {args.out}"
    )
    if state["failed"]:
        print(
            f"mocpp: {state['failed']} run(s) failed; run the same command again to retry them",
            file=sys.stderr,
        )
        return 1
    return 0


def _target(args, triangles: int) -> int | None:
    """The proxy size the runs plan on (--decimate N, --no-decimate, else the automatic one)."""
    from mocpp_app.geometry.proxy import proxy_target

    return proxy_target(triangles, args.decimate, args.no_decimate)


def _bar(frac: float, width: int = 20) -> str:
    n = int(round(frac * width))
    return "[" + "#" * n + "." * (width - n) + "]"


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
