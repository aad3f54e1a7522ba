"""The flown order of a plan and what it costs: start waypoint, direction, return leg, time, photos.

A plan is an ordered path of waypoints; on each edge the robot holds one yaw (the horizontal camera
perpendicular to the edge, facing the structure: `geometry/headings.py`), so it turns at a waypoint,
in place, and then flies the edge. That yaw does not depend on the direction an edge is flown, so a
reversed path or a closed loop started elsewhere keeps every edge's yaw, and the model's snapshots
(`coverage/views.py`: every `snapshot_spacing` metres, both ends included, one frame per camera) are
the same set of poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mocpp_app.coverage.views import camera_axes, snapshot_positions
from mocpp_app.errors import MocppError
from mocpp_app.settings import CameraSpec, ModelSettings

CLOSED_TOL = 1e-6  # metres: a plan whose last waypoint is its first is a closed loop


@dataclass(frozen=True)
class Route:
    """Waypoints in flight order; per edge the mesh yaw (deg, CCW from +x) and whether it inspects."""

    points: np.ndarray  # (N, 3)
    yaw_deg: np.ndarray  # (N - 1,)
    inspect: np.ndarray  # (N - 1,) bool: False for the return leg (a transit, camera off)
    closed: bool
    plan_index: np.ndarray  # (N,) index of each waypoint in the plan file (-1: none)
    notes: list[str] = field(default_factory=list)

    @property
    def lengths(self) -> np.ndarray:
        return np.linalg.norm(np.diff(self.points, axis=0), axis=1)

    def waypoint_yaw(self) -> np.ndarray:
        """(N,) the yaw held when leaving each waypoint (the last: the yaw it arrived with)."""
        return np.append(self.yaw_deg, self.yaw_deg[-1])

    def arrival_yaw(self) -> np.ndarray:
        """(N,) the yaw held on the edge that reaches each waypoint (the first: its first edge's)."""
        return np.insert(self.yaw_deg, 0, self.yaw_deg[0])

    def turns_deg(self) -> np.ndarray:
        """(N - 2,) the turn in place at each inner waypoint, degrees (the shorter way round)."""
        d = np.diff(self.yaw_deg)
        return np.abs((d + 180.0) % 360.0 - 180.0)


def plan_arrays(plan_doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (N, 3) and edge yaws (N - 1,) of a validated mocpp-plan/1 document."""
    pts = np.array([[w["x"], w["y"], w["z"]] for w in plan_doc["waypoints"]], dtype=float)
    yaw = np.array([e["yaw_deg"] for e in plan_doc["edges"]], dtype=float)
    if len(pts) < 2 or len(yaw) != len(pts) - 1:
        raise MocppError("the plan needs at least two waypoints and one yaw per edge")
    return pts, yaw


def build_route(
    plan_doc: dict, start: int = 0, reverse: bool = False, return_to_start: bool = False
) -> Route:
    """The plan's waypoints in the order to fly them.

    A closed loop (last waypoint == first) may start at any of its waypoints; an open path starts at
    its first waypoint, or at its last when reversed (`start` = its last index means the same).
    `return_to_start` adds a transit leg from the end back to the start (a loop already ends there).
    """
    pts, yaw = plan_arrays(plan_doc)
    n = len(pts)
    idx = np.arange(n)
    closed = n >= 3 and bool(np.linalg.norm(pts[-1] - pts[0]) <= CLOSED_TOL)
    notes: list[str] = []
    if closed:
        m = n - 1  # distinct waypoints of the loop
        if not 0 <= start < m:
            raise MocppError(f"--start-waypoint {start}: the plan is a closed loop of waypoints 0..{m - 1}")
        order = np.concatenate([np.arange(start, m), np.arange(0, start), [start]])
        edges = np.concatenate([np.arange(start, m), np.arange(0, start)])
        pts, yaw, idx = pts[order], yaw[edges], order
    else:
        if start not in (0, n - 1):
            raise MocppError(
                f"--start-waypoint {start}: the plan is an open path, so it starts at waypoint 0"
                f" or, reversed, at {n - 1} (use --reverse)"
            )
        if start == n - 1:
            reverse = not reverse
    if reverse:
        pts, yaw, idx = pts[::-1], yaw[::-1], idx[::-1]
    inspect = np.ones(len(yaw), dtype=bool)
    if return_to_start:
        if closed:
            notes.append("the plan is a closed loop: it already ends at its start")
        else:
            d = pts[0] - pts[-1]
            travel = math.degrees(math.atan2(d[1], d[0])) if np.hypot(d[0], d[1]) > 1e-9 else yaw[-1]
            pts = np.vstack([pts, pts[:1]])
            yaw = np.append(yaw, travel)
            inspect = np.append(inspect, False)
            idx = np.append(idx, idx[0])
    return Route(np.ascontiguousarray(pts), np.asarray(yaw, float), inspect, closed, np.asarray(idx), notes)


def cameras_of(settings: dict) -> tuple[CameraSpec, ...]:
    """The run's cameras (from `settings.cameras` when the file records them, else the model's)."""
    cams = settings.get("cameras") if isinstance(settings, dict) else None
    if isinstance(cams, list) and cams:
        try:
            return tuple(
                CameraSpec(str(c["name"]), float(c["pitch_deg"]), float(c.get("fov_deg", 46.0))) for c in cams
            )
        except (KeyError, TypeError, ValueError):
            raise MocppError("settings.cameras: every camera needs a name and a pitch_deg") from None
    known = {k: v for k, v in (settings or {}).items() if k in ModelSettings.__dataclass_fields__}
    return ModelSettings.from_dict(known).cameras()


def spacing_of(settings: dict) -> float:
    s = (
        settings.get("snapshot_spacing", ModelSettings.snapshot_spacing)
        if isinstance(settings, dict)
        else 2.0
    )
    if not isinstance(s, int | float) or not math.isfinite(s) or s <= 0:
        raise MocppError(f"settings.snapshot_spacing must be a positive number, got {s!r}")
    return float(s)


@dataclass(frozen=True)
class Poses:
    """Every camera pose the coverage model assumed, in flight order."""

    edge: np.ndarray  # (K,) route edge index
    camera: list[str]  # (K,) camera name
    eyes: np.ndarray  # (K, 3) mesh frame
    yaw_deg: np.ndarray  # (K,) mesh yaw of the robot
    pitch_deg: np.ndarray  # (K,) camera pitch
    forward: np.ndarray  # (K, 3) unit view direction, mesh frame

    def __len__(self) -> int:
        return len(self.eyes)


def snapshot_poses(route: Route, cameras: tuple[CameraSpec, ...], spacing: float) -> Poses:
    """The snapshots of every inspecting edge: positions as `coverage.views.edge_views` makes them
    (canonical end order, so the same floats), listed from the edge's start to its end."""
    edge, cam_names, eyes, yaws, pitches, fwd = [], [], [], [], [], []
    for i in np.flatnonzero(route.inspect):
        a, b = route.points[i], route.points[i + 1]
        lo, hi = (a, b) if tuple(a) <= tuple(b) else (b, a)
        pos = snapshot_positions(lo, hi, spacing)
        if lo is not a:
            pos = pos[::-1]
        psi = math.radians(route.yaw_deg[i])
        look = np.array([math.cos(psi), math.sin(psi), 0.0])
        for p in pos:
            for cam in cameras:
                forward, _ = camera_axes(look, cam.pitch_deg)
                edge.append(int(i))
                cam_names.append(cam.name)
                eyes.append(p)
                yaws.append(route.yaw_deg[i])
                pitches.append(cam.pitch_deg)
                fwd.append(forward)
    k = len(eyes)
    return Poses(
        np.asarray(edge, dtype=int),
        cam_names,
        np.asarray(eyes, dtype=float).reshape(k, 3),
        np.asarray(yaws, dtype=float),
        np.asarray(pitches, dtype=float),
        np.asarray(fwd, dtype=float).reshape(k, 3),
    )


def flight_stats(route: Route, speed: float, yaw_rate: float, n_cameras: int, poses: Poses) -> dict:
    """Distance, time at `speed` (m/s) plus turning in place at `yaw_rate` (deg/s), photo counts."""
    if not (math.isfinite(speed) and speed > 0):
        raise MocppError(f"--speed must be a positive number of m/s, got {speed}")
    if not (math.isfinite(yaw_rate) and yaw_rate > 0):
        raise MocppError(f"--yaw-rate must be a positive number of deg/s, got {yaw_rate}")
    lengths = route.lengths
    turns = route.turns_deg()
    fly_s = float(lengths.sum() / speed)
    turn_s = float(turns.sum() / yaw_rate)
    return {
        "distance_m": round(float(lengths.sum()), 3),
        "inspection_distance_m": round(float(lengths[route.inspect].sum()), 3),
        "turning_deg": round(float(turns.sum()), 1),
        "time_s": round(fly_s + turn_s, 1),
        "flying_s": round(fly_s, 1),
        "turning_s": round(turn_s, 1),
        "photos": len(poses),
        "photo_positions": len(poses) // max(n_cameras, 1),
        "cameras": n_cameras,
    }
