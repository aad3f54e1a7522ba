"""Flight-ready mission files from a chosen plan (QGroundControl .plan, QGC WPL 110, DJI WPML KMZ, CSV).

`build_mission(plan_doc, fmt, options)` is the one entry point (the CLI's `mocpp export --format` and
the workbench's export panel): a mocpp-plan/1 document in, the file's name, bytes and a summary out.
Sits beside `runs` (uses runs, settings, geometry, coverage.views); nothing above it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocpp_app.errors import MocppError
from mocpp_app.missions.georef import ALTITUDE_MODES, Georef
from mocpp_app.missions.route import build_route, cameras_of, flight_stats, snapshot_poses, spacing_of

FORMATS = ("json", "qgc", "wpl", "kmz", "csv")
EXTENSIONS = {"json": ".json", "qgc": ".plan", "wpl": ".waypoints", "kmz": ".kmz", "csv": ".csv"}
FIRMWARES = ("px4", "ardupilot")


@dataclass
class MissionOptions:
    """What `mocpp export` takes beyond the plan (the same names as its options)."""

    origin: tuple[float, float, float] | None = None  # lat, lon (deg), alt (m) of the mesh's (0, 0, 0)
    bearing: float = 90.0  # direction of the mesh's +x, degrees clockwise from north (90 = ENU)
    altitude_mode: str = "relative"  # relative | amsl | depth
    speed: float = 1.0  # m/s along edges
    yaw_rate: float = 30.0  # deg/s turning in place at a waypoint
    start_waypoint: int = 0
    reverse: bool = False
    return_to_start: bool = False
    allow_collisions: bool = False
    firmware: str | None = None  # px4 | ardupilot (default: px4; ardupilot for depth)
    accept_radius: float = 0.5  # m, MAV_CMD_NAV_WAYPOINT param 2
    structure: Any = None  # geometry.structure.Structure, to check a return leg for collisions
    drone_enum: int = 67  # DJI droneEnumValue / sub / payloadEnumValue: DJI's own example (M30)
    drone_sub_enum: int = 0
    payload_enum: int = 52
    extra: dict = field(default_factory=dict)


def _num(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise MocppError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _georef(opts: MissionOptions) -> Georef | None:
    if opts.origin is None:
        return None
    lat, lon, alt = (_num(v, "--origin") for v in opts.origin)
    return Georef(lat, lon, alt, _num(opts.bearing, "--bearing"), opts.altitude_mode)


def _check_return_leg(route, plan_doc: dict, opts: MissionOptions, warnings: list[str]) -> None:
    """A return leg is not part of the evaluated plan: test it against the structure, or refuse."""
    if route.inspect.all():
        return
    a, b = route.points[-2], route.points[-1]
    s = opts.structure
    if s is None or s.sha256 != plan_doc["structure"]["sha256"]:
        msg = (
            "the return leg is not part of the evaluated plan and the structure's mesh is not at hand to"
            " check it for collisions"
        )
        if not opts.allow_collisions:
            raise MocppError(msg + " (give --structure MESH, or --allow-collisions to export it unchecked)")
        warnings.append(msg + ": exported unchecked (--allow-collisions)")
        return
    from mocpp_app.geometry.distance import MeshDistance

    buffer = float(plan_doc["settings"].get("safety_buffer", 1.5))
    clear = bool(MeshDistance(s).segments_clear(a[None], b[None], buffer)[0])
    if not clear:
        msg = f"the return leg passes closer than {buffer:g} m (safety_buffer) to the structure"
        if not opts.allow_collisions:
            raise MocppError(f"{msg}; refusing to export it (--allow-collisions to export anyway)")
        warnings.append(f"{msg} (exported: --allow-collisions)")


def _where(p: np.ndarray, geo) -> dict:
    out = {"x": round(float(p[0]), 4), "y": round(float(p[1]), 4), "z": round(float(p[2]), 4)}
    if geo is not None:
        lat, lon, alt = geo.to_geodetic(p[None])
        out.update(lat=round(float(lat[0]), 8), lon=round(float(lon[0]), 8), alt=round(float(alt[0]), 3))
    return out


def summary_line(s: dict) -> str:
    """One line for the operator: distance, time, photos, first and last waypoint."""
    t = s["time_s"]
    mins = f"{int(t // 60)} min {t % 60:.0f} s" if t >= 60 else f"{t:.0f} s"

    def at(w: dict) -> str:
        local = f"({w['x']:g}, {w['y']:g}, {w['z']:g})"
        return local + (f" = {w['lat']:.7f}, {w['lon']:.7f}, {w['alt']:g} m" if "lat" in w else "")

    loop = ", closed loop" if s["closed"] else (", returns to start" if s["return_leg"] else "")
    return (
        f"mission {s['format']}: {s['waypoints']} waypoints{loop}, {s['distance_m']:.1f} m, {mins} at"
        f" {s['speed']:g} m/s and {s['yaw_rate']:g} deg/s ({s['turning_deg']:.0f} deg of turns),"
        f" {s['photos']} photos ({s['photo_positions']} positions x {s['cameras']} cameras),"
        f" first {at(s['first'])}, last {at(s['last'])}"
    )


def build_mission(plan_doc: dict, fmt: str, options: MissionOptions | None = None) -> tuple[str, bytes, dict]:
    """(file name, file bytes, summary) for one plan in one format; MocppError (one line) when unsafe.

    Refuses a plan with colliding edges unless `allow_collisions`; the summary's "warnings" list
    says when a drone's waypoint is below the origin altitude or an AUV's above the surface.
    """
    opts = options or MissionOptions()
    if fmt not in FORMATS:
        raise MocppError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    from mocpp_app.runs import dumps_finite, validate_plan_file

    plan_doc = validate_plan_file(plan_doc, "plan")
    name = f"{plan_doc['structure']['name']}-plan{EXTENSIONS[fmt]}"
    if fmt == "json":
        return name, (dumps_finite(plan_doc) + "\n").encode(), {"format": "json", "warnings": []}
    if opts.altitude_mode not in ALTITUDE_MODES:
        raise MocppError(
            f"--altitude-mode must be one of {', '.join(ALTITUDE_MODES)}, got {opts.altitude_mode!r}"
        )
    geo = _georef(opts)
    if geo is None and fmt != "csv":
        raise MocppError(
            f"--format {fmt} needs --origin LAT,LON,ALT (the geodetic position of the mesh's 0, 0, 0)"
        )
    warnings: list[str] = []
    n_coll = int(plan_doc["collisions"])
    if n_coll:
        buffer = plan_doc["settings"].get("safety_buffer", 1.5)
        msg = f"the plan has {n_coll} colliding edge(s) (closer than {buffer:g} m to the structure)"
        if not opts.allow_collisions:
            raise MocppError(f"{msg}; refusing to export it (--allow-collisions to export anyway)")
        warnings.append(f"{msg}: exported anyway (--allow-collisions)")
    route = build_route(plan_doc, int(opts.start_waypoint), bool(opts.reverse), bool(opts.return_to_start))
    _check_return_leg(route, plan_doc, opts, warnings)
    settings = plan_doc["settings"]
    cameras = cameras_of(settings)
    spacing = spacing_of(settings)
    poses = snapshot_poses(route, cameras, spacing)
    stats = flight_stats(
        route, _num(opts.speed, "--speed"), _num(opts.yaw_rate, "--yaw-rate"), len(cameras), poses
    )
    if geo is not None:
        warnings += geo.altitude_warnings(geo.to_geodetic(route.points)[2])
    elif (route.points[:, 2] < 0).any():
        warnings.append(f"{int((route.points[:, 2] < 0).sum())} waypoint(s) below the mesh's z = 0")
    firmware = opts.firmware or ("ardupilot" if opts.altitude_mode == "depth" else "px4")
    if firmware not in FIRMWARES:
        raise MocppError(f"--firmware must be one of {', '.join(FIRMWARES)}, got {firmware!r}")
    summary = {
        "format": fmt,
        "waypoints": len(route.points),
        "closed": route.closed,
        "return_leg": bool((~route.inspect).any()),
        "speed": float(opts.speed),
        "yaw_rate": float(opts.yaw_rate),
        **stats,
        "first": _where(route.points[0], geo),
        "last": _where(route.points[-1], geo),
        "plan_order": [int(i) for i in route.plan_index],
        "altitude_mode": opts.altitude_mode,
        "bearing": float(opts.bearing),
        "firmware": firmware if fmt in ("qgc", "wpl") else None,
        "notes": list(route.notes),
        "warnings": warnings,
    }
    if fmt in ("qgc", "wpl"):
        from mocpp_app.missions.mavitems import mission_items

        accept = _num(opts.accept_radius, "--accept-radius")
        items = mission_items(route, geo, spacing, firmware, float(opts.yaw_rate), accept)
        if fmt == "qgc":
            from mocpp_app.missions.qgc import write_qgc

            data = write_qgc(items, geo, firmware, float(opts.speed))
        else:
            from mocpp_app.missions.wpl import write_wpl

            data = write_wpl(items, geo)
        summary["items"] = len(items)
    elif fmt == "kmz":
        from mocpp_app.missions.kmz import write_kmz

        horizontal = max(cameras, key=lambda c: c.pitch_deg)  # the gimbal carries the non-down camera
        kopts = {
            "speed": float(opts.speed),
            "time_s": stats["time_s"],
            "drone_enum": opts.drone_enum,
            "drone_sub_enum": opts.drone_sub_enum,
            "payload_enum": opts.payload_enum,
        }
        data = write_kmz(route, geo, spacing, horizontal.pitch_deg, kopts)
        summary["gimbal_pitch_deg"] = horizontal.pitch_deg
    else:
        from mocpp_app.missions.csv import write_csv

        data = write_csv(route, poses, geo, float(opts.bearing))
    summary["line"] = summary_line(summary)
    json.dumps(summary, allow_nan=False)  # the summary is shown by the workbench: finite, plain JSON
    return name, data, summary
