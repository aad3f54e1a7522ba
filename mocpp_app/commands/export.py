"""`mocpp export RUN.json --plan-id K [--format F] [--out FILE]`: one plan of a run, as our plan file
(`json`, mocpp-plan/1, the default) or as a flight-ready mission (`qgc`, `wpl`, `kmz`, `csv`; see
docs/missions.md). The mission's one-line summary (distance, time, photos, first and last waypoint)
goes to stdout when the file goes to --out, else to stderr; warnings always go to stderr."""

from __future__ import annotations

import sys

from mocpp_app.commands.common import emit_json, note
from mocpp_app.errors import MocppError
from mocpp_app.missions import FIRMWARES, FORMATS, MissionOptions, build_mission
from mocpp_app.missions.georef import ALTITUDE_MODES, parse_origin
from mocpp_app.runs import plan_file, read_run_file, show_path, write_bytes_atomic

ROUTE_FLAGS = {
    "origin": "--origin",
    "start_waypoint": "--start-waypoint",
    "reverse": "--reverse",
    "return_to_start": "--return-to-start",
    "allow_collisions": "--allow-collisions",
}


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write one plan of a run file as a plan file (mocpp-plan/1) or a mission file",
        description="One plan of a run file as a mocpp-plan/1 file (--format json, the default) or as a"
        " mission: qgc (QGroundControl .plan), wpl (QGC WPL 110 for Mission Planner / MAVProxy),"
        " kmz (DJI WPML), csv (waypoints and every snapshot pose). See docs/missions.md.",
    )
    p.add_argument("run_file", metavar="RUN.json")
    p.add_argument("--plan-id", type=int, required=True, metavar="K", help="the plan's id in the run file")
    p.add_argument("--out", help="file to write (default: print to stdout; kmz needs --out)")
    p.add_argument("--format", default="json", choices=FORMATS, help="what to write (default json)")
    g = p.add_argument_group("georeference (mission formats)")
    g.add_argument(
        "--origin", metavar="LAT,LON,ALT", help="where the mesh's (0, 0, 0) is: degrees, degrees, m"
    )
    g.add_argument(
        "--bearing",
        type=float,
        default=90.0,
        metavar="DEG",
        help="direction of the mesh's +x axis, degrees clockwise from north (default 90: +x east, +y north)",
    )
    g.add_argument(
        "--altitude-mode",
        default="relative",
        choices=ALTITUDE_MODES,
        help="relative: above the origin (drone, default); amsl: absolute; depth: AUV, ALT is the origin's"
        " height above the water surface (negative below it), altitudes negative down",
    )
    r = p.add_argument_group("route (mission formats)")
    r.add_argument("--speed", type=float, default=1.0, metavar="M/S", help="speed along edges (default 1)")
    r.add_argument(
        "--yaw-rate", type=float, default=30.0, metavar="DEG/S", help="turning in place (default 30)"
    )
    r.add_argument(
        "--start-waypoint",
        type=int,
        default=0,
        metavar="I",
        help="plan waypoint to start at: any one of a closed loop; 0 or the last of an open path",
    )
    r.add_argument("--reverse", action="store_true", help="fly the plan backwards")
    r.add_argument("--return-to-start", action="store_true", help="add a transit leg back to the start")
    r.add_argument(
        "--allow-collisions", action="store_true", help="export even a plan (or return leg) that collides"
    )
    r.add_argument(
        "--firmware", choices=FIRMWARES, help="qgc/wpl autopilot (default px4; ardupilot for depth)"
    )
    r.add_argument(
        "--accept-radius",
        type=float,
        default=0.5,
        metavar="M",
        help="waypoint acceptance radius (default 0.5)",
    )
    r.add_argument(
        "--structure",
        metavar="S",
        help="the run's mesh file, to check a --return-to-start leg (bundled meshes are found)",
    )
    p.add_argument("--quiet", action="store_true", help="no summary line (warnings are still printed)")
    p.set_defaults(func=run)


def _structure_for(args, run_doc: dict):
    """The run's mesh, when a return leg must be checked: --structure, or the bundled one of that name."""
    from mocpp_app.geometry.structure import bundled_names, load_structure, recorded_reading

    name = args.structure or run_doc["structure"]["name"]
    if args.structure is None and name not in bundled_names():
        return None
    s = load_structure(name, **recorded_reading(run_doc["structure"]))
    if s.sha256 != run_doc["structure"]["sha256"]:
        if args.structure is None:
            return None
        raise MocppError(
            f"--structure {args.structure} is not the mesh this run was planned on (sha256 differs)"
        )
    return s


def run(args) -> int:
    doc = read_run_file(args.run_file)
    match = [p for p in doc["plans"] if p["id"] == args.plan_id]
    if not match:
        ids = [p["id"] for p in doc["plans"]]
        span = f"{min(ids)}..{max(ids)}" if ids else "none"
        raise MocppError(f"{show_path(args.run_file)}: no plan with id {args.plan_id} (ids {span})")
    plan_doc = plan_file(doc, match[0], doc["planner"]["name"])
    if args.format == "json":
        given = [flag for key, flag in ROUTE_FLAGS.items() if getattr(args, key) not in (None, False, 0)]
        if given:
            raise MocppError(
                f"{given[0]} applies to mission formats (--format qgc, wpl, kmz or csv), not json"
            )
        emit_json(args, plan_doc)
        return 0
    if args.format == "kmz" and not args.out:
        raise MocppError("--format kmz writes a zip file: give --out FILE.kmz")
    options = MissionOptions(
        origin=parse_origin(args.origin) if args.origin is not None else None,
        bearing=args.bearing,
        altitude_mode=args.altitude_mode,
        speed=args.speed,
        yaw_rate=args.yaw_rate,
        start_waypoint=args.start_waypoint,
        reverse=args.reverse,
        return_to_start=args.return_to_start,
        allow_collisions=args.allow_collisions,
        firmware=args.firmware,
        accept_radius=args.accept_radius,
        structure=_structure_for(args, doc) if args.return_to_start else None,
    )
    _, data, summary = build_mission(plan_doc, args.format, options)
    for w in summary["warnings"]:
        print(f"mocpp: warning: {w}", file=sys.stderr)
    for n in summary.get("notes", []):
        note(args, f"mocpp: note: {n}")
    if args.out:
        write_bytes_atomic(args.out, data)
        if not args.quiet:
            print(f"{summary['line']} -> {show_path(args.out)}")
    else:
        sys.stdout.write(data.decode())
        sys.stdout.flush()
        note(args, summary["line"])
    return 0
