"""Exact distance tests between points or segments and the mesh.

A KD-tree over the centroids of a subdivided copy of the mesh gives fast two-sided bounds; only
points in the ambiguous band get an exact closest-point query (against the original triangles).
Segments are tested at sample points with a Lipschitz margin, so a segment reported clear is never
closer than the threshold.

The size is bounded whatever the mesh's units or area: pieces are at most 1 m (or 1/8 of the longest
side) while that keeps them within a budget (MAX_PIECES, or two per triangle for bigger meshes);
past it, they grow until they fit. Bigger pieces only widen the band that needs exact queries: the
answers stay exact. Exact queries run in chunks of bounded size, and segments are refined from the
whole segment down to the samples only where the mesh is near, so neither the pair arrays nor the
samples of a long segment are ever held at once.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure

MAX_PIECES = 2_000_000  # distance pieces for meshes up to a million triangles (2 per triangle above)
MAX_PAIRS = 250_000  # (point, triangle) pairs per exact closest-point batch (~100 MB of temporaries)
MAX_SEGMENT = 1e12  # metres: longer segments (or non-finite ones) are refused
FLAT_SAMPLES = 1024  # segment samples tested all at once (quicker when few); more are refined


def _bisect(
    tri: np.ndarray, max_edge: float, max_rounds: int, max_pieces: int | None
) -> tuple[np.ndarray, np.ndarray] | None:
    """bisect_to_size; None as soon as the pieces are known to exceed `max_pieces`."""
    parent = np.arange(len(tri))
    done, done_parent = [], []
    n_done = 0
    for _ in range(max_rounds):
        edges = np.roll(tri, -1, axis=1) - tri  # edge k runs from vertex k to vertex k+1
        lengths = np.linalg.norm(edges, axis=2)
        long = lengths.max(axis=1) > max_edge
        done.append(tri[~long])
        done_parent.append(parent[~long])
        n_done += len(done[-1])
        tri, parent = tri[long], parent[long]
        if len(tri) == 0:
            break
        if max_pieces is not None and n_done + 2 * len(tri) > max_pieces:
            return None  # every live triangle splits into at least two pieces
        k = lengths[long].argmax(axis=1)
        rows = np.arange(len(tri))
        vi, vj, vo = tri[rows, k], tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
        mid = 0.5 * (vi + vj)
        tri = np.concatenate([np.stack([vi, mid, vo], axis=1), np.stack([mid, vj, vo], axis=1)])
        parent = np.concatenate([parent, parent])
    done.append(tri)
    done_parent.append(parent)
    return np.concatenate(done), np.concatenate(done_parent)


def bisect_to_size(
    tri: np.ndarray, max_edge: float, max_rounds: int = 64, max_pieces: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Split triangles (T, 3, 3) at the midpoint of their longest edge until no edge exceeds
    `max_edge`; returns the pieces and the index of the triangle each piece came from.
    Unlike 1-to-4 subdivision, a long sliver becomes ~length/max_edge pieces, not its square.
    The count grows with area / max_edge^2, so it is capped (default max(MAX_PIECES, 2 T)): past
    the cap the edge bound is raised until the pieces fit (see bisect_within)."""
    budget = max_pieces if max_pieces is not None else max(MAX_PIECES, 2 * len(tri))
    pieces, parent, _ = bisect_within(tri, max_edge, budget, max_rounds)
    return pieces, parent


