"""Reachable coverage: the union of what both cameras see from every candidate waypoint over a set of
headings. An estimate of the largest fraction of the area any plan can inspect (the published work
found f_max by trial), and a mask of the triangles no plan will ever see.

The orientation rule makes the horizontal camera look perpendicular to an edge, on the side facing
the structure's centre, so at a waypoint it can only face the half-circle of headings towards the
centre: `headings` are spread evenly over that half-circle. The down camera's square image only
rotates with heading, so its headings are taken modulo 90 degrees. Results are memoised per problem
and on disk (keyed by the mesh, the model settings and the headings).
"""

from __future__ import annotations

import hashlib
import json
import os
import weakref
from pathlib import Path

import numpy as np

from mocpp_app.coverage.views import CameraViews, camera_axes

_memo: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
CACHE_VERSION = 1


def cache_dir() -> Path | None:
    """Where results are kept: $MOCPP_CACHE_DIR, else ~/.cache/mocpp; "" or "off" disables it."""
    env = os.environ.get("MOCPP_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "none") else Path(env)
    return Path.home() / ".cache" / "mocpp"


def heading_offsets(headings: int) -> np.ndarray:
    """Offsets (radians) from the direction towards the centre, evenly inside (-90, 90) degrees."""
    return np.radians(-90.0 + 180.0 * (np.arange(headings) + 0.5) / headings)


def waypoint_views(problem, points: np.ndarray, headings: int = 8) -> list[CameraViews]:
    """Camera poses at `points` for every heading: horizontal camera per heading, down camera per
    distinct heading modulo 90 degrees."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    to_c = problem.structure.centre[None, :] - points
    to_c[:, 2] = 0.0
    norm = np.linalg.norm(to_c, axis=1, keepdims=True)
    to_c = np.where(norm > 1e-12, to_c / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0]))
    base = np.arctan2(to_c[:, 1], to_c[:, 0])
    offsets = heading_offsets(headings)
    down_offsets = np.unique(np.round(np.mod(np.degrees(offsets), 90.0), 6))
    cams = problem.settings.cameras()
    out = []
    for cam in cams:
        offs = offsets if cam.pitch_deg > -89.999 else np.radians(down_offsets)
        ang = (base[:, None] + offs[None, :]).ravel()
        look = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
        forward, up = camera_axes(look, cam.pitch_deg)
        eyes = np.repeat(points, len(offs), axis=0)
        out.append(CameraViews(cam, eyes, forward, up))
    return out


def _chunks(views: list[CameraViews], size: int) -> list[list[CameraViews]]:
    return [[v.part(s, s + size)] for v in views for s in range(0, len(v), size)]


def _key(problem, headings: int) -> str:
    payload = json.dumps(
        {
            "v": CACHE_VERSION,
            "mesh": problem.structure.sha256,
            "faces": problem.structure.triangles,
            "settings": problem.settings.to_dict(),
            "headings": headings,
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def reachable_coverage(problem, headings: int = 8, use_disk: bool = True) -> tuple[float, np.ndarray]:
    """(area fraction, (F,) bool mask) of the triangles some camera sees from some candidate waypoint
    at some heading. Memoised on the problem and cached on disk."""
    memo = _memo.setdefault(problem, {})
    if headings in memo:
        return memo[headings]
    n_faces = problem.structure.triangles
    path = None
    folder = cache_dir() if use_disk else None
    if folder is not None:
        path = folder / f"reachable-{_key(problem, headings)}.npy"
        if path.is_file():
            try:
                bits = np.load(path)
                mask = np.unpackbits(bits, count=n_faces).astype(bool)
                memo[headings] = (_fraction(problem, mask), mask)
                return memo[headings]
            except (OSError, ValueError):
                pass
    mask = _compute(problem, headings)
    result = (_fraction(problem, mask), mask)
    memo[headings] = result
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, np.packbits(mask))
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only home only loses the cache
    return result


def _fraction(problem, mask: np.ndarray) -> float:
    areas = problem.face_areas
    return float(areas[mask].sum() / areas.sum())


def _compute(problem, headings: int) -> np.ndarray:
    views = waypoint_views(problem, problem.grid.points, headings)
    mask = np.zeros(problem.structure.triangles, dtype=bool)
    for ids in problem.visibility.visible_sets(_chunks(views, 256)):
        mask[ids] = True
    return mask
