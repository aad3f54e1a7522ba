"""`mocpp evaluate`: scores of a plan file (or any JSON with "waypoints": [[x, y, z], ...]).

A plan file records its structure (name and sha256) and settings: without --structure the recorded
structure is used; a --structure whose mesh differs from the recorded sha256 is refused (unless
--other-structure); the recorded settings are used except where an option is given. The output is
always finite JSON, or the command refuses.

Beside the scores it prints the quality limits in force (0: none), `coverage_at_limits` (1 -
coverage_score: the scores are always at the limits), with limits also `coverage_score_without_limits`,
and the area-weighted median and 95th percentile of the best GSD (mm per pixel) of the covered area
(`gsd_engine` measured it: raster in the compute modes, else embree).
"""

from __future__ import annotations

import math

import numpy as np

from mocpp_app.commands.common import (
    add_settings_options,
    add_structure_option,
    emit_json,
    given_settings,
    note,
    problem_from_args,
    settings_from_args,
)
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import recorded_reading
from mocpp_app.runs import (
    PLAN_FORMAT,
    RUN_FORMAT,
    read_json,
    show_path,
    validate_plan_file,
    waypoints_from_json,
)


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="score a plan: coverage score, energy, collisions")
    add_structure_option(p, required=False)
    p.add_argument("plan", metavar="PLAN.json")
    add_settings_options(p)
    p.add_argument(
        "--other-structure",
        action="store_true",
        help="score the plan on --structure even though the plan file records another mesh (sha256)",
    )
    p.add_argument("--out", help="write the scores to this JSON file (default: print them)")
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run)


def _recorded(doc: dict, source: str) -> tuple[dict | None, dict | None]:
    """The plan's recorded structure and settings blocks (validated for plan files)."""
    if doc.get("format") == RUN_FORMAT:
        raise MocppError(
            f"{source}: is a run file; write one of its plans with `mocpp export {source} --plan-id K`"
        )
    if doc.get("format") == PLAN_FORMAT:
        doc = validate_plan_file(doc, source)
        return doc["structure"], doc["settings"]
    structure = doc.get("structure") if isinstance(doc.get("structure"), dict) else None
    settings = doc.get("settings") if isinstance(doc.get("settings"), dict) else None
    return structure, settings


def run(args) -> int:
    source = show_path(args.plan)
    doc = read_json(args.plan, "plan file")
    structure, settings = _recorded(doc, source)
    points = waypoints_from_json(doc, source)
    notes = []  # printed once the plan is scored: a refusal stays one line
    if args.structure is None:
        name = (structure or {}).get("name")
        if not isinstance(name, str) or not name:
            raise MocppError(f"{source}: records no structure; give --structure S")
        args.structure = name
        notes.append(f"structure {name} (recorded in {source})")
    reading = recorded_reading(structure)  # read the mesh as the plan's was, unless told otherwise
    args.units = args.units or reading["units"]
    args.up_axis = args.up_axis or reading["up_axis"]
    overridden = given_settings(args)
    if settings:
        try:
            settings_from_args(args, settings)
        except MocppError as exc:
            raise MocppError(f"{source}: recorded {exc}") from None
        flags = ", ".join("--" + n.replace("_", "-") for n in overridden)
        notes.append(f"settings recorded in {source}" + (f", except {flags}" if flags else ""))
    with problem_from_args(args, workers=1, base_settings=settings) as problem:
        recorded_sha = (structure or {}).get("sha256")
        if isinstance(recorded_sha, str) and recorded_sha and recorded_sha != problem.structure.sha256:
            what = f"{structure.get('name', '?')} (sha256 {recorded_sha[:12]}...)"
            if not args.other_structure:
                raise MocppError(
                    f"{source} was planned on {what}, not on {args.structure} (sha256 "
                    f"{problem.structure.sha256[:12]}...); give --other-structure to score it anyway"
                )
            notes.append(f"warning: {source} was planned on {what}; scored on {args.structure}")
        with np.errstate(all="ignore"):
            scores = problem.evaluate(points).to_dict()
            scores.update(quality_scores(problem, points, scores))
    bad = [k for k, v in scores.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        names = ", ".join(bad)
        raise MocppError(f"{source}: the plan's {names} is not a finite number (waypoints too far apart?)")
    emit_json(args, scores)
    for line in notes:
        note(args, line)
    return 0


def quality_scores(problem, points, scores: dict) -> dict:
    """The limits, the coverage at them (and without them, when set), and the best-GSD statistics."""
    from mocpp_app.problem import InspectionProblem

    s = problem.settings
    out = {
        "max_incidence_deg": s.max_incidence_deg,
        "max_gsd_mm": s.max_gsd_mm,
        "coverage_at_limits": round(1.0 - scores["coverage_score"], 6),
    }
    if s.has_limits:
        free = s.replace(max_incidence_deg=0.0, max_gsd_mm=0.0)
        engine = problem.visibility.engine_name
        with InspectionProblem(problem.structure, free, engine=engine, workers=1) as other:
            other.__dict__["distance"] = problem.distance  # shared, not rebuilt
            out["coverage_score_without_limits"] = round(other.evaluate(points).coverage_score, 6)
    out.update(problem.gsd_stats(points))
    return out
