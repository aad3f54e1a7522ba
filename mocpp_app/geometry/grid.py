"""The candidate-waypoint grid: a regular lattice in the padded bounding box, away from the structure."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocpp_app.errors import MocppError
from mocpp_app.geometry.distance import MeshDistance
from mocpp_app.geometry.structure import Structure
from mocpp_app.settings import ModelSettings


@dataclass(frozen=True, eq=False)
class CandidateGrid:
    """Candidate waypoints: `points[i]` sits at lattice cell `cells[i]` of a (nx, ny, nz) lattice."""

    points: np.ndarray  # (N, 3)
    cells: np.ndarray  # (N, 3) integer lattice coordinates
    origin: np.ndarray  # (3,) position of cell (0, 0, 0)
    spacing: float
    shape: tuple[int, int, int]

    @property
    def count(self) -> int:
        return len(self.points)

    def describe(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "wp_interval": round(self.spacing, 6),  # the reference model's name for the spacing
            "spacing": round(self.spacing, 6),
            "shape": list(self.shape),
            "origin": [round(float(x), 6) for x in self.origin],
        }

    def lattice_positions(self) -> np.ndarray:
        """Every lattice position (nx, ny, nz, 3), kept or not (circling traces the blocked cells)."""
        axes = [self.origin[k] + self.spacing * np.arange(self.shape[k]) for k in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_of_cells(self) -> np.ndarray:
        """(nx, ny, nz) array holding each cell's waypoint ID, or -1 where the cell was removed."""
        ids = np.full(self.shape, -1, dtype=np.int64)
        ids[tuple(self.cells.T)] = np.arange(self.count)
        return ids

    def neighbours(self) -> tuple[np.ndarray, ...]:
        """For each waypoint, the IDs of the kept waypoints among its 26 lattice neighbours (what the
        planners' local moves step to)."""
        offsets = np.array([o for o in itertools.product((-1, 0, 1), repeat=3) if any(o)])
        cells = self.cells[:, None, :] + offsets[None]  # (N, 26, 3)
        inside = np.all((cells >= 0) & (cells < np.array(self.shape)), axis=2)
        ids = np.full(inside.shape, -1, dtype=np.int64)
        ids[inside] = self.index_of_cells()[tuple(cells[inside].T)]
        return tuple(row[row >= 0] for row in ids)


# A lattice coarser than this many far planes is refused: no waypoint would see what lies between
# it and its neighbours (the sign of a mesh not in metres). And a lattice holding more than
# MAX_CELLS_FACTOR x volume_scaling cells is refused: the padded box is too thin for the spacing.
MAX_SPACING_FARS = 10.0
MAX_CELLS_FACTOR = 10.0
ENCLOSED_BATCH = 16_384  # points per ray batch in `enclosed` (26 rays each)


def lattice_box(structure: Structure, settings: ModelSettings) -> tuple[np.ndarray, float, tuple[int, ...]]:
    """(origin, spacing, shape) of the lattice, or a one-line MocppError when it makes no sense:
    a padded box without volume, spacing over MAX_SPACING_FARS far planes, or more cells than
    MAX_CELLS_FACTOR x volume_scaling (memory and time follow the cells)."""
    lo, hi = structure.bounds.copy()
    lo[:2] -= settings.pad
    hi[:2] += settings.pad
    hi[2] += settings.pad
    volume = float(np.prod(hi - lo))
    box = " x ".join(f"{x:.4g}" for x in hi - lo)
    if not (np.isfinite(volume) and volume > 0):
        raise MocppError(f"the padded box ({box} m) has no volume: the mesh is flat; give --pad > 0")
    spacing = float(np.cbrt(volume / settings.volume_scaling))
    far = settings.camera_far  # the rig's largest far plane (--cameras), else --far
    if spacing > MAX_SPACING_FARS * far:
        raise MocppError(
            f"grid spacing {spacing:.4g} m is over {MAX_SPACING_FARS:g} times the far plane"
            f" ({far:g} m) for a structure {structure.longest_side:.4g} m long: if the mesh is"
            " not in metres give --units (e.g. mm); else raise --volume-scaling or --far"
        )
    shape = tuple(int(np.floor((hi[k] - lo[k]) / spacing + 1e-9)) + 1 for k in range(3))
    cells = float(np.prod(np.array(shape, dtype=np.float64)))
    if cells > MAX_CELLS_FACTOR * settings.volume_scaling + 1000:
        raise MocppError(
            f"the padded box ({box} m) is too thin for a lattice of about {settings.volume_scaling:g} cells"
            f" (it would take {cells:.3g}); raise --pad"
        )
    return lo, spacing, shape


def build_grid(structure: Structure, settings: ModelSettings, distance: MeshDistance) -> CandidateGrid:
    """Lattice over the box padded by `pad` in x, y and on top (never below the base), spaced so about
    `volume_scaling` cells fill it; points within `buffer` of the mesh or enclosed by it are removed,
    and (if `drop_far_points`) so are points with no geometry within the far plane (the largest
    far of the cameras: a rig's own, else --far)."""
    lo, spacing, shape = lattice_box(structure, settings)
    cells = np.indices(shape).reshape(3, -1).T
    points = lo + spacing * cells
    keep = distance.points_clear(points, settings.buffer)
    if settings.drop_far_points:
        far = settings.camera_far
        keep &= distance.nearest(points, far) <= far
    keep[keep] &= ~enclosed(structure, points[keep])
    return CandidateGrid(points[keep], cells[keep], lo, spacing, shape)  # type: ignore[arg-type]


def enclosed(structure: Structure, points: np.ndarray) -> np.ndarray:
    """True for points from which every one of 26 lattice directions hits the mesh (inside or sealed)."""
    from mocpp_app.geometry.raycast import RayScene

    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    dirs = np.array([d for d in np.ndindex(3, 3, 3) if d != (1, 1, 1)], dtype=np.float64) - 1.0
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    scene = RayScene(structure.vertices, structure.faces)
    out = np.empty(len(points), dtype=bool)
    for s in range(0, len(points), ENCLOSED_BATCH):  # bounded ray arrays for any grid size
        out[s : s + ENCLOSED_BATCH] = (scene.first_hits_from(points[s : s + ENCLOSED_BATCH], dirs) >= 0).all(
            axis=1
        )
    return out
