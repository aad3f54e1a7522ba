"""`mocpp show RUN.json`: the plans of a run, one a line, id first, so a plan id can be picked
for `mocpp export` / `mocpp refine` without opening the JSON."""

from __future__ import annotations

import json
import sys

from mocpp_app.runs import read_run_file

SORT_KEYS = {
    "id": lambda p: p["id"],
    "energy": lambda p: (p["energy"], p["coverage_score"]),
    "coverage": lambda p: (p["coverage_score"], p["energy"]),
}
COLUMNS = ("id", "front", "coverage_score", "covered_%", "energy", "waypoints", "collisions")


def register(sub) -> None:
    p = sub.add_parser("show", help="list the plans of a run file (id, front, scores, waypoints)")
    p.add_argument("run_file", metavar="RUN.json")
    p.add_argument("--front", action="store_true", help="only the plans on the Pareto front")
    p.add_argument("--sort", choices=tuple(SORT_KEYS), default="id", help="order of the rows (default id)")
    p.add_argument("--json", action="store_true", help="one JSON object a line instead of a table")
    p.add_argument("--quiet", action="store_true", help="no header line")
    p.set_defaults(func=run)


def plan_rows(run: dict, front_only: bool = False, sort: str = "id") -> list[dict]:
    """One row per plan of a validated run file: what an operator picks a plan by."""
    plans = [p for p in run["plans"] if p.get("nondominated") or not front_only]
    return [
        {
            "id": p["id"],
            "front": bool(p.get("nondominated")),
            "coverage_score": p["coverage_score"],
            "covered_%": round(100.0 * (1.0 - p["coverage_score"]), 2),
            "energy": p["energy"],
            "waypoints": len(p["waypoints"]),
            "collisions": p["collisions"],
        }
        for p in sorted(plans, key=SORT_KEYS[sort])
    ]


def run(args) -> int:
    doc = read_run_file(args.run_file)
    rows = plan_rows(doc, args.front, args.sort)
    out = sys.stdout
    if args.json:
        for row in rows:
            out.write(json.dumps(row) + "\n")
        return 0
    if not args.quiet:
        planner = doc["planner"]["name"]
        nd = sum(bool(p.get("nondominated")) for p in doc["plans"])
        out.write(
            f"# {planner} on {doc['structure']['name']}: {len(doc['plans'])} plans, {nd} on the front\n"
        )
        out.write(" ".join(COLUMNS) + "\n")
    for r in rows:
        out.write(
            f"{r['id']} {'yes' if r['front'] else 'no'} {r['coverage_score']:.4f} {r['covered_%']:.2f}"
            f" {r['energy']:.2f} {r['waypoints']} {r['collisions']}\n"
        )
    return 0
