"""A plan's snapshot poses in flight order: the poses the coverage engine renders (coverage/views.py
`edge_views`, every camera at every snapshot of every edge), laid along the path so that the
workbench can fly the plan and show what each camera sees at any of them.

`edge_views` makes an edge's poses in a canonical order (the same for a-b and b-a); here they are
put back in the direction the robot flies, with the distance flown to each."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocpp_app.coverage.views import CameraViews, edge_views
from mocpp_app.settings import CameraSpec


@dataclass(frozen=True)
class SnapshotTrack:
    """S snapshot poses of C cameras along a plan: eyes (S, 3), forward and up (S, C, 3), the edge
    each pose belongs to (S,), the distance flown from the first waypoint to it (S,), and the
    path's waypoints (N, 3) with their cumulative distance (N,)."""

    cameras: tuple[CameraSpec, ...]
    eyes: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    edge: np.ndarray
    arc: np.ndarray
    waypoints: np.ndarray
    waypoint_arc: np.ndarray
    limits: tuple[float, float] = (0.0, 0.0)

    def __len__(self) -> int:
        return len(self.eyes)

    @property
    def length(self) -> float:
        """Length of the path (m)."""
        return float(self.waypoint_arc[-1]) if len(self.waypoint_arc) else 0.0

    def views(self, index: int) -> list[CameraViews]:
        """Snapshot `index` as one single-pose CameraViews per camera (what the engines render)."""
        i = int(index)
        eye = self.eyes[i : i + 1]
        return [
            CameraViews(cam, eye, self.forward[i : i + 1, c], self.up[i : i + 1, c], self.limits)
            for c, cam in enumerate(self.cameras)
        ]

    def position_at(self, s: float) -> np.ndarray:
        """The point of the path at distance `s` flown (clamped to the path)."""
        s = float(np.clip(s, 0.0, self.length))
        return np.array([np.interp(s, self.waypoint_arc, self.waypoints[:, j]) for j in range(3)])

    def index_at(self, s: float) -> int:
        """The last snapshot taken at or before distance `s` flown."""
        return int(max(0, np.searchsorted(self.arc, float(s) + 1e-9, side="right") - 1))


def plan_track(
    points: np.ndarray,
    cameras: tuple[CameraSpec, ...],
    centre: np.ndarray,
    spacing: float,
    limits: tuple[float, float] | None = None,
) -> SnapshotTrack:
    """The snapshot poses of the path `points` (N, 3), consecutive duplicates already removed, in
    flight order; both ends of every edge are snapshots, as in the engine (a waypoint between two
    edges has one pose of each edge)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if limits is None:
        limits = getattr(cameras, "limits", (0.0, 0.0))
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    wp_arc = np.r_[0.0, np.cumsum(steps)] if len(pts) else np.zeros(0)
    eyes, fwd, up, edge, arc = [], [], [], [], []
    for i in range(len(pts) - 1):  # per edge (a plan has tens of them); each edge's poses are arrays
        a, b = pts[i], pts[i + 1]
        group = edge_views(a, b, cameras, centre, spacing, limits)
        order = slice(None) if tuple(a) <= tuple(b) else slice(None, None, -1)
        e = group[0].eyes[order]
        eyes.append(e)
        fwd.append(np.stack([v.forward[order] for v in group], axis=1))
        up.append(np.stack([v.up[order] for v in group], axis=1))
        edge.append(np.full(len(e), i))
        arc.append(wp_arc[i] + np.linalg.norm(e - a, axis=1))
    c = len(cameras)
    return SnapshotTrack(
        tuple(cameras),
        np.concatenate(eyes) if eyes else np.zeros((0, 3)),
        np.concatenate(fwd) if fwd else np.zeros((0, c, 3)),
        np.concatenate(up) if up else np.zeros((0, c, 3)),
        np.concatenate(edge) if edge else np.zeros(0, dtype=int),
        np.concatenate(arc) if arc else np.zeros(0),
        pts,
        wp_arc,
        (float(limits[0]), float(limits[1])),
    )
