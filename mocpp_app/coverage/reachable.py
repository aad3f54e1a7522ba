"""Reachable coverage: the union of what both cameras see from every candidate waypoint over a set of
headings. An estimate of the largest fraction of the area any plan can inspect (the published work
found f_max by trial), a mask of the triangles no plan will ever see, and, per reachable triangle, a
few waypoints that see it (the sampling planner's AddMissingView aims there).

The orientation rule makes the horizontal camera look perpendicular to an edge, on the side facing
the structure's centre, so at a waypoint it can only face the half-circle of headings towards the
centre: `headings` are spread evenly over that half-circle. The down camera's square image only
rotates with heading, so its headings are taken modulo 90 degrees (a non-square one: modulo 180).
A rig's cameras keep their yaw offsets; the model's quality limits apply (coverage/views.py).

Every view is rendered at the model's resolution, one view group per waypoint (so each triangle
keeps the waypoints that see it). A frame's cost here is mostly fixed (binding, culling, the bitset
read back): measured under a shared host, 256 px frames cost 1.3-2.8 ms and 1024 px ones 3-12 ms, so
a quarter-resolution pass saves only a factor 3-4 and misses 0.4-0.6 % of the ssiv area (589 small
triangles in crevices); re-rendering the doubtful triangles as full-density tiles cost more frames
than it saved. The full computation takes 37 CPU-s on the manifold (about 20 s on two idle cores),
and its result is cached on disk per mesh + settings + headings + resolution (atomic writes), so it
is computed once per structure and model. `resolution=` gives a quicker, coarser estimate.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from mocpp_app.coverage.views import CameraViews, camera_axes

_memo: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
CACHE_VERSION = 2  # 2: .npz with witnesses (1: .npy mask only)
WITNESSES = 3  # waypoints kept per reachable triangle


def cache_dir() -> Path | None:
    """Where results are kept: $MOCPP_CACHE_DIR, else ~/.cache/mocpp; "" or "off" disables it."""
    env = os.environ.get("MOCPP_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "none") else Path(env)
    return Path.home() / ".cache" / "mocpp"


def heading_offsets(headings: int) -> np.ndarray:
    """Offsets (radians) from the direction towards the centre, evenly inside (-90, 90) degrees."""
    return np.radians(-90.0 + 180.0 * (np.arange(headings) + 0.5) / headings)


def waypoint_views(
    problem, points: np.ndarray, headings: int = 8, resolution: int | None = None
) -> list[CameraViews]:
    """Camera poses at `points` for every heading: horizontal camera per heading, down camera per
    distinct heading modulo 90 degrees (optionally at another image width `resolution`)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    to_c = problem.structure.centre[None, :] - points
    to_c[:, 2] = 0.0
    norm = np.linalg.norm(to_c, axis=1, keepdims=True)
    to_c = np.where(norm > 1e-12, to_c / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0]))
    base = np.arctan2(to_c[:, 1], to_c[:, 0])
    offsets = heading_offsets(headings)
    cameras = problem.settings.cameras()
    out = []
    for cam in cameras:
        if resolution is not None and int(resolution) != cam.resolution:
            cam = cam.scaled(int(resolution))
        period = 90.0 if cam.square else 180.0  # a straight-down image repeats with heading
        down = np.radians(np.unique(np.round(np.mod(np.degrees(offsets), period), 6)))
        offs = offsets if cam.pitch_deg > -89.999 else down
        ang = (base[:, None] + offs[None, :]).ravel() + np.radians(cam.yaw_offset_deg)
        look = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
        forward, up = camera_axes(look, cam.pitch_deg)
        eyes = np.repeat(points, len(offs), axis=0)
        out.append(CameraViews(cam, eyes, forward, up, cameras.limits))
    return out


@dataclass
class Reachable:
    """What the candidate waypoints can see: the mask, its area fraction, witnesses and cost."""

    fraction: float
    mask: np.ndarray  # (F,) bool
    witnesses: np.ndarray  # (F, WITNESSES) int32 grid-point indices seeing the triangle, -1 none
    stats: dict[str, Any] = field(default_factory=dict)


