"""Reachable coverage: the union of what both cameras see from every candidate waypoint over a set of
headings. An estimate of the largest fraction of the area any plan can inspect (the published work
found f_max by trial), a mask of the triangles no plan will ever see, and, per reachable triangle, a
few waypoints that see it (the sampling planner's AddMissingView aims there).

The orientation rule makes the horizontal camera look perpendicular to an edge, on the side facing
the structure's centre, so at a waypoint it can only face the half-circle of headings towards the
centre: `headings` are spread evenly over that half-circle. The down camera's square image only
rotates with heading, so its headings are taken modulo 90 degrees (a non-square one: modulo 180).
A rig's cameras keep their yaw offsets; the model's quality limits apply (coverage/views.py).

Two passes (the default): every frame at 256 px (a 256 px frame costs about a fifth of a 1024 px one
on llvmpipe), then only the frames in doubt again at full resolution: a frame is in doubt when it saw,
at 256 px, a neighbour (sharing a vertex) of a triangle no frame saw, and that triangle faces its
camera and is thinner than two 256 px pixels in it (small, seen edge-on, or cut by the image border),
so it may have fallen between the coarse pixels. Measured against every frame at full resolution
(`exact=True`, `mocpp bench reachable`): ssiv and manifold within 0.0006 of the area with 26-30 % of
the frames rendered again; the sphere needs none. The result is cached on disk per mesh + settings +
headings + resolution + method (atomic writes), so it is computed once per structure and model.
`resolution=` gives a quicker, coarser estimate.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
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
# 4: second-pass frames credited to their own waypoint; 3: two-pass or exact (2: .npz with witnesses,
# 1: .npy mask only)
CACHE_VERSION = 4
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


def _key(problem, headings: int, resolution: int, exact: bool = False) -> str:
    payload = json.dumps(
        {
            "v": CACHE_VERSION,
            "mesh": problem.structure.geometry_key,  # the file as read: units and up axis count
            "faces": problem.structure.triangles,
            "proxy": None if getattr(problem, "proxy", None) is None else problem.proxy.sha256,
            "settings": problem.settings.to_dict(),
            "headings": headings,
            "resolution": resolution,
            "exact": bool(exact),
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def cache_path(problem, headings: int = 8, resolution: int | None = None, exact: bool = False) -> Path | None:
    """The disk cache file of this problem's reachable set (None when caching is off)."""
    folder = cache_dir()
    res = problem.settings.resolution if resolution is None else int(resolution)
    if resolution is None and problem.settings.rig is not None:
        res = 0  # the rig's own resolutions (in the settings' cameras)
    return None if folder is None else folder / f"reachable-{_key(problem, headings, res, exact)}.npz"


class ReachableCancelled(Exception):
    """`cancel` was set while the reachable set was being computed (nothing is memoised or saved)."""


def reachable(
    problem,
    headings: int = 8,
    use_disk: bool = True,
    resolution: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    exact: bool = False,
    cancel: threading.Event | None = None,
) -> Reachable:
    """The reachable set of `problem`: every grid waypoint's views at the model's resolution (or
    `resolution`, a quicker, coarser estimate), in two passes unless `exact` (every frame at full
    resolution, the reference), memoised on the problem, cached on disk. `progress(done, total)`
    (optional) hears how far it is, in first-pass frame costs (total may change after the first pass).
    `cancel` (optional) is polled between batches of frames: when set, ReachableCancelled is raised
    within one batch (a run stopped during the minutes this takes on a large mesh stops then)."""
    res = problem.settings.resolution if resolution is None else int(resolution)
    if resolution is None and problem.settings.rig is not None:
        res = 0  # 0: each of the rig's cameras at its own resolution
    memo = _memo.setdefault(problem, {})
    if (headings, res, exact) in memo:
        return memo[(headings, res, exact)]
    path = cache_path(problem, headings, res, exact) if use_disk else None
    result = _load(problem, path) if path is not None else None
    if result is None:
        result = _compute(problem, headings, res, progress, exact, cancel)
        if path is not None:
            _save(path, result)
    memo[(headings, res, exact)] = result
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


PROGRESS_STEPS = 20  # with a progress callback, each pass is rendered in about this many batches
COARSE = 256  # first-pass image width
DOUBT_PIXELS = 2.0  # an unseen neighbour thinner than this in first-pass pixels is rendered again
FULL_COST = 5  # a full-resolution frame costs about this many first-pass frames (measured: 4.5-5.3)


