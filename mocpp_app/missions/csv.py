"""CSV for ROS / AUV mission systems and for checking a plan: waypoints and every snapshot pose.

One table, one header row, so any CSV reader takes it whole: a `kind` column says what a row is.
`waypoint` rows, one per waypoint in flight order (the yaw is the one held on leaving it; the last
keeps the yaw it arrived with); then `snapshot` rows, one per camera pose the coverage model assumed
(every `snapshot_spacing` metres along each inspecting edge, both ends included, one row per camera).
Columns: kind, index, edge, camera, x, y, z (mesh frame, m), yaw_deg (mesh, counter-clockwise from
+x), heading_deg (compass, clockwise from north, from --bearing), pitch_deg (camera), and with an
origin lat, lon (8 decimals) and alt (as --altitude-mode says); without an origin those stay empty.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from mocpp_app.missions.georef import Georef
from mocpp_app.missions.route import Poses, Route

HEADER = [
    "kind",
    "index",
    "edge",
    "camera",
    "x",
    "y",
    "z",
    "yaw_deg",
    "heading_deg",
    "pitch_deg",
    "lat",
    "lon",
    "alt",
]


def _f(v: float, nd: int) -> str:
    text = f"{float(v):.{nd}f}"
    return "0" if float(text) == 0 else text


def write_csv(route: Route, poses: Poses, georef: Georef | None, bearing: float) -> bytes:
    def geo(points: np.ndarray) -> list[tuple[str, str, str]]:
        if georef is None:
            return [("", "", "")] * len(points)
        lat, lon, alt = georef.to_geodetic(points)
        return [(_f(a, 8), _f(b, 8), _f(c, 3)) for a, b, c in zip(lat, lon, alt)]

    def heading(yaw: np.ndarray) -> np.ndarray:
        return (bearing - np.asarray(yaw, dtype=float)) % 360.0

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(HEADER)
    yaw = route.waypoint_yaw()
    n_edges = len(route.yaw_deg)
    for j, (p, g, y, h) in enumerate(zip(route.points, geo(route.points), yaw, heading(yaw))):
        edge = min(j, n_edges - 1)
        w.writerow(["waypoint", j, edge, "", *(_f(v, 4) for v in p), _f(y, 3), _f(h, 3), "", *g])
    if len(poses):
        for k, (e, cam, p, g, y, h, pitch) in enumerate(
            zip(
                poses.edge,
                poses.camera,
                poses.eyes,
                geo(poses.eyes),
                poses.yaw_deg,
                heading(poses.yaw_deg),
                poses.pitch_deg,
            )
        ):
            w.writerow(
                ["snapshot", k, int(e), cam, *(_f(v, 4) for v in p), _f(y, 3), _f(h, 3), _f(pitch, 1), *g]
            )
    return buf.getvalue().encode()
