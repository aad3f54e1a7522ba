"""`mocpp evaluate`: scores of a plan file (or any JSON with "waypoints": [[x, y, z], ...])."""

from __future__ import annotations

from mocpp_app.commands.common import add_settings_options, add_structure_option, emit_json, problem_from_args
from mocpp_app.runs import read_json, waypoints_from_json


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="score a plan: coverage score, energy, collisions")
    add_structure_option(p)
    p.add_argument("plan", metavar="PLAN.json")
    add_settings_options(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    points = waypoints_from_json(read_json(args.plan, "plan file"), args.plan)
    with problem_from_args(args, workers=1) as problem:
        emit_json(args, problem.evaluate(points).to_dict())
    return 0
