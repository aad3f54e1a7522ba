"""`mocpp export RUN.json --plan-id K --out plan.json`: one plan of a run file as a plan file."""

from __future__ import annotations

from mocpp_app.commands.common import emit_json
from mocpp_app.errors import MocppError
from mocpp_app.runs import RUN_FORMAT, plan_file, read_json


def register(sub) -> None:
    p = sub.add_parser("export", help="write one plan of a run file as a mocpp-plan/1 file")
    p.add_argument("run_file", metavar="RUN.json")
    p.add_argument("--plan-id", type=int, required=True, metavar="K", help="the plan's id in the run file")
    p.add_argument("--out", help="plan file to write (default: print to stdout)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    doc = read_json(args.run_file, "run file")
    if doc.get("format") != RUN_FORMAT:
        raise MocppError(f"{args.run_file}: not a {RUN_FORMAT} run file")
    plans = doc.get("plans")
    if not isinstance(plans, list):
        raise MocppError(f'{args.run_file}: has no "plans" list')
    match = [p for p in plans if isinstance(p, dict) and p.get("id") == args.plan_id]
    if not match:
        ids = [p.get("id") for p in plans if isinstance(p, dict)]
        span = f"{min(ids)}..{max(ids)}" if ids else "none"
        raise MocppError(f"{args.run_file}: no plan with id {args.plan_id} (ids {span})")
    planner = (doc.get("planner") or {}).get("name", "unknown")
    try:
        emit_json(args, plan_file(doc, match[0], planner))
    except (KeyError, TypeError, ValueError) as exc:
        raise MocppError(f"{args.run_file}: plan {args.plan_id} is incomplete ({exc})") from None
    return 0
