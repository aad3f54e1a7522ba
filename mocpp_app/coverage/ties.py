"""The tie rule both coverage engines apply to duplicate faces (z-fighting has no right answer).

Two faces are duplicates when they have the same three corner positions (in any order, either
winding), as CAD exports and merged scans often contain. Where two duplicates are seen, the depth
test (raster) or the BVH traversal order (embree) would pick either one, pixel by pixel. The rule:
**the lowest face index of a group of duplicates wins**: every hit on any face of the group is
counted for that face, and the others are never seen (their area counts as not covered, like any
hidden surface). Both engines map their hits through `duplicate_winner`, so they agree exactly on
duplicated faces, whatever their depth rounding does.

Coplanar faces that overlap without sharing all three corners (e.g. two CAD bodies pressed
together, triangulated differently) are not duplicates: there each engine keeps the nearer surface
as its own arithmetic rounds it; such ties cover a thin band where the surfaces meet the view and
are left to the area agreement (bench coverage reports it).
"""

from __future__ import annotations

import numpy as np


def row_groups(rows: np.ndarray) -> tuple[np.ndarray, int]:
    """Label of each row (equal rows, equal labels) and the number of distinct rows; a lexsort,
    several times faster than np.unique(axis=0) on millions of rows."""
    order = np.lexsort(rows.T[::-1])
    s = rows[order]
    new = np.r_[True, np.any(s[1:] != s[:-1], axis=1)]
    labels = np.empty(len(rows), dtype=np.int64)
    labels[order] = np.cumsum(new) - 1
    return labels, int(new.sum())


def duplicate_winner(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """(F,) index of the face that stands for each face (the lowest index among its duplicates),
    or None when the mesh has no duplicate faces (the common case: nothing to map)."""
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) < 2:
        return None
    # Vertices at the same position count as one (an STL is a soup of unshared corners).
    vid, n_vid = row_groups(np.asarray(vertices, dtype=np.float64))
    key = np.sort(vid[faces], axis=1)
    # Two sort keys instead of three: (a, b) packed in one int64 (n_vid**2 < 2**63 for n_vid < 3e9).
    group, n_groups = row_groups(np.column_stack((key[:, 0] * n_vid + key[:, 1], key[:, 2])))
    if n_groups == len(faces):
        return None
    first = np.full(n_groups, len(faces), dtype=np.int64)
    np.minimum.at(first, group, np.arange(len(faces)))
    return first[group]


def duplicate_count(vertices: np.ndarray, faces: np.ndarray) -> int:
    """How many faces duplicate a lower-indexed face (never seen under the tie rule)."""
    winner = duplicate_winner(vertices, faces)
    return 0 if winner is None else int((winner != np.arange(len(faces))).sum())
