"""Planning proxies: a decimated copy of a large mesh that the search renders instead of the full one.

The search only needs coverage scores good enough to rank plans; rendering millions of triangles
for every edge it tries costs time and, in every coverage worker, memory. Above a triangle budget
(DEFAULT_BUDGET) the search runs on a quadric-decimated proxy (fast-simplification, through
trimesh), and the plans it returns are scored again on the full mesh (problem.rescore_on_full):
the scores written to run and plan files are always those of the full mesh. Grid, distances and
collisions always use the full mesh; only what the cameras see is computed on the proxy.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure

# Meshes with more triangles than this are planned on a proxy of DEFAULT_TARGET triangles unless told
# otherwise (--decimate N, --no-decimate).
DEFAULT_BUDGET = 200_000
DEFAULT_TARGET = 100_000
MIN_TARGET = 100
WEIGHT_PIECES = 2_000_000  # pieces of the proxy that find each full-mesh triangle's proxy triangle


def proxy_target(triangles: int, decimate: int | None = None, no_decimate: bool = False) -> int | None:
    """The proxy's triangle count for a mesh of `triangles`, or None to plan on the full mesh:
    `decimate` when given (None when it is not below the mesh's count), none with `no_decimate`,
    else DEFAULT_TARGET above DEFAULT_BUDGET."""
    if no_decimate:
        return None
    if decimate is not None:
        if decimate < MIN_TARGET:
            raise MocppError(f"--decimate must be at least {MIN_TARGET} triangles, got {decimate}")
        return int(decimate) if decimate < triangles else None
    return DEFAULT_TARGET if triangles > DEFAULT_BUDGET else None


def decimate(structure: Structure, target: int) -> Structure:
    """A copy of `structure` with at most `target` triangles (quadric error decimation: the surface
    moves least where it is detailed), zero-area triangles dropped. Its name says what it is; its
    sha256 stays the full mesh's file hash (the proxy is never written as the structure)."""
    if target >= structure.triangles:
        return structure
    mesh = trimesh.Trimesh(structure.vertices, structure.faces, process=False)
    ask = int(target)
    for _ in range(8):  # the library stops near the count asked for; the budget is a promise
        try:
            small = mesh.simplify_quadric_decimation(face_count=ask)
        except Exception as exc:  # noqa: BLE001 - the library raises several types on odd meshes
            raise MocppError(f"{structure.name}: cannot decimate to {target} triangles ({exc})") from None
        vertices = np.asarray(small.vertices, dtype=np.float64)
        faces = np.asarray(small.faces, dtype=np.int64).reshape(-1, 3)
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        faces = faces[area > 0]
        if len(faces) <= target:
            break
        ask = max(1, int(ask * 0.98) - (len(faces) - target))
    else:
        raise MocppError(f"{structure.name}: decimation does not get below {target} triangles")
    if len(faces) == 0:
        raise MocppError(f"{structure.name}: decimation to {target} triangles left no triangle")
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return dataclasses.replace(
        structure,
        name=f"{structure.name} (proxy of {len(faces)} triangles)",
        vertices=vertices[used],
        faces=remap[faces],
        dropped_degenerate=0,
        notes=(),
        counts={},
    )


def area_weights(structure: Structure, proxy: Structure) -> np.ndarray:
    """(proxy triangles,) the full mesh's area each proxy triangle stands for: every full-mesh
    triangle gives its area to the nearest proxy triangle (found through the proxy cut into small
    pieces, geometry/distance.py: a piece centroid's triangle, not a large triangle's centroid that
    may sit far from where it is). Coverage on the proxy weighted by these is a fraction of the
    full mesh's area, spread as the full mesh spreads it (a noisy scan's small triangles have more
    area than the smooth proxy that replaces them)."""
    from scipy.spatial import cKDTree

    from mocpp_app.geometry.distance import _centroids_within

    if proxy is structure:
        return structure.face_areas
    pieces = int(min(WEIGHT_PIECES, 16 * proxy.triangles))
    centroids, parent, _, _ = _centroids_within(proxy.vertices[proxy.faces], 1e-9, pieces)
    tree = cKDTree(centroids)
    del centroids
    weights = np.zeros(proxy.triangles)
    v, step = structure.vertices, 1 << 20  # bounded temporaries on any mesh size
    for s in range(0, structure.triangles, step):
        f = structure.faces[s : s + step]
        _, nearest = tree.query((v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0)
        area = structure.face_areas[s : s + step]
        weights += np.bincount(parent[nearest], weights=area, minlength=proxy.triangles)
    return weights


def planning_proxy(structure: Structure, decimate_to: int | None = None, no_decimate: bool = False):
    """(proxy or None, a one-line note or None) for the options --decimate / --no-decimate."""
    target = proxy_target(structure.triangles, decimate_to, no_decimate)
    if target is None:
        return None, None
    proxy = decimate(structure, target)
    note = (
        f"planning on a proxy of {proxy.triangles} triangles (of {structure.triangles}; --decimate N,"
        " --no-decimate); the final plans are scored on the full mesh"
    )
    return proxy, note
