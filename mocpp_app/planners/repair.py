"""Repair of one plan: make it see patches it misses that are known to be visible, at the least energy
per area gained (the memetic step that trades along the front: refinement never adds coverage).

A near-complete evolved plan typically misses one or two small patches (on the sphere: a few
triangles of the top cap that only the down camera sees, from right above), and the plans that do
see them pay for it with a whole extra loop. Repair inserts a viewpoint for each patch into the path
where the detour is shortest; the refinement (planners/refine.py) then takes out what the detour
costs beyond what it must. A patch is a connected set (sharing vertices) of missed triangles that
some other plan of the run sees (`known`): a triangle no plan sees may be out of every camera's
reach, and trying it would spend the budget on the impossible.

Viewpoints are made from the rig, so any camera set works: for each camera, the eye that puts the
patch's area-weighted centre on the camera's axis, the camera turned (pitch and yaw offset as the
rig says) to face the patch's mean normal, at a few standoffs within the camera's useful range (its
far plane, and the distance at which the GSD limit is met head-on). The robot's heading follows its
edge (the horizontal camera looks perpendicular to it), so a viewpoint is inserted both as one
waypoint and as a short pass along the edge direction that turns the camera to the patch. Every
candidate is scored by the real coverage engine (`InspectionProblem.evaluate_many`, one batch per
step) and must not add collisions. No randomness: the same plan, problem and budget give the same
result.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mocpp_app.coverage.views import camera_axes, yawed
from mocpp_app.energy import path_energies

STANDOFFS = (0.3, 0.5)  # fractions of a camera's useful range
PASS_HALF_LENGTH = 1.0  # metres either side of the viewpoint along the pass
INSERT_POSITIONS = 2  # path positions tried per viewpoint and insert form, cheapest first
PATCHES_PER_STEP = 2  # largest untried patches given candidates per step
BATCH = 8  # candidates scored per engine call, cheapest first (their new edges render together)
MIN_FACING = 0.5  # a camera is used when its axis is within 60 degrees of facing the patch


@dataclass(frozen=True)
class RepairResult:
    """The repaired plan and its real scores (the start's if nothing was gained)."""

    waypoints: np.ndarray
    coverage_score: float
    energy: float
    collisions: int
    inserted: int  # viewpoints inserted
    evaluations: int  # candidate plans scored


def patches(faces: np.ndarray, missed: np.ndarray) -> list[np.ndarray]:
    """Triangle indices of each connected patch (sharing a vertex) of the `missed` (F,) bool mask."""
    idx = np.flatnonzero(missed)
    if not len(idx):
        return []
    n = len(idx)
    rows = np.repeat(np.arange(n), 3)
    incidence = sp.csr_matrix((np.ones(3 * n), (rows, faces[idx].ravel())), shape=(n, int(faces.max()) + 1))
    _, label = connected_components(incidence @ incidence.T, directed=False)
    order = np.argsort(label, kind="stable")
    cuts = np.flatnonzero(np.diff(label[order])) + 1
    return np.split(idx[order], cuts)


def useful_range(camera, max_gsd_mm: float) -> float:
    """How far a camera sees usefully: its far plane, or nearer where the GSD limit is met head-on."""
    reach = float(camera.far)
    if max_gsd_mm > 0:
        reach = min(reach, max_gsd_mm / (1000.0 * camera.pixel_angle))
    return reach


def viewpoints(problem, tris: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(eye, pass direction) pairs that face the patch `tris` with each camera of the rig that can
    face it (axis within 60 degrees of the mean normal), at each standoff. The camera aims at the
    patch triangle nearest the patch's area-weighted centre, and faces the mean normal of the patch
    within its footprint there (a large patch, e.g. a whole cap, is curved: its centre may lie
    inside the structure, and its mean normal is not any part's)."""
    s = problem.settings
    v = problem.structure.vertices[problem.structure.faces[tris]]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length 2 x area
    weight = np.linalg.norm(normals, axis=1)
    centroids = v.mean(axis=1)
    mean = (centroids * weight[:, None]).sum(axis=0) / max(float(weight.sum()), 1e-300)
    aim = centroids[np.argmin(np.linalg.norm(centroids - mean, axis=1))]
    out = []
    for cam in s.cameras():
        reach = useful_range(cam, s.max_gsd_mm)
        for f in STANDOFFS:
            d = max(f * reach, s.safety_buffer + 0.5)
            near = np.linalg.norm(centroids - aim, axis=1) <= d * max(cam.tan_half_fov, cam.tan_half_v)
            normal = normals[near].sum(axis=0)
            unit = normal / max(float(np.linalg.norm(normal)), 1e-300)
            facing = -unit
            facing[2] = 0.0
            if np.linalg.norm(facing) < 1e-6:  # the part faces up or down: look from outside in
                facing = problem.structure.centre - aim
                facing[2] = 0.0
            if np.linalg.norm(facing) < 1e-9:
                facing = np.array([1.0, 0.0, 0.0])
            facing /= np.linalg.norm(facing)
            forward, _ = camera_axes(facing[None], cam.pitch_deg)
            if float(forward[0] @ -unit) < MIN_FACING:
                continue  # this camera would see the part edge-on at best
            look = yawed(facing[None], -cam.yaw_offset_deg)[0]  # the horizontal look turning cam to facing
            along = np.array([-look[1], look[0], 0.0])  # an edge this way looks sideways, along `look`
            out.append((aim - forward[0] * d, along))
    return out


def inserted_at(n: int, m: int) -> np.ndarray:
    """(n + 1, n + m) indices into a table of n path points then m new ones: row i is the path with
    the new points inserted before point i (row n: after the last)."""
    j = np.arange(n + m)[None, :]
    i = np.arange(n + 1)[:, None]
    return np.where(j < i, j, np.where(j < i + m, n + j - i, j - m))


def insertions(
    points: np.ndarray, eye: np.ndarray, along: np.ndarray, w_trans: float, w_rot: float
) -> list[tuple[float, np.ndarray]]:
    """The path with the viewpoint inserted where it adds the least energy: as one waypoint, and as
    a pass either way along `along`, at every position of the open path, its two ends included (a
    viewpoint past an end costs one leg and one turn, not a detour there and back). Every position
    is priced by the energy model (turns included, one vectorised batch per form); the
    INSERT_POSITIONS cheapest of each form are kept, as (energy, path), cheapest first."""
    step = PASS_HALF_LENGTH * along
    out: list[tuple[float, np.ndarray]] = []
    for ins in (eye[None], np.array([eye - step, eye + step]), np.array([eye + step, eye - step])):
        paths = np.concatenate([points, ins])[inserted_at(len(points), len(ins))]
        energies = path_energies(paths, w_trans, w_rot)
        cheapest = np.argsort(energies, kind="stable")[:INSERT_POSITIONS]
        out.extend((float(energies[i]), paths[i]) for i in cheapest)
    return sorted(out, key=lambda t: t[0])


def candidates(problem, points: np.ndarray, todo: list[np.ndarray]) -> list[tuple[float, np.ndarray]]:
    """(energy, path) of every insertion into `points` of a clear viewpoint of each patch in `todo`
    (above the structure's base, its pass outside the safety buffer), cheapest first."""
    s = problem.settings
    base = problem.structure.vertices[:, 2].min()  # no waypoint below the structure's base
    out: list[tuple[float, np.ndarray]] = []
    for tris in todo:
        for eye, along in viewpoints(problem, tris):
            ends = np.array([eye - PASS_HALF_LENGTH * along, eye, eye + PASS_HALF_LENGTH * along])
            if ends[:, 2].min() < base:
                continue
            if not problem.distance.segments_clear(ends[:-1], ends[1:], s.safety_buffer).all():
                continue
            out.extend(insertions(points, eye, along, s.w_trans, s.w_rot))
    return sorted(out, key=lambda t: t[0])


def best_insertion(
    problem,
    ev,
    cands: list[tuple[float, np.ndarray]],
    most_gain: float,
    max_evaluations: int,
    cancel: threading.Event | None = None,
    batch: int = BATCH,
) -> tuple[tuple[float, np.ndarray, object] | None, int]:
    """The candidate (rate, path, Evaluation) adding the least energy per coverage score gained over
    the plan scored `ev`, no collision added, and the candidates scored. `cands` are scored cheapest
    first, `batch` at a time, until none left can beat the best rate found, taking a candidate that
    adds energy E to gain at most `most_gain` (its rate is then at least E / most_gain). Scoring them
    all spent most of the repair's budget on detours dearer than the first good one."""
    best, evaluations = None, 0
    for at in range(0, len(cands), batch):
        chunk = cands[at : at + batch][: max_evaluations - evaluations]
        if not chunk or (best is not None and (chunk[0][0] - ev.energy) / most_gain >= best[0]):
            break
        evs = problem.evaluate_many([path for _, path in chunk])
        evaluations += len(chunk)
        for (_, cand), e in zip(chunk, evs):
            gain = ev.coverage_score - e.coverage_score
            if gain > 1e-12 and e.collisions <= ev.collisions:
                rate = (e.energy - ev.energy) / gain
                if best is None or rate < best[0]:
                    best = (rate, cand, e)
        if cancel is not None and cancel.is_set():
            break
    return best, evaluations


def cover_missed(
    problem,
    points: np.ndarray,
    known: np.ndarray,
    max_evaluations: int,
    cancel: threading.Event | None = None,
) -> RepairResult:
    """Insert viewpoints into `points` (N, 3) for the patches it misses among the `known` (F,) bool
    triangles, one patch per step (the PATCHES_PER_STEP largest untried give candidates), each step
    the candidate with the least energy added per area gained (`best_insertion`, taking a detour to
    gain at most the known triangles missed: what no plan of the run sees, a detour made for another
    patch rarely does, and then little), until none is left, none gains, or `max_evaluations`
    candidates have been scored."""
    areas = np.asarray(problem.face_areas, dtype=float)
    total = max(float(areas.sum()), 1e-300)
    cur = np.asarray(points, dtype=float)
    ev = problem.evaluate(cur)
    tried: set[int] = set()  # patches (by their first triangle) no candidate helped
    evaluations = inserted = 0
    while evaluations < max_evaluations and not (cancel is not None and cancel.is_set()):
        missed = known & ~ev.covered
        todo = [p for p in patches(problem.structure.faces, missed) if int(p[0]) not in tried]
        if not todo:
            break
        todo = sorted(todo, key=lambda p: -float(areas[p].sum()))[:PATCHES_PER_STEP]
        most_gain = max(min(ev.coverage_score, float(areas[missed].sum()) / total), 1e-300)
        cands = candidates(problem, cur, todo)
        best, n = best_insertion(problem, ev, cands, most_gain, max_evaluations - evaluations, cancel)
        evaluations += n
        if best is None:
            tried.update(int(p[0]) for p in todo)
            continue
        cur, ev = best[1], best[2]
        inserted += 1
    return RepairResult(cur, ev.coverage_score, ev.energy, ev.collisions, inserted, evaluations)
