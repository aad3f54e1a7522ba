"""`mocpp bench sampling`: the sampling planner's sweep over f, with per-f cost and quality figures.

Per f: Sobol samples, AddMissingView attempts, edges evaluated and frames rendered for it, roadmap
size, IP size, roadmap time (and its coverage-engine part), IP time and CBC's own time, the IP tour's
energy and what refinement made of it (evaluations, frames, time and its coverage-engine part),
achieved coverage (and whether f was reachable against the structure's reachable coverage); then
where the starts' time went (coverage engine, IP, the rest), the sweep's wall time, the front's
hypervolume at the structure's reference point, and the guarantee check (achieved coverage >= f for
every f, or f reported unreachable).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mocpp_app.commands.common import (
    add_settings_options,
    add_structure_option,
    finite_float,
    int_at_least,
    problem_from_args,
)


def register(bsub) -> None:
    p = bsub.add_parser("sampling", help="sampling planner sweep over f: time, sizes, coverage per f, HV")
    add_structure_option(p)
    p.add_argument("--starts", type=int_at_least(1), default=1, help="random starts (default 1)")
    p.add_argument("--f", default=None, help="targets, comma separated (default: 11 in [0.1, f_max])")
    p.add_argument(
        "--f-max",
        type=finite_float(0.0, 1.0, low_open=True),
        default=None,
        help="largest target (default: reachable coverage)",
    )
    p.add_argument("--k", type=int_at_least(1), default=None, help="roadmap neighbours per sample")
    p.add_argument(
        "--ip-time-limit",
        type=finite_float(0.0, low_open=True),
        default=None,
        help="seconds per integer program",
    )
    p.add_argument(
        "--parallel", type=int_at_least(0), default=None, help="processes running starts (0: per core)"
    )
    p.add_argument(
        "--versus-serial",
        action="store_true",
        help="also run the same starts one after another in this run: the speed-up, and whether the "
        "plans are identical",
    )
    p.add_argument(
        "--ip-max-nodes", type=int_at_least(0), default=None, help="branch-and-bound nodes per CBC solve"
    )
    p.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="refine each plan with the local search (default: on)",
    )
    p.add_argument(
        "--refine-evaluations",
        type=int_at_least(0),
        default=None,
        help="candidate plans the refinement scores per start (default 400)",
    )
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--out", help="also write the run file here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_settings_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.runner import execute
    from mocpp_app.runs import write_json_atomic

    params: dict = {"starts": args.starts}
    if args.f:
        params["f"] = args.f
    if args.f_max is not None:
        params["f_max"] = args.f_max
    if args.k is not None:
        params["k"] = args.k
    if args.ip_time_limit is not None:
        params["ip_time_limit"] = args.ip_time_limit
    if args.parallel is not None:
        params["parallel"] = args.parallel
    if args.ip_max_nodes is not None:
        params["ip_max_nodes"] = args.ip_max_nodes
    if args.refine is not None:
        params["refine"] = args.refine
    if args.refine_evaluations is not None:
        params["refine_evaluations"] = args.refine_evaluations
    with problem_from_args(args) as problem:
        from mocpp_app.coverage.reachable import reachable

        t = time.perf_counter()
        reach_info = reachable(problem)
        reach, reach_s = reach_info.fraction, time.perf_counter() - t
        t0 = time.perf_counter()
        with PlanProgressBar(f"bench sampling {problem.structure.name}", args.quiet) as bar:
            result, doc = execute(problem, "sampling", params, args.seed, Termination(), bar)
        wall = time.perf_counter() - t0
        versus = None
        if args.versus_serial:
            t1 = time.perf_counter()
            with PlanProgressBar(f"bench sampling {problem.structure.name} in turn", args.quiet) as bar:
                serial, _ = execute(
                    problem, "sampling", {**params, "parallel": 1}, args.seed, Termination(), bar
                )
            versus = (serial, time.perf_counter() - t1)
        if args.out:
            write_json_atomic(args.out, doc)
        lines = [
            f"structure {problem.structure.name} triangles {problem.structure.triangles}",
            f"model resolution {problem.settings.resolution} engine {problem.visibility.engine_name}"
            f" workers {problem.visibility.workers}",
        ]
        how = (
            "loaded"
            if "loaded_from" in reach_info.stats
            else f"computed, {reach_info.stats['frames']} frames"
        )
        lines.append(f"reachable_coverage {reach:.4f} ({how} in {reach_s:.1f} s)")
        lines.append(
            "start f reachable achieved energy tour_energy waypoints sobol missing edges frames roadmap_V "
            "roadmap_E ip_vars ip_cons ip_rows ip_cuts ip_optimal roadmap_s coverage_s ip_s cbc_s "
            "refine_evals refine_frames refine_s refine_coverage_s plan_s"
        )
        ok = True
        for r in result.extra["per_f"]:
            refined = r["refine"] or {}
            lines.append(
                f"{r['start']} {r['f']:.4f} {'yes' if r['reachable'] else 'NO'} {r['achieved_coverage']:.4f}"
                f" {r['energy']:.2f} {r['tour_energy']:.2f} {r['waypoints']} {r['sobol_samples']}"
                f" {r['missing_attempts']} {r['new_edge_evaluations']} {r['frames']} {r['roadmap_vertices']}"
                f" {r['roadmap_edges']} {r['ip_variables']} {r['ip_constraints']} {r['ip_cover_rows']}"
                f" {r['ip_cuts']} {'yes' if r['ip_optimal'] else 'reused' if r['ip_reused'] else 'no'}"
                f" {r['roadmap_s']:.1f} {r['coverage_s']:.1f} {r['ip_s']:.1f} {r['ip_cbc_s']:.1f}"
                f" {0 if refined.get('reused') else refined.get('evaluations', 0)} {r['refine_frames']}"
                f" {r['refine_s']:.1f} {r['refine_coverage_s']:.1f} {r['solve_s']:.1f}"
            )
            ok &= r["achieved_coverage"] >= r["f"] - 1e-9 or not r["reachable"]
        for msg in result.extra["unreachable"]:
            lines.append(f"unreachable: {msg}")
        full = [r for r in result.extra["per_f"] if r["f"] >= 0.999]
        for r in full:
            lines.append(
                f"f=1.0 start {r['start']}: coverage {r['achieved_coverage']:.4f} energy {r['energy']:.2f}"
                f" (tour {r['tour_energy']:.2f}; target coverage >= 0.995, energy <= 40; published 35.2-45.1"
                " on the sphere)"
            )
        if len(full) > 1:
            cov = np.array([r["achieved_coverage"] for r in full])
            energy = np.array([r["energy"] for r in full])
            ok_e = energy[cov >= 0.995]
            lines.append(
                f"f=1.0 over {len(full)} starts: energy min {energy.min():.2f} median {np.median(energy):.2f}"
                f" max {energy.max():.2f}; coverage min {cov.min():.4f} median {np.median(cov):.4f};"
                f" best with coverage >= 0.995: {ok_e.min() if len(ok_e) else float('nan'):.2f};"
                f" tour (before refinement) median {np.median([r['tour_energy'] for r in full]):.2f}"
            )
        lines += _beside_the_paper(problem.structure.name, result)
        lines.append(_time_line(result.extra["per_f"]))
        lines += [
            f"plans {len(result.plans)} on_front {int(result.nondominated().sum())}",
            f"sweep_wall_s {wall:.1f} (per start {wall / max(args.starts, 1):.1f};"
            f" {result.extra['parallel']} start process(es))",
            *(_versus_lines(result, wall, *versus) if versus is not None else []),
            f"edges_computed {problem.visibility.edges_computed} coverage_s {problem.visibility.seconds:.1f}",
            f"reference_point {doc['reference_point'][0]:.2f} {doc['reference_point'][1]:.3f}",
            f"hypervolume {doc['hypervolume']:.4f}",
            f"guarantee {'ok' if ok else 'VIOLATED'} (achieved >= f, or f reported unreachable)",
        ]
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


def _beside_the_paper(structure: str, result) -> list[str]:
    """Per sample plan the paper publishes for the sampling planner on this structure, the cheapest
    plan of ours at that coverage score (scores rounded to two decimals, as the paper prints them)."""
    from mocpp_app.analysis.report import PUBLISHED_SAMPLES, SAMPLE_ROUNDING

    ours = [(p.coverage_score, p.energy) for p in result.plans if p.collisions == 0]
    lines = []
    for score, energy in PUBLISHED_SAMPLES.get(structure, {}).get("sampling", ()):
        at = [e for c, e in ours if c <= score + SAMPLE_ROUNDING - 1e-9]
        best = min((c for c, _ in ours), default=float("nan"))
        mine = f"energy {min(at):.2f}" if at else f"none (our best coverage score {best:.3f})"
        lines.append(
            f"published sampling plan ({score:.2f}, {energy:g}): ours at coverage score {score:.2f}: {mine}"
        )
    return lines


def _time_line(reports: list[dict]) -> str:
    """Where the starts' time went, summed over plans (seconds in the process that ran the start):
    rendering (roadmap and refinement), the IP (CBC's own part), and the rest (Python)."""
    total = sum(r["solve_s"] for r in reports)
    render = sum(r["coverage_s"] + r["refine_coverage_s"] for r in reports)
    ip = sum(r["ip_s"] for r in reports)
    cbc = sum(r["ip_cbc_s"] for r in reports)
    rest = total - render - ip
    share = 100.0 / max(total, 1e-9)
    return (
        f"time_in_starts_s {total:.1f}: coverage engine {render:.1f} ({render * share:.0f}%),"
        f" IP {ip:.1f} ({ip * share:.0f}%; CBC {cbc:.1f}), other {rest:.1f} ({rest * share:.0f}%;"
        " roadmap Python, refinement ranking, tours)"
    )


def _versus_lines(parallel, wall: float, serial, serial_wall: float) -> list[str]:
    """The parallel run against the same starts one after another: speed-up, identical plans."""
    same = len(parallel.plans) == len(serial.plans) and all(
        np.array_equal(a.waypoints, b.waypoints) and a.energy == b.energy
        for a, b in zip(parallel.plans, serial.plans)
    )
    limited = sum(r["ip_time_limited"] for r in parallel.extra["per_f"] + serial.extra["per_f"])
    return [
        f"in_turn_wall_s {serial_wall:.1f} parallel_wall_s {wall:.1f}"
        f" speedup {serial_wall / max(wall, 1e-9):.2f}x ({parallel.extra['parallel']} start processes;"
        " target >= 1.6x on 20 starts)",
        f"plans identical {'yes' if same else 'NO'} ({len(parallel.plans)} plans;"
        f" IPs stopped by the wall-time backstop: {limited})",
    ]