def _key(problem, headings: int, resolution: int) -> str:
    payload = json.dumps(
        {
            "v": CACHE_VERSION,
            "mesh": problem.structure.geometry_key,  # the file as read: units and up axis count
            "faces": problem.structure.triangles,
            "proxy": None if getattr(problem, "proxy", None) is None else problem.proxy.sha256,
            "settings": problem.settings.to_dict(),
            "headings": headings,
            "resolution": resolution,
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def cache_path(problem, headings: int = 8, resolution: int | None = None) -> Path | None:
    """The disk cache file of this problem's reachable set (None when caching is off)."""
    folder = cache_dir()
    res = problem.settings.resolution if resolution is None else int(resolution)
    if resolution is None and problem.settings.rig is not None:
        res = 0  # the rig's own resolutions (in the settings' cameras)
    return None if folder is None else folder / f"reachable-{_key(problem, headings, res)}.npz"


def reachable(
    problem,
    headings: int = 8,
    use_disk: bool = True,
    resolution: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Reachable:
    """The reachable set of `problem`: every grid waypoint's views rendered at the model's resolution
    (or `resolution`, a quicker, coarser estimate), memoised on the problem, cached on disk.
    `progress(done, total)` (optional) hears the waypoints done as the computation goes."""
    res = problem.settings.resolution if resolution is None else int(resolution)
    if resolution is None and problem.settings.rig is not None:
        res = 0  # 0: each of the rig's cameras at its own resolution
    memo = _memo.setdefault(problem, {})
    if (headings, res) in memo:
        return memo[(headings, res)]
    path = cache_path(problem, headings, res) if use_disk else None
    result = _load(problem, path) if path is not None else None
    if result is None:
        result = _compute(problem, headings, res, progress)
        if path is not None:
            _save(path, result)
    memo[(headings, res)] = result
    return result


def reachable_coverage(
    problem,
    headings: int = 8,
    use_disk: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[float, np.ndarray]:
    """(area fraction, (F,) bool mask) of the triangles some camera sees from some candidate waypoint
    at some heading (the two-pass computation, memoised and cached on disk)."""
    r = reachable(problem, headings, use_disk, progress=progress)
    return r.fraction, r.mask


def _load(problem, path: Path) -> Reachable | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            n = problem.structure.triangles
            mask = np.unpackbits(data["mask"], count=n).astype(bool)
            witnesses = np.asarray(data["witnesses"], dtype=np.int32)
            stats = json.loads(str(data["stats"]))
        if witnesses.shape != (n, WITNESSES):
            return None
    except (OSError, ValueError, KeyError):
        return None  # unreadable or from another version: computed again
    stats["loaded_from"] = str(path)
    return Reachable(_fraction(problem, mask), mask, witnesses, stats)


def _save(path: Path, result: Reachable) -> None:
    """Atomic: a temporary file in the same folder, then renamed over the target."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                mask=np.packbits(result.mask),
                witnesses=result.witnesses,
                stats=np.array(json.dumps(result.stats)),
            )
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home only loses the cache


def _fraction(problem, mask: np.ndarray) -> float:
    areas = problem.face_areas
    return float(areas[mask].sum() / areas.sum())


def _per_point_groups(views: list[CameraViews], n_points: int) -> list[list[CameraViews]]:
    """One view group per waypoint: all its headings of both cameras."""
    per = [len(v) // max(n_points, 1) for v in views]
    return [[v.part(i * k, (i + 1) * k) for v, k in zip(views, per)] for i in range(n_points)]


def _witnesses(rows: list[np.ndarray], n_faces: int) -> np.ndarray:
    """(F, WITNESSES): for each triangle, waypoints seeing it spread over all that do (first, middle,
    last of the sorted list), -1 where none."""
    out = np.full((n_faces, WITNESSES), -1, dtype=np.int32)
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    if counts.sum() == 0:
        return out
    tri = np.concatenate([np.asarray(r, dtype=np.int64) for r in rows])
    point = np.repeat(np.arange(len(rows)), counts)
    m = sp.csc_matrix((np.ones(len(tri), dtype=np.int8), (point, tri)), shape=(len(rows), n_faces))
    m.sort_indices()
    start, n = m.indptr[:-1], np.diff(m.indptr)
    has = n > 0
    for j in range(WITNESSES):
        pos = start + (n - 1) * j // max(WITNESSES - 1, 1)
        out[has, j] = m.indices[pos[has]]
    return out


PROGRESS_STEPS = 20  # with a progress callback, the waypoints are rendered in about this many batches


def _compute(problem, headings: int, resolution: int, progress=None) -> Reachable:
    t0 = time.perf_counter()
    points = problem.grid.points
    n_faces = problem.structure.triangles
    service = problem.visibility
    frames0 = service.frames_rendered
    views = waypoint_views(problem, points, headings, resolution=resolution or None)
    groups = _per_point_groups(views, len(points))
    if progress is None:
        rows = service.visible_sets(groups)
    else:  # same sets, in batches of waypoints, so the caller can say how far it is
        rows = []
        step = max(1, -(-len(groups) // PROGRESS_STEPS))
        for i in range(0, len(groups), step):
            rows += service.visible_sets(groups[i : i + step])
            progress(min(i + step, len(groups)), len(groups))
    seen = np.zeros(n_faces, dtype=bool)
    for r in rows:
        seen[r] = True
    stats: dict[str, Any] = {
        "resolution": resolution,
        "waypoints": len(points),
        "headings": headings,
        "frames": service.frames_rendered - frames0,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return Reachable(_fraction(problem, seen), seen, _witnesses(rows, n_faces), stats)