def _start_edge(tri: np.ndarray, max_edge: float, budget: int) -> float:
    """The smallest edge bound, from `max_edge` up, that the area allows within `budget` pieces: a
    piece whose longest edge is e has area at most (sqrt(3)/4) e^2, so fewer pieces than that cannot
    cover the area. A mesh that fits is cut exactly as asked."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    return max(float(max_edge), float(np.sqrt(area / (np.sqrt(3.0) / 4.0 * budget))))


def bisect_within(
    tri: np.ndarray, max_edge: float, max_pieces: int, max_rounds: int = 64
) -> tuple[np.ndarray, np.ndarray, float]:
    """Bisection with at most max(max_pieces, len(tri)) pieces: `max_edge` is raised (first to
    what the area allows, then doubled) until the pieces fit. Returns pieces, parents, the edge used.
    A failed try stops as soon as it is over budget, so the work and memory stay O(max_pieces)."""
    tri = np.asarray(tri, dtype=np.float64)
    budget = max(int(max_pieces), len(tri))
    if len(tri) == 0:
        return tri.reshape(0, 3, 3), np.zeros(0, dtype=np.int64), float(max_edge)
    edge = _start_edge(tri, max_edge, budget)
    while True:
        out = _bisect(tri, edge, max_rounds, budget)
        if out is not None:
            return out[0], out[1], edge
        edge *= 2.0


def _centroids_within(
    tri: np.ndarray, max_edge: float, max_pieces: int, max_rounds: int = 64, batch: int = 1 << 17
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """What MeshDistance keeps of bisect_within's pieces (centroids, parents, the largest distance
    from a centroid to its piece's corners, the edge used), computed batch by batch so only
    `batch` triangles are being split at a time: the same pieces in another order, without the
    (pieces, 3, 3) arrays."""
    tri = np.asarray(tri, dtype=np.float64)
    budget = max(int(max_pieces), len(tri))
    edge = _start_edge(tri, max_edge, budget)
    while True:
        out = _stream(tri, edge, max_rounds, budget, batch)
        if out is not None:
            return (*out, edge)
        edge *= 2.0


def _stream(
    tri: np.ndarray, max_edge: float, max_rounds: int, budget: int, batch: int
) -> tuple[np.ndarray, np.ndarray, float] | None:
    cents, parents, radius, n_done = [], [], 0.0, 0
    stack = [
        (tri[s : s + batch], np.arange(s, min(s + batch, len(tri))), 0) for s in range(0, len(tri), batch)
    ]
    stack.reverse()
    live = len(tri)
    while stack:
        t, par, depth = stack.pop()
        live -= len(t)
        lengths = np.linalg.norm(np.roll(t, -1, axis=1) - t, axis=2)
        long = lengths.max(axis=1) > max_edge if depth < max_rounds else np.zeros(len(t), dtype=bool)
        done = t[~long]
        c = done.mean(axis=1)
        if len(done):
            radius = max(radius, float(np.linalg.norm(done - c[:, None, :], axis=2).max()))
        cents.append(c)
        parents.append(par[~long])
        n_done += len(done)
        t, par = t[long], par[long]
        if n_done + live + 2 * len(t) > budget:
            return None  # every live triangle ends as at least one piece, these as two
        if len(t) == 0:
            continue
        k = lengths[long].argmax(axis=1)
        rows = np.arange(len(t))
        vi, vj, vo = t[rows, k], t[rows, (k + 1) % 3], t[rows, (k + 2) % 3]
        mid = 0.5 * (vi + vj)
        halves = np.concatenate([np.stack([vi, mid, vo], axis=1), np.stack([mid, vj, vo], axis=1)])
        par = np.concatenate([par, par])
        for s in range(0, len(halves), batch):
            stack.append((halves[s : s + batch], par[s : s + batch], depth + 1))
            live += len(stack[-1][0])
    return np.concatenate(cents), np.concatenate(parents), radius


class MeshDistance:
    """Answers "is this point (segment) farther than d from the structure?" exactly (conservatively).

    Points: `points_clear(p, d)` is exactly `distance(p, mesh) > d`. Segments: `segments_clear` never
    reports a colliding segment clear (see there)."""

    def __init__(
        self, structure: Structure, max_edge: float | None = None, max_pieces: int | None = None
    ) -> None:
        self.structure = structure
        self._vertices = np.asarray(structure.vertices, dtype=np.float64)
        self._faces = np.asarray(structure.faces, dtype=np.int64)
        self._wanted_edge = max_edge or float(min(1.0, structure.longest_side / 8.0))
        self._budget = max_pieces or max(MAX_PIECES, 2 * len(self._faces))

    @cached_property
    def _index(self) -> tuple[cKDTree, np.ndarray, float, float]:
        """(tree over piece centroids, parent triangle per piece, radius, edge used), built at the
        first query: a grid refused for its settings never pays for it."""
        # Coarser pieces mean a wider ambiguous band (more exact queries) but a smaller tree.
        # Every point of a piece lies within `radius` of its centroid.
        centroids, parent, radius, edge = _centroids_within(
            self._vertices[self._faces], self._wanted_edge, self._budget
        )
        parent = parent.astype(np.int32 if len(self._faces) < 2**31 else np.int64)
        return cKDTree(centroids), parent, radius, edge

    @property
    def _tree(self) -> cKDTree:
        return self._index[0]

    @property
    def _parent(self) -> np.ndarray:
        return self._index[1]

    @property
    def radius(self) -> float:
        """Every point of a piece lies within this of the piece's centroid (the bounds' slack)."""
        return self._index[2]

    @property
    def max_edge(self) -> float:
        """The pieces' longest edge bound actually used (raised from 1 m only to fit the budget)."""
        return self._index[3]

    @property
    def pieces(self) -> int:
        return int(self._index[0].n)

    def distances(self, points: np.ndarray, threshold: float | np.ndarray) -> np.ndarray:
        """Distances to the mesh, exact wherever they decide the comparison with `threshold`.

        Where the KD bounds already decide it (clearly nearer or clearly farther), a bound on the
        same side of the threshold is returned instead, so `distances(p, t) > t` is always exact;
        a value above the threshold is never more than the true distance.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        threshold = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (len(points),))
        reach = float(threshold.max(initial=0.0)) + 2 * self.radius + 1e-9
        upper, _ = self._tree.query(points, distance_upper_bound=reach)
        upper = np.where(np.isfinite(upper), upper, reach)  # none within reach: true > reach - radius
        lower = upper - self.radius
        out = np.where(lower > threshold, lower, upper)
        ambiguous = (lower <= threshold) & (upper > threshold)
        if ambiguous.any():
            out[ambiguous] = self._exact(points[ambiguous], upper[ambiguous])
        return out

    def _exact(self, points: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """Exact distances: the nearest point lies on a piece whose centroid is within upper + radius,
        so the nearest of those pieces' original triangles is exact. Batches keep the candidate
        lists (counted first) and the closest-point temporaries within MAX_PAIRS."""
        out = np.empty(len(points))
        ball = upper + self.radius + 1e-9
        counts = np.asarray(self._tree.query_ball_point(points, ball, return_length=True), dtype=np.int64)
        start = 0
        while start < len(points):
            stop = start + max(1, int(np.searchsorted(np.cumsum(counts[start:]), MAX_PAIRS, side="right")))
            lists = self._tree.query_ball_point(points[start:stop], ball[start:stop], return_sorted=False)
            idx = np.concatenate([np.asarray(n, dtype=np.int64) for n in lists])
            owner = np.repeat(np.arange(start, stop), counts[start:stop])
            # Many pieces of one triangle are often in the ball: measure each triangle once.
            key = np.sort(owner * np.int64(len(self._faces)) + self._parent[idx])
            key = key[np.r_[True, key[1:] != key[:-1]]]  # (np.unique hashes: far slower here)
            owner, face = np.divmod(key, np.int64(len(self._faces)))
            best = np.full(stop - start, np.inf)
            for s in range(0, len(key), MAX_PAIRS):
                o, f = owner[s : s + MAX_PAIRS], face[s : s + MAX_PAIRS]
                closest = trimesh.triangles.closest_point(self._vertices[self._faces[f]], points[o])
                np.minimum.at(best, o - start, np.linalg.norm(closest - points[o], axis=1))
            out[start:stop] = best
            start = stop
        return out

    def nearest(self, points: np.ndarray, reach: float | None = None) -> np.ndarray:
        """Approximate distances (an upper bound, within `radius`) for display and filtering by
        far-plane reach. With `reach`, distances over it come back as inf: far from a large flat
        mesh an unbounded nearest-neighbour search visits much of the tree, a bounded one does not."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        bound = np.inf if reach is None else float(np.nextafter(reach, np.inf))
        d, _ = self._tree.query(points, distance_upper_bound=bound)
        return d

    def _upper_within(self, points: np.ndarray, bound: np.ndarray) -> np.ndarray:
        """Distance to the nearest centroid where it is below `bound` (per point), else inf; points
        are searched in groups of similar bound (powers of two), so no search is unbounded."""
        out = np.full(len(points), np.inf)
        group = np.ceil(np.log2(np.maximum(bound, 1e-300))).astype(np.int64)
        for g in np.unique(group):
            rows = np.flatnonzero(group == g)
            out[rows], _ = self._tree.query(points[rows], distance_upper_bound=float(bound[rows].max()))
        return np.where(out < bound, out, np.inf)

    def points_clear(self, points: np.ndarray, threshold: float) -> np.ndarray:
        """True where a point is farther than `threshold` from the structure."""
        return self.distances(points, threshold) > threshold

    def segments_clear(
        self, a: np.ndarray, b: np.ndarray, threshold: float, step: float = 0.25
    ) -> np.ndarray:
        """True where the whole segment a-b stays farther than `threshold` from the structure.

        Samples every `step` metres; any point of the segment is within step/2 of a sample, so
        requiring sample distances > threshold + step/2 never reports a colliding segment clear.

        The samples are not all computed: a run of samples around a middle one whose distance
        exceeds the need by more than the run's reach is clear as a whole (the distance is
        1-Lipschitz), and only runs the mesh comes near are halved, down to single samples. The
        answer is the one testing every sample would give; its cost follows the part of the segment
        near the mesh, not its length.
        """
        a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        with np.errstate(over="ignore", invalid="ignore"):
            lengths = np.linalg.norm(b - a, axis=1)
        if not (np.isfinite(lengths).all() and lengths.max() <= MAX_SEGMENT):
            raise MocppError(f"a path edge is longer than {MAX_SEGMENT:g} m (or not finite): cannot test it")
        counts = np.maximum(2, np.ceil(lengths / step).astype(np.int64) + 1)
        margin = 0.5 * lengths / np.maximum(counts - 1, 1)
        need = threshold + margin
        if counts.sum() <= FLAT_SAMPLES:  # few samples: all at once is quicker than refining
            return self._segments_flat(a, b, counts, need)
        spacing = lengths / (counts - 1)
        clear = np.ones(len(a), dtype=bool)
        # Live runs of samples: segment, first and last sample index (inclusive).
        seg = np.arange(len(a))
        lo = np.zeros(len(a), dtype=np.int64)
        hi = counts - 1
        while len(seg):
            mid = (lo + hi) // 2
            reach = np.maximum(mid - lo, hi - mid) * spacing[seg]
            t = mid / (counts[seg] - 1)
            samples = a[seg] + t[:, None] * (b - a)[seg]
            thr = need[seg]
            # No centroid within `bound`: the whole run is clear (true >= bound - radius > thr + reach).
            bound = thr + reach + self.radius + 1e-9
            upper = self._upper_within(samples, bound)  # a centroid lies on the mesh: true <= upper
            d = np.where(np.isfinite(upper), upper, bound) - self.radius  # a lower bound...
            unsure = (d <= thr) & (upper > thr)
            if unsure.any():  # ...made exact where it cannot decide the sample
                d[unsure] = self._exact(samples[unsure], upper[unsure])
            hit = (upper <= thr) | (d <= thr)
            clear[seg[hit]] = False
            split = ~hit & (d <= thr + reach) & clear[seg]
            seg, lo, mid, hi = seg[split], lo[split], mid[split], hi[split]
            left, right = lo <= mid - 1, mid + 1 <= hi
            seg = np.concatenate([seg[left], seg[right]])
            lo, hi = np.concatenate([lo[left], mid[right] + 1]), np.concatenate([mid[left] - 1, hi[right]])
        return clear

    def _segments_flat(
        self, a: np.ndarray, b: np.ndarray, counts: np.ndarray, need: np.ndarray
    ) -> np.ndarray:
        """segments_clear with every sample computed at once (the same answer)."""
        seg = np.repeat(np.arange(len(a)), counts)
        starts = np.cumsum(counts) - counts
        t = (np.arange(counts.sum()) - np.repeat(starts, counts)) / np.repeat(counts - 1, counts)
        samples = a[seg] + t[:, None] * (b - a)[seg]
        need_s = need[seg]
        bound = float(need_s.max()) + 2 * self.radius + 1e-9
        upper, _ = self._tree.query(samples, distance_upper_bound=bound)
        # A centroid within the need (it lies on the mesh): the segment is too close, exactly.
        too_close = np.logical_or.reduceat(upper <= need_s, starts)
        sample_clear = upper - self.radius > need_s  # inf (none within bound) is clear
        undecided = ~too_close & ~np.logical_and.reduceat(sample_clear, starts)
        check = undecided[seg] & ~sample_clear
        if check.any():  # exact distances only where the bounds cannot decide a segment
            sample_clear[check] = self._exact(samples[check], upper[check]) > need_s[check]
        return np.logical_and.reduceat(sample_clear & ~too_close[seg], starts)
