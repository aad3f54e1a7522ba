"""`mocpp grid`: the candidate-waypoint grid's count and spacing (and the points with --out)."""

from __future__ import annotations

from mocpp_app.commands.common import add_settings_options, add_structure_option, emit_json, problem_from_args


def register(sub) -> None:
    p = sub.add_parser("grid", help="build the candidate-waypoint grid")
    add_structure_option(p)
    add_settings_options(p)
    p.add_argument("--out", help="write the grid (with its points) to this JSON file")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    problem = problem_from_args(args, workers=1)
    data = problem.grid.describe()
    if args.out:
        data["points"] = [[round(float(v), 4) for v in p] for p in problem.grid.points]
    emit_json(args, data)
    return 0
