"""`mocpp grid`: the candidate-waypoint grid's count and spacing (and the points with --out)."""

from __future__ import annotations

from mocpp_app.commands.common import (
    add_settings_options,
    add_structure_option,
    emit_json,
    note,
    problem_from_args,
)
from mocpp_app.errors import MocppError


def register(sub) -> None:
    p = sub.add_parser("grid", help="build the candidate-waypoint grid")
    add_structure_option(p)
    add_settings_options(p)
    p.add_argument("--out", help="write the grid (with its points) to this JSON file")
    p.add_argument(
        "--reachable",
        action="store_true",
        help="also compute reachable_coverage: the area fraction both cameras see from some candidate "
        "waypoint at some heading (slow the first time, then cached)",
    )
    p.add_argument(
        "--exact-reachable",
        action="store_true",
        help="with --reachable: every frame at full resolution (the reference; default: two passes, "
        "within 0.001 of it on the bundled structures)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.exact_reachable and not args.reachable:
        raise MocppError("--exact-reachable needs --reachable")
    with problem_from_args(args, workers=None if args.reachable else 1) as problem:
        data = problem.grid.describe()
        if args.reachable:
            from mocpp_app.coverage.reachable import reachable

            r = reachable(problem, exact=args.exact_reachable)
            fraction, mask = r.fraction, r.mask
            data["reachable_coverage"] = round(fraction, 6)
            data["reachable_method"] = r.stats.get("method", "")
            data["unreachable_triangles"] = int((~mask).sum())
            data["unreachable_area"] = round(float(problem.face_areas[~mask].sum()), 4)
        if args.out:
            data["points"] = [[round(float(v), 4) for v in p] for p in problem.grid.points]
    emit_json(args, data)
    if data["count"] < 2:
        note(args, "warning: the candidate grid is empty; no planner but sampling can run (lower --buffer)")
    return 0