def _render(
    service, groups: list, progress, done: int, total: int, weight: int, cancel=None
) -> list[np.ndarray]:
    """Visible sets of `groups`, in batches when a progress callback listens or `cancel` may be set
    (same sets)."""
    if progress is None and cancel is None:
        return service.visible_sets(groups)
    rows: list[np.ndarray] = []
    step = max(1, -(-len(groups) // PROGRESS_STEPS))
    for i in range(0, len(groups), step):
        if cancel is not None and cancel.is_set():
            raise ReachableCancelled("reachable coverage: cancelled")
        rows += service.visible_sets(groups[i : i + step])
        if progress is not None:
            progress(done + weight * min(i + step, len(groups)), total)
    return rows


def _frames(views: list[CameraViews]) -> list[list[CameraViews]]:
    """One single-frame group per view (camera-major order)."""
    return [[v.part(i, i + 1)] for v in views for i in range(len(v))]


def _subset(views: list[CameraViews], frames: np.ndarray) -> list[CameraViews]:
    """The views of the sorted global frame indices `frames` (camera-major), as one view group."""
    out, offset = [], 0
    for v in views:
        idx = frames[(frames >= offset) & (frames < offset + len(v))] - offset
        if len(idx):
            out.append(CameraViews(v.camera, v.eyes[idx], v.forward[idx], v.up[idx], v.limits))
        offset += len(v)
    return out


def _doubt_frames(problem, views: list[CameraViews], coarse: list[CameraViews], rows, seen) -> np.ndarray:
    """Frames whose full-resolution image may show a triangle the first pass missed: the frame saw
    (at the coarse width) a neighbour of an unseen triangle that is thin in it (_thin_in_view)."""
    s = problem.structure
    n_faces = s.triangles
    unseen = np.flatnonzero(~seen)
    n_frames = len(rows)
    if len(unseen) == 0 or n_frames == 0:
        return np.zeros(0, dtype=np.int64)
    fv = sp.csr_matrix(
        (np.ones(3 * n_faces, dtype=np.int8), (np.repeat(np.arange(n_faces), 3), s.faces.ravel())),
        shape=(n_faces, len(s.vertices)),
    )
    adj = (fv @ fv[unseen].T).tocsr()  # (F, |unseen|): shares a vertex
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    hits = sp.csr_matrix(
        (
            np.ones(int(counts.sum()), dtype=np.int8),
            (np.repeat(np.arange(n_frames), counts), np.concatenate(rows).astype(np.int64)),
        ),
        shape=(n_frames, n_faces),
    )
    pair = (hits @ adj).tocoo()  # frame saw a neighbour of an unseen triangle
    frame, tri = pair.row.astype(np.int64), unseen[pair.col]
    # Facing the eye first (one dot product per pair), then the projection only for those that do.
    corners64 = s.vertices[s.faces]
    normal = np.cross(corners64[:, 1] - corners64[:, 0], corners64[:, 2] - corners64[:, 0])
    offset = np.einsum("ij,ij->i", normal, corners64[:, 0])
    corners_all = corners64.astype(np.float32)  # pixel-level tests: float32 is plenty, and half the memory
    poses = _Poses(views, coarse)
    chunk = 1 << 19  # pairs at a time (bounded memory)
    picked = []
    for i in range(0, len(frame), chunk):
        f, t = frame[i : i + chunk], tri[i : i + chunk]
        facing = np.einsum("ij,ij->i", normal[t], poses.eyes64[f]) > offset[t]
        f, t = f[facing], t[facing]
        picked.append(np.unique(f[_thin_in_view(corners_all[t], f, poses)]))
    return np.unique(np.concatenate(picked)) if picked else np.zeros(0, dtype=np.int64)


class _Poses:
    """Every frame's pose and coarse camera figures, as flat arrays indexed by global frame."""

    def __init__(self, views: list[CameraViews], coarse: list[CameraViews]) -> None:
        def per_frame(get) -> np.ndarray:
            return np.concatenate([np.full(len(v), get(v.camera)) for v in coarse])

        self.eyes64 = np.concatenate([v.eyes for v in views])
        self.eyes = self.eyes64.astype(np.float32)
        forward = np.concatenate([v.forward for v in views])
        up = np.concatenate([v.up for v in views])
        self.forward, self.up = forward.astype(np.float32), up.astype(np.float32)
        self.right = np.cross(forward, up).astype(np.float32)
        self.tan_h = per_frame(lambda c: c.tan_half_fov)
        self.tan_v = per_frame(lambda c: c.tan_half_v)
        self.pixel = per_frame(lambda c: c.pixel_angle)
        self.near = per_frame(lambda c: c.near)


def _thin_in_view(corners: np.ndarray, frame: np.ndarray, poses: _Poses) -> np.ndarray:
    """(P,) True where what of triangle `corners[i]` can lie in the image of frame `frame[i]` is under
    DOUBT_PIXELS coarse pixels across: its projected height (small, or seen edge-on) or the overlap of
    its projected box with the image (cut by the image border). A triangle reaching behind the near
    plane counts as thin (unknown, so rendered again). Facing is tested by the caller."""
    rel = corners - poses.eyes[frame][:, None]
    near = poses.near[frame][:, None]
    z = np.einsum("ikj,ij->ik", rel, poses.forward[frame])
    behind = (z <= near).any(axis=1)
    zs = np.maximum(z, 1e-9)
    u = np.einsum("ikj,ij->ik", rel, poses.right[frame]) / zs
    w = np.einsum("ikj,ij->ik", rel, poses.up[frame]) / zs
    du, dw = u - np.roll(u, 1, axis=1), w - np.roll(w, 1, axis=1)  # the three projected edges
    twice_area = np.abs(du[:, 1] * dw[:, 2] - dw[:, 1] * du[:, 2])
    longest = np.sqrt((du**2 + dw**2).max(axis=1))
    height = twice_area / np.maximum(longest, 1e-12)
    th, tv = poses.tan_h[frame], poses.tan_v[frame]
    over_u = np.minimum(u.max(axis=1), th) - np.maximum(u.min(axis=1), -th)
    over_w = np.minimum(w.max(axis=1), tv) - np.maximum(w.min(axis=1), -tv)
    inside = np.minimum(np.minimum(height, over_u), over_w)
    in_front = (z > near).any(axis=1)
    return in_front & (behind | ((over_u > 0) & (over_w > 0) & (inside < DOUBT_PIXELS * poses.pixel[frame])))


def _compute(
    problem, headings: int, resolution: int, progress=None, exact: bool = False, cancel=None
) -> Reachable:
    """Every waypoint's views at `resolution` (0: each camera's own). Unless `exact`, a first pass
    renders every frame at COARSE pixels wide (about a fifth of the cost) and only the frames in doubt
    (_doubt_frames) are rendered again at full resolution; a triangle seen in either counts."""
    t0 = time.perf_counter()
    points = problem.grid.points
    n_faces = problem.structure.triangles
    service = problem.visibility
    frames0 = service.frames_rendered
    views = waypoint_views(problem, points, headings, resolution=resolution or None)
    per = [len(v) // max(len(points), 1) for v in views]
    two_pass = not exact and all(v.camera.resolution >= 2 * COARSE for v in views)
    stats: dict[str, Any] = {"resolution": resolution, "waypoints": len(points), "headings": headings}
    if not two_pass:
        groups = _per_point_groups(views, len(points))
        point_rows = _render(service, groups, progress, 0, len(groups), 1, cancel)
        stats["method"] = "exact" if exact else "single pass"
    else:
        coarse = [CameraViews(v.camera.scaled(COARSE), v.eyes, v.forward, v.up, v.limits) for v in views]
        n_frames = sum(len(v) for v in views)
        guess = n_frames + FULL_COST * n_frames // 4
        rows = _render(service, _frames(coarse), progress, 0, guess, 1, cancel)
        seen = np.zeros(n_faces, dtype=bool)
        for r in rows:
            seen[r] = True
        t1 = time.perf_counter()
        doubt = _doubt_frames(problem, views, coarse, rows, seen)
        t2 = time.perf_counter()
        # Again at full resolution, one group per waypoint (one bitset read back per waypoint)
        owner = np.concatenate([np.repeat(np.arange(len(points)), k) for k in per])
        # frames are camera-major, so one waypoint's frames are not contiguous: group them by owner
        # (a stable sort keeps each group in frame order, as _subset wants)
        doubt = doubt[np.argsort(owner[doubt], kind="stable")]
        again_points, first = np.unique(owner[doubt], return_index=True)
        groups = [_subset(views, f) for f in np.split(doubt, first[1:])] if len(doubt) else []
        total = n_frames + FULL_COST * len(doubt)
        weight = FULL_COST * len(doubt) // max(len(groups), 1)
        again = _render(service, groups, progress, n_frames, total, weight, cancel)
        if progress is not None:
            progress(total, total)
        counts = np.array([len(r) for r in rows] + [len(r) for r in again], dtype=np.int64)
        m = sp.csr_matrix(
            (
                np.ones(int(counts.sum()), dtype=np.int8),
                (
                    np.repeat(np.concatenate([owner, again_points]), counts),
                    np.concatenate(rows + again).astype(np.int64),
                ),
            ),
            shape=(len(points), n_faces),
        )
        m.sum_duplicates()
        point_rows = [m.indices[m.indptr[i] : m.indptr[i + 1]].astype(np.uint32) for i in range(len(points))]
        stats.update(method="two pass", coarse=COARSE, full_frames=int(len(doubt)), coarse_frames=n_frames)
        stats.update(
            coarse_s=round(t1 - t0, 2), doubt_s=round(t2 - t1, 2), full_s=round(time.perf_counter() - t2, 2)
        )
    seen = np.zeros(n_faces, dtype=bool)
    for r in point_rows:
        seen[r] = True
    stats["frames"] = service.frames_rendered - frames0
    stats["seconds"] = round(time.perf_counter() - t0, 3)
    return Reachable(_fraction(problem, seen), seen, _witnesses(point_rows, n_faces), stats)
