"""Exact distance tests between points or segments and the mesh.

A KD-tree over the centroids of a finely subdivided copy of the mesh gives fast two-sided bounds;
only points in the ambiguous band get an exact closest-point query. Segments are tested at sample
points with a Lipschitz margin, so a segment reported clear is never closer than the threshold.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mocpp_app.geometry.structure import Structure


def bisect_to_size(tri: np.ndarray, max_edge: float, max_rounds: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Split triangles (T, 3, 3) at the midpoint of their longest edge until no edge exceeds
    `max_edge`; returns the pieces and the index of the triangle each piece came from.
    Unlike 1-to-4 subdivision, a long sliver becomes ~length/max_edge pieces, not its square."""
    parent = np.arange(len(tri))
    done, done_parent = [], []
    for _ in range(max_rounds):
        edges = np.roll(tri, -1, axis=1) - tri  # edge k runs from vertex k to vertex k+1
        lengths = np.linalg.norm(edges, axis=2)
        long = lengths.max(axis=1) > max_edge
        done.append(tri[~long])
        done_parent.append(parent[~long])
        tri, parent = tri[long], parent[long]
        if len(tri) == 0:
            break
        k = lengths[long].argmax(axis=1)
        rows = np.arange(len(tri))
        vi, vj, vo = tri[rows, k], tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
        mid = 0.5 * (vi + vj)
        tri = np.concatenate([np.stack([vi, mid, vo], axis=1), np.stack([mid, vj, vo], axis=1)])
        parent = np.concatenate([parent, parent])
    done.append(tri)
    done_parent.append(parent)
    return np.concatenate(done), np.concatenate(done_parent)


class MeshDistance:
    """Answers "is this point (segment) farther than d from the structure?" exactly (conservatively)."""

    def __init__(self, structure: Structure, max_edge: float | None = None) -> None:
        self.structure = structure
        # Coarser pieces mean a wider ambiguous band (more exact queries) but a smaller tree.
        self.max_edge = max_edge or float(min(1.0, structure.longest_side / 8.0))
        tri, _ = bisect_to_size(structure.vertices[structure.faces], self.max_edge)
        centroids = tri.mean(axis=1)
        # Every point of a sub-triangle lies within `radius` of its centroid.
        self.radius = float(np.linalg.norm(tri - centroids[:, None, :], axis=2).max())
        self._pieces = tri
        self._tree = cKDTree(centroids)

    def distances(self, points: np.ndarray, threshold: float | np.ndarray) -> np.ndarray:
        """Distances to the mesh, exact wherever they decide the comparison with `threshold`.

        Where the KD bounds already decide it (clearly nearer or clearly farther), a bound on the
        same side of the threshold is returned instead, so `distances(p, t) > t` is always exact.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        threshold = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (len(points),))
        reach = float(threshold.max(initial=0.0)) + 2 * self.radius + 1e-9
        upper, _ = self._tree.query(points, distance_upper_bound=reach)
        upper = np.where(np.isfinite(upper), upper, reach + 1.0)
        lower = upper - self.radius
        out = np.where(lower > threshold, lower, upper)
        ambiguous = (lower <= threshold) & (upper > threshold)
        if ambiguous.any():
            out[ambiguous] = self._exact(points[ambiguous], upper[ambiguous])
        return out

    def _exact(self, points: np.ndarray, upper: np.ndarray, max_pairs: int = 2_000_000) -> np.ndarray:
        """Exact distances: the nearest point lies on a piece whose centroid is within upper + radius."""
        out = np.empty(len(points))
        neighbours = self._tree.query_ball_point(points, upper + self.radius + 1e-9)
        counts = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(points))
        start = 0
        while start < len(points):  # chunks bound the (point, piece) pair arrays
            stop = start + max(1, int(np.searchsorted(np.cumsum(counts[start:]), max_pairs)))
            idx = np.concatenate(neighbours[start:stop]).astype(np.int64)
            owner = np.repeat(np.arange(start, stop), counts[start:stop])
            closest = trimesh.triangles.closest_point(self._pieces[idx], points[owner])
            d = np.linalg.norm(closest - points[owner], axis=1)
            best = np.full(stop - start, np.inf)
            np.minimum.at(best, owner - start, d)
            out[start:stop] = best
            start = stop
        return out

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """Approximate distances (within `radius`) for display and filtering by far-plane reach."""
        d, _ = self._tree.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return d

    def points_clear(self, points: np.ndarray, threshold: float) -> np.ndarray:
        """True where a point is farther than `threshold` from the structure."""
        return self.distances(points, threshold) > threshold

    def segments_clear(
        self, a: np.ndarray, b: np.ndarray, threshold: float, step: float = 0.25
    ) -> np.ndarray:
        """True where the whole segment a-b stays farther than `threshold` from the structure.

        Samples every `step` metres; any point of the segment is within step/2 of a sample, so
        requiring sample distances > threshold + step/2 never reports a colliding segment clear.
        """
        a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
        lengths = np.linalg.norm(b - a, axis=1)
        counts = np.maximum(2, np.ceil(lengths / step).astype(int) + 1)
        seg = np.repeat(np.arange(len(a)), counts)
        starts = np.cumsum(counts) - counts
        t = (np.arange(counts.sum()) - np.repeat(starts, counts)) / np.repeat(counts - 1, counts)
        samples = a[seg] + t[:, None] * (b - a)[seg]
        margin = 0.5 * lengths / np.maximum(counts - 1, 1)
        need = threshold + margin[seg]
        upper, _ = self._tree.query(samples, distance_upper_bound=float(need.max()) + 2 * self.radius + 1e-9)
        upper = np.where(np.isfinite(upper), upper, np.inf)
        # A centroid within `need` (it lies on the mesh): too close to call clear, conservatively.
        too_close = np.logical_or.reduceat(upper <= need, starts)
        sample_clear = upper - self.radius > need
        undecided = ~too_close & ~np.logical_and.reduceat(sample_clear, starts)
        check = undecided[seg] & ~sample_clear
        if check.any():  # exact distances only where the bounds cannot decide a segment
            sample_clear[check] = self._exact(samples[check], upper[check]) > need[check]
        ok = sample_clear & ~too_close[seg]
        return np.logical_and.reduceat(ok, starts) if len(a) else np.zeros(0, dtype=bool)
