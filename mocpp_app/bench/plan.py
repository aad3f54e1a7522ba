"""`mocpp bench plan`: one full paper-parameter seeded NSGA-II run, with its cost and quality figures
(the planner's default operators, final refinement included, unless --mutation / --[no-]seed-spirals /
--operators published say otherwise).

Prints wall time, real evaluations, distinct edges computed, edge-cache hit rate, edges per second,
the final hypervolume and the circling front's hypervolume at the same reference point (and their
ratio), plus the best energy among plans with (near-)complete coverage. `--beside-published` then
runs the same planner and seed with `--operators published` on a fresh problem (no edges memoised)
and prints its wall time and the ratio of the two: the cost of the default operators, refinement
and repair, measured on the same host minutes apart.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mocpp_app.commands.common import (
    add_settings_options,
    add_structure_option,
    int_at_least,
    problem_from_args,
)
from mocpp_app.planners.operators import MUTATIONS

# Coverage-score levels at which the bench says the cheapest plan's energy.
ENERGY_LEVELS = (0.02, 0.05, 0.1, 0.2, 0.5)


def register(bsub) -> None:
    p = bsub.add_parser("plan", help="full seeded NSGA-II at paper parameters: time, evaluations, edges, HV")
    add_structure_option(p)
    p.add_argument("--planner", default="nsga2", choices=("nsga2", "moead"), help="evolutionary planner")
    p.add_argument(
        "--generations", type=int_at_least(1), default=400, help="generations (nsga2; default 400)"
    )
    p.add_argument(
        "--evaluations", type=int_at_least(1), default=3000, help="real evaluations (moead; default 3000)"
    )
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--no-seeded", dest="seeded", action="store_false", help="unseeded run")
    p.add_argument("--mutation", choices=MUTATIONS, help="mutation moves (default: the planner's)")
    p.add_argument(
        "--seed-spirals",
        action=argparse.BooleanOptionalAction,
        help="spiral sweeps in the seed pool (default: the planner's)",
    )
    p.add_argument(
        "--operators",
        choices=("declared", "published"),
        help="published: the paper's operators exactly, no refinement (default: the planner's)",
    )
    p.add_argument(
        "--beside-published",
        action="store_true",
        help="then the same run with --operators published on a fresh problem: its time, and the ratio",
    )
    p.add_argument(
        "--repeats",
        type=int_at_least(1),
        default=1,
        help="with --beside-published: time each of the two runs this many times, alternately, and"
        " compare the fastest of each (default 1)",
    )
    p.add_argument("--out", help="also write the run file here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_settings_options(p)
    p.set_defaults(func=run, use_proxy=True)  # plans on a proxy above the triangle budget


def run(args) -> int:
    from mocpp_app.analysis.hypervolume import (
        NEAR_COMPLETE_SCORE,
        hypervolume,
        near_complete_energy,
        reference_point,
    )
    from mocpp_app.bench._host import cpu_share_line, cpu_times, tree_cpu_seconds
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.runner import execute
    from mocpp_app.runs import show_path, write_json_with_fallback

    with problem_from_args(args) as problem:
        t0 = time.perf_counter()
        ref = reference_point(problem)
        t_ref = time.perf_counter() - t0
        params = {
            "seeded": args.seeded,
            "mutation": args.mutation,
            "seed_spirals": args.seed_spirals,
            "operators": args.operators,
        }
        params = {k: v for k, v in params.items() if v is not None}  # the rest: planner defaults
        if args.planner == "nsga2":
            params["generations"] = args.generations
        else:
            params["evaluations"] = args.evaluations
        t1, cpu0, tree0 = time.perf_counter(), cpu_times(), tree_cpu_seconds()
        with PlanProgressBar(f"bench {args.planner} {problem.structure.name}", args.quiet) as bar:
            result, doc = execute(problem, args.planner, params, args.seed, _termination(args), bar)
        wall, cpu1 = time.perf_counter() - t1, cpu_times()
        cpu_s = _since(tree0, tree_cpu_seconds())
        edges = problem.visibility.edges_computed
        hits, misses = problem.cache.hits, problem.cache.misses
        vis_s = problem.visibility.seconds
        frames = problem.visibility.frames_rendered
        # The circling front at the same reference point (its edges are cached by the seeding).
        _, circ_doc = execute(problem, "circling", {}, 0, Termination())
        circ = np.array([[p["coverage_score"], p["energy"]] for p in circ_doc["plans"]]).reshape(-1, 2)
        hv_circ = hypervolume(circ, ref)
        if args.out:  # the figures still print if the run file lands elsewhere
            written, error = write_json_with_fallback(args.out, doc)
            if error:
                print(f"mocpp: warning: {error}; the run is kept in {show_path(written)}", file=sys.stderr)
    first_wall, beside = wall, None
    if args.beside_published:
        beside = [_timed_run(args, {**params, "operators": "published"})]
        for _ in range(args.repeats - 1):  # alternately, so a slow spell of the host hits both
            again = _timed_run(args, params)
            wall = min(wall, again[0])
            cpu_s = None if cpu_s is None or again[1] is None else min(cpu_s, again[1])
            beside.append(_timed_run(args, {**params, "operators": "published"}))
    used = doc["planner"]["params"]
    best, best_circ = near_complete_energy(result.objectives()), near_complete_energy(circ)
    lines = [
        f"structure {problem.structure.name} grid {problem.grid.count}",
        f"model resolution {problem.settings.resolution} engine {problem.visibility.engine_name}",
        f"workers {problem.visibility.workers}",
        f"planner {args.planner} seeded {args.seeded} seed {args.seed}"
        f" generations {result.extra.get('generations', '-')}"
        f" mutation {used['mutation']} seed_spirals {used['seed_spirals']} refine {used.get('refine')}"
        f" repair {used.get('repair')}",
        f"wall_s {wall:.1f}",
        f"cpu_s {_seconds(cpu_s)} (this process and its coverage workers)",
        cpu_share_line(cpu0, cpu1) + " (steal: time the hypervisor gave to others)",
        f"reference_point_s {t_ref:.2f}",
        f"real_evaluations {result.evaluations}",
        f"distinct_edges_computed {edges}",
        f"cache_hit_rate {hits / max(hits + misses, 1):.3f} (hits {hits}, misses {misses})",
        f"edges_per_s {edges / max(vis_s, 1e-9):.2f}"
        f" (coverage time {vis_s:.1f} s, {vis_s / max(first_wall, 1e-9):.0%} of wall)",
        f"frames_rendered {frames} ({1000 * vis_s / max(frames, 1):.2f} ms/frame,"
        f" {frames / max(edges, 1):.1f} frames/edge)",
        f"reference_point {ref[0]:.2f} {ref[1]:.3f}",
        f"hypervolume {doc['hypervolume']:.4f}",
        f"circling_hypervolume {hv_circ:.4f}",
        f"hypervolume_ratio {doc['hypervolume'] / hv_circ if hv_circ else float('nan'):.4f}",
        f"best_energy_coverage_score_le_{NEAR_COMPLETE_SCORE} {best:.2f} (circling {best_circ:.2f})",
        # what a level of coverage costs (e.g. the same structure under two quality limits)
        "best_energy_at_coverage_score_le "
        + " ".join(f"{s:g}:{near_complete_energy(result.objectives(), s):.2f}" for s in ENERGY_LEVELS),
    ]
    refined = result.extra.get("refined") or []
    if refined:
        lines.append(
            f"refined_plans {len(refined)} refine_s {sum(r['elapsed_s'] for r in refined):.1f}"
            f" refine_evaluations {sum(r['evaluations'] for r in refined)}"
            f" refine_new_edges {sum(r['new_edges'] for r in refined)}"
            f" refine_screened {sum(r.get('screened', 0) for r in refined)}"
        )
        v = problem.visibility
        per_frame = 1000 * v.screen_seconds / max(v.screen_frames, 1)
        lines.append(
            f"screen_frames_rendered {v.screen_frames} ({per_frame:.2f} ms/frame, {v.screen_seconds:.1f} s:"
            " the refinement's coarse screen, not in the figures above)"
        )
    trimmed = result.extra.get("trimmed")
    if trimmed:
        lines.append(
            f"trimmed_plans {trimmed['added']} of {trimmed['candidates']} prefixes and suffixes"
            f" ({trimmed['scored']} scored, {trimmed['seconds']:.2f} s)"
        )
    if beside is not None:
        pub_wall, pub_best = min(b[0] for b in beside), beside[0][2]
        cpus = [b[1] for b in beside]
        pub_cpu = None if None in cpus else min(cpus)
        cpu_ratio = f"{cpu_s / pub_cpu:.2f}" if cpu_s is not None and pub_cpu else "unknown"
        lines += [
            f"repeats {args.repeats} (wall and CPU figures: the fastest of each run's repeats)",
            f"published_wall_s {pub_wall:.1f} (--operators published, same seed, fresh problem)",
            f"published_cpu_s {_seconds(pub_cpu)}",
            f"published_best_energy_coverage_score_le_{NEAR_COMPLETE_SCORE} {pub_best:.2f}",
            f"time_ratio {wall / max(pub_wall, 1e-9):.2f} (wall; this run / the published one)",
            f"cpu_ratio {cpu_ratio} (CPU time: holds when the host is loaded or stolen from)",
        ]
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


def _seconds(value: float | None) -> str:
    return "unknown" if value is None else f"{value:.2f}"


def _since(start: float | None, end: float | None) -> float | None:
    """CPU seconds between two tree_cpu_seconds() readings (None where /proc could not be read)."""
    return None if start is None or end is None else end - start


def _termination(args):
    """The run's limit: generations for NSGA-II, real evaluations for MOEA/D."""
    from mocpp_app.planners.base import Termination

    if args.planner == "nsga2":
        return Termination(max_generations=args.generations)
    return Termination(max_evaluations=args.evaluations)


def _timed_run(args, params: dict) -> tuple[float, float | None, float]:
    """(wall s, CPU s, near-complete energy) of a run with `params` on a fresh problem (its own edge
    memo and workers: nothing an earlier run computed is reused); the reference point is computed
    before the clock starts, as for the first run (it scores the sweeps)."""
    from mocpp_app.analysis.hypervolume import near_complete_energy, reference_point
    from mocpp_app.bench._host import tree_cpu_seconds
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.planners.runner import execute

    label = "published" if params.get("operators") == "published" else "again"
    with problem_from_args(args) as problem:
        reference_point(problem)
        t0, cpu0 = time.perf_counter(), tree_cpu_seconds()
        with PlanProgressBar(f"bench {args.planner} {problem.structure.name} {label}", args.quiet) as bar:
            result, _ = execute(problem, args.planner, params, args.seed, _termination(args), bar)
        wall, cpu = time.perf_counter() - t0, _since(cpu0, tree_cpu_seconds())
    return wall, cpu, near_complete_energy(result.objectives())
