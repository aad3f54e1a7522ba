"""Circling sweeps: one loop hugging the structure per grid level, several levels per plan.

They are the reference model's baseline, the evolutionary planners' seed pool and the source of the
hypervolume reference point. Per z-level of the grid lattice the blocked cells (too close to the
structure, or inside it) and their 8-neighbours are traced from outside with Moore-neighbour tracing
(Jacob's stopping criterion), collinear waypoints are pruned, and for every step dz the loops of
levels 0, dz, 2dz, ... (centred on the structure) form a plan. Geometry only: no coverage.
"""

from __future__ import annotations

import weakref

import numpy as np
from scipy import ndimage

from mocpp_app.energy import path_energy
from mocpp_app.planners.operators import dedupe

# Clockwise (rows grow downwards) Moore neighbourhood, starting straight "up".
OFFSETS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
_OFFSET_INDEX = {o: k for k, o in enumerate(OFFSETS)}
_EIGHT = np.ones((3, 3), dtype=bool)


def trace_outline(mask: np.ndarray) -> list[tuple[int, int]]:
    """Outer boundary cells of the one 8-connected blob in `mask`, in clockwise order.

    Moore-neighbour tracing; stops when the start cell is entered again from the same side as the
    first time (Jacob's criterion). Holes inside the blob are ignored: only the outside is traced.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    padded = np.pad(mask, 1)
    rows, cols = np.nonzero(padded)
    first = np.lexsort((cols, rows))[0]  # row-major scan: the top row's leftmost cell
    start = (int(rows[first]), int(cols[first]))
    p, back = start, _OFFSET_INDEX[(0, -1)]  # entered from the (empty) cell scanned before it
    start_state = (start, back)
    seen: dict[tuple[tuple[int, int], int], int] = {}
    outline = [start]
    for _ in range(8 * padded.size + 8):  # a boundary never has more states than this
        for k in range(1, 9):
            d = (back + k) % 8
            q = (p[0] + OFFSETS[d][0], p[1] + OFFSETS[d][1])
            if padded[q]:
                prev = OFFSETS[(d - 1) % 8]  # the last empty cell examined becomes the backtrack
                back = _OFFSET_INDEX[(p[0] + prev[0] - q[0], p[1] + prev[1] - q[1])]
                p = q
                break
        else:
            return [(start[0] - 1, start[1] - 1)]  # an isolated cell
        state = (p, back)
        if state == start_state:  # Jacob's criterion
            break
        if state in seen:  # the walk joined its cycle without passing the start state again
            outline = outline[seen[state] :]
            break
        seen[state] = len(outline)
        outline.append(p)
    if len(outline) > 1 and outline[-1] == outline[0]:
        outline.pop()
    if start in outline:  # a cycle found by the fallback: begin it at the start cell
        k = outline.index(start)
        outline = outline[k:] + outline[:k]
    return [(r - 1, c - 1) for r, c in outline]


def blob_outlines(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """The outline of every 8-connected blob of `mask`, blobs in scan order of their first cell."""
    labels, n = ndimage.label(np.asarray(mask, dtype=bool), structure=_EIGHT)
    return [trace_outline(labels == k) for k in range(1, n + 1)]


def prune_collinear(loop: np.ndarray) -> np.ndarray:
    """Drop the points of a closed loop (K, d) that lie on the straight line between their neighbours."""
    loop = np.asarray(loop)
    if len(loop) < 3:
        return loop
    before = loop - np.roll(loop, 1, axis=0)
    after = np.roll(loop, -1, axis=0) - loop
    cross = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
    straight = (cross == 0) & (np.einsum("ij,ij->i", before[:, :2], after[:, :2]) > 0)
    return loop[~straight]


def level_loops(blocked: np.ndarray) -> list[list[tuple[int, int]]]:
    """Closed outlines around a level's blocked cells dilated by their 8-neighbours (one per blob)."""
    return blob_outlines(ndimage.binary_dilation(blocked, structure=_EIGHT))


def blocked_cells(problem) -> np.ndarray:
    """(nx, ny, nz) bool: lattice cells removed from the grid for being too close to (or inside) the
    structure. Cells removed only because no geometry lies within the far plane are not blocked
    (mirrors build_grid's own far test, so the two always agree)."""
    grid = problem.grid
    removed = grid.index_of_cells() < 0
    if not problem.settings.drop_far_points:
        return removed
    flat = grid.lattice_positions().reshape(-1, 3)
    far = (
        problem.distance.nearest(flat, reach=problem.settings.camera_far) > problem.settings.camera_far
    ).reshape(grid.shape)
    return removed & ~far


def _loop_ids(loop: list[tuple[int, int]], ids2d: np.ndarray) -> list[int]:
    """Grid IDs of a loop's cells (cells that are not grid points skipped), collinear waypoints
    pruned, closed by returning to its first waypoint."""
    if not loop:
        return []
    cells = np.array(loop, dtype=np.int64).reshape(-1, 2)
    cells = cells[ids2d[cells[:, 0], cells[:, 1]] >= 0]
    if len(cells) == 0:
        return []
    cells = prune_collinear(cells)
    wp = ids2d[cells[:, 0], cells[:, 1]]
    closed = np.r_[wp, wp[:1]] if len(wp) > 2 else wp
    return [int(v) for v in closed]


_POOL: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_LEVELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def level_plans(problem) -> list[list[int]]:
    """One closed loop of waypoint IDs per lattice level that has blocked cells, bottom to top
    (several blobs in a level are visited one after the other); memoised per problem."""
    cached = _LEVELS.get(problem)
    if cached is None:
        cached = _LEVELS[problem] = _trace_levels(problem)
    return [list(p) for p in cached]


def _trace_levels(problem) -> list[list[int]]:
    blocked = blocked_cells(problem)
    ids = problem.grid.index_of_cells()
    levels = []
    for k in range(blocked.shape[2]):
        if not blocked[:, :, k].any():
            continue
        plan: list[int] = []
        for loop in level_loops(blocked[:, :, k]):
            plan.extend(_loop_ids(loop, ids[:, :, k]))
        if len(plan) >= 2:
            levels.append(plan)
    return levels


def circling_plans(problem) -> list[list[int]]:
    """All circling plans (dz = 1 .. number of levels), as waypoint IDs; memoised per problem."""
    cached = _POOL.get(problem)
    if cached is not None:
        return [list(p) for p in cached]
    levels = level_plans(problem)
    n = len(levels)
    plans = []
    for dz in range(1, n + 1):
        offset = ((n - 1) % dz) // 2  # centre the chosen levels on the structure's height
        plan = dedupe(v for level in levels[offset::dz] for v in level)
        if len(plan) >= 2:
            plans.append(plan)
    _POOL[problem] = plans
    return [list(p) for p in plans]


def colliding_edges(problem, plan: list[int]) -> int:
    """How many of a plan's edges pass within the safety buffer (geometry alone, no coverage)."""
    pts, _ = problem.positions(plan)
    if len(pts) < 2:
        return 0
    clear = problem.distance.segments_clear(pts[:-1], pts[1:], problem.settings.safety_buffer)
    return int((~clear).sum())


def plan_energies(problem, plans: list[list[int]]) -> np.ndarray:
    """Energy (with collision penalties) of plans from geometry alone: no coverage is computed."""
    out = []
    for plan in plans:
        pts, _ = problem.positions(plan)
        energy = path_energy(pts, problem.settings.w_trans, problem.settings.w_rot)
        out.append(energy + colliding_edges(problem, plan) * problem.collision_penalty)
    return np.array(out, dtype=float)
