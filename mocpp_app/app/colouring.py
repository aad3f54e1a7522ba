"""What colour each triangle of a shown plan gets, in the 3D view and in the camera images: covered,
missed, not reachable from the grid, or (colour by best GSD) a bin of the best ground sampling
distance the plan achieves there, with the legend that says the bins in mm/px."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocpp_app.app.scene import COVERED, UNCOVERED, UNREACHABLE

# Fine (small GSD, sharp) dark blue to coarse light yellow: apart from missed red and unreachable purple.
GSD_COLOURS = (
    (37, 52, 148),
    (44, 127, 184),
    (65, 182, 196),
    (127, 205, 187),
    (199, 233, 180),
    (250, 250, 190),
)
COLOUR_BY = ("covered", "best GSD")


@dataclass(frozen=True)
class GsdScale:
    """Bins of the best GSD (mm/px) over the covered triangles: `edges` (B+1,), `index` (F,) the bin
    of each triangle (-1: not covered), and the area-weighted median for the legend."""

    edges: np.ndarray
    index: np.ndarray
    median_mm: float

    @property
    def bins(self) -> int:
        return len(self.edges) - 1

    def masks(self) -> list[np.ndarray]:
        """One (F,) mask per bin."""
        return [self.index == b for b in range(self.bins)]


def gsd_scale(
    gsd: np.ndarray, covered: np.ndarray, areas: np.ndarray, bins: int = len(GSD_COLOURS)
) -> GsdScale:
    """Bins of the best GSD of the covered triangles: log-spaced from the finest to the area-weighted
    95th percentile, the last bin everything coarser (edge-on views reach metres per pixel and would
    squeeze an equal-width scale into one colour). A triangle covered by the evaluation without a
    finite GSD goes into the coarsest bin."""
    gsd = np.asarray(gsd, dtype=np.float64)
    seen = np.asarray(covered, bool)
    finite = seen & np.isfinite(gsd)
    index = np.full(len(gsd), -1, dtype=np.int64)
    if not finite.any():
        return GsdScale(np.array([0.0, 0.0]), np.where(seen, 0, -1), float("nan"))
    order = np.argsort(gsd[finite], kind="stable")
    g = gsd[finite][order]
    w = np.asarray(areas, np.float64)[finite][order]
    cum = np.cumsum(w) / max(w.sum(), 1e-300)

    def q(p: float) -> float:
        return float(g[min(int(np.searchsorted(cum, p)), len(g) - 1)])

    lo, p95, hi = float(g[0]), q(0.95), float(g[-1])
    if hi - lo < 1e-9 * max(hi, 1.0) or bins < 2:
        edges = np.array([lo, hi])
    elif p95 - lo < 1e-9 * max(p95, 1.0):
        edges = np.array([lo, p95, hi])
    else:
        edges = np.r_[np.geomspace(max(lo, 1e-9), p95, bins), hi]
    n = len(edges) - 1
    index[finite] = np.clip(np.searchsorted(edges, gsd[finite], side="right") - 1, 0, n - 1)
    index[seen & ~finite] = n - 1
    return GsdScale(edges, index, q(0.5))


def face_colours(
    n_faces: int,
    covered: np.ndarray | None,
    reachable: np.ndarray | None = None,
    scale: GsdScale | None = None,
) -> np.ndarray:
    """(F, 3) uint8 as the 3D view shows them: missed red, covered green (or its GSD bin's colour),
    not reachable from the grid purple."""
    out = np.tile(np.array(UNCOVERED, np.uint8), (n_faces, 1))
    if covered is None or len(covered) != n_faces:
        return out
    cov = np.asarray(covered, bool)
    if reachable is not None and len(reachable) == n_faces:
        out[~np.asarray(reachable, bool) & ~cov] = UNREACHABLE
    if scale is None:
        out[cov] = COVERED
    else:
        palette = np.asarray(bin_colours(scale), np.uint8)
        inside = scale.index >= 0
        out[inside] = palette[scale.index[inside]]
    return out


def bin_colours(scale: GsdScale) -> list[tuple[int, int, int]]:
    """The colour of each bin (the palette spread over however many bins there are)."""
    picks = np.linspace(0, len(GSD_COLOURS) - 1, scale.bins).astype(int)
    return [GSD_COLOURS[i] for i in picks]


def swatch(colour: tuple[int, int, int]) -> str:
    r, g, b = colour
    return f"<span style='color:#{r:02x}{g:02x}{b:02x}'>■</span>"


def gsd_legend(scale: GsdScale, engine: str) -> str:
    """The colour scale in words: each bin's range in mm/px, the median, what the rest means."""
    if not np.isfinite(scale.median_mm):
        return "best GSD: the plan covers nothing"
    ranges = list(zip(bin_colours(scale), scale.edges[:-1], scale.edges[1:]))
    parts = [f"{swatch(c)} {lo:.3g}–{hi:.3g}" for c, lo, hi in ranges]
    if len(ranges) > 2:
        parts[-1] += " (the coarsest 5 % of the area)"
    return (
        f"**best GSD (mm/px)**, fine to coarse: {' '.join(parts)}  \n"
        f"area-weighted median {scale.median_mm:.3g} mm/px (measured by {engine}) · "
        f"{swatch(UNCOVERED)} missed · {swatch(UNREACHABLE)} not reachable from the grid"
    )
