"""What loading a messy mesh finds and fixes (Structure.counts), the one warning line, and
`mocpp info --structure`, on a hostile mesh built here piece by piece (every count known)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import trimesh

from mocpp_app.geometry.structure import load_structure, structure_from_bytes

EXPECTED = {
    "zero_area_faces": 1,
    "flipped_bodies": 1,
    "duplicate_faces": 1,
    "pieces": 6,
    "open_boundary_edges": 30,
    "open_boundaries": 3,
    "nonmanifold_edges": 1,
    "misoriented_edges": 3,
}


def hostile() -> trimesh.Trimesh:
    """Six pieces: a closed box; an inside-out icosphere; a box with one face wound the wrong way;
    a 4 x 4 plane with a 2 x 2 hole (24 triangles, two rims); a 'book' of three triangles on one
    spine (a non-manifold edge); a triangle and its reversed copy (a duplicate). Plus a zero-area
    triangle (its three corners then unused) and one vertex no face uses."""
    parts = [trimesh.creation.box(extents=(2, 2, 2)).apply_translation((0, 0, 1))]
    ball = trimesh.creation.icosphere(1, 1.0).apply_translation((5, 0, 1))
    parts.append(trimesh.Trimesh(ball.vertices, ball.faces[:, ::-1], process=False))
    bad = trimesh.creation.box(extents=(2, 2, 2)).apply_translation((10, 0, 1))
    faces = bad.faces.copy()
    faces[0] = faces[0][::-1]
    parts.append(trimesh.Trimesh(bad.vertices, faces, process=False))
    g = np.arange(5)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    pv = np.column_stack((np.full(25, 20.0), gx.ravel(), gy.ravel()))
    quads = [(i, j) for i in range(4) for j in range(4) if not (1 <= i <= 2 and 1 <= j <= 2)]
    pf = []
    for i, j in quads:
        a, b, c, d = i * 5 + j, (i + 1) * 5 + j, (i + 1) * 5 + j + 1, i * 5 + j + 1
        pf += [(a, b, c), (a, c, d)]
    parts.append(trimesh.Trimesh(pv, pf, process=False))
    bv = [[30, 0, 0], [30, 0, 2], [31, 0, 1], [29, 1, 1], [29, -1, 1]]
    parts.append(trimesh.Trimesh(bv, [[0, 1, 2], [1, 0, 3], [0, 1, 4]], process=False))
    tv = [[40, 0, 0], [41, 0, 0], [40, 1, 0]]
    parts.append(trimesh.Trimesh(tv, [[0, 1, 2], [0, 2, 1]], process=False))
    mesh = trimesh.util.concatenate(parts)
    n = len(mesh.vertices)
    extra = [[50, 0, 0], [51, 0, 0], [52, 0, 0], [60, 5, 5]]  # a collinear triangle, a lone vertex
    return trimesh.Trimesh(
        np.vstack((mesh.vertices, extra)), np.vstack((mesh.faces, [[n, n + 1, n + 2]])), process=False
    )


def test_counts_of_an_indexed_mesh_and_of_the_same_triangles_as_an_stl_soup():
    mesh = hostile()
    ply = structure_from_bytes(mesh.export(file_type="ply"), "hostile.ply")
    assert {k: ply.counts[k] for k in EXPECTED} == EXPECTED
    # the lone vertex, the zero-area triangle's corners and the plane's vertex inside its hole
    assert ply.counts["unreferenced_vertices"] == 5 and ply.counts["coincident_vertices"] == 0
    assert ply.triangles == len(mesh.faces) - 1 and not ply.closed_outward
    # The inside-out ball is now outward; the miswound box is not closed, so it is left alone.
    assert ply.flipped_bodies == 1
    (line,) = ply.notes
    assert line.startswith("warning: hostile.ply: dropped 1 zero-area face; dropped 5 unreferenced")
    assert "flipped 1 inside-out closed body" in line and "6 loose pieces" in line
    assert "1 duplicate faces" in line and "30 open boundary edges" in line
    # An STL stores unshared corners: the same topology once coincident corners are welded.
    soup = structure_from_bytes(mesh.export(file_type="stl"), "hostile.stl")
    assert {k: soup.counts[k] for k in EXPECTED} == EXPECTED
    assert soup.counts["coincident_vertices"] > 0 and soup.counts["unreferenced_vertices"] == 3


def test_a_clean_mesh_has_clean_counts_and_no_warning():
    s = load_structure("sphere")
    assert s.notes == () and s.counts["pieces"] == 1
    assert all(v == 0 for k, v in s.counts.items() if k != "pieces")
    statue = load_structure("assets/statue.ply")  # open at the bottom: one rim of 256 edges
    assert statue.counts["open_boundaries"] == 1 and statue.counts["open_boundary_edges"] == 256
    assert statue.notes == ()  # found is not fixed: nothing to warn about


def test_info_lists_the_counts_and_grid_warns_once(tmp_path):
    path = tmp_path / "hostile.ply"
    path.write_bytes(hostile().export(file_type="ply"))
    run = [sys.executable, "-m", "mocpp_app"]
    info = subprocess.run([*run, "info", "--structure", str(path), "--json"], capture_output=True, text=True)
    assert info.returncode == 0, info.stderr
    counts = json.loads(info.stdout)["structure"]["counts"]
    assert {k: counts[k] for k in EXPECTED} == EXPECTED
    text = subprocess.run([*run, "info", "--structure", str(path)], capture_output=True, text=True).stdout
    assert "  open boundaries (holes and open rims): 3" in text
    assert "  non-manifold edges (three faces or more): 1" in text
    grid = subprocess.run(
        [*run, "grid", "--structure", str(path), "--out", str(tmp_path / "g.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert grid.returncode == 0, grid.stderr
    warned = [x for x in grid.stderr.splitlines() if x.startswith("warning: hostile.ply: ")]
    assert len(warned) == 1 and "flipped 1 inside-out closed body" in warned[0]
    bad = subprocess.run(
        [*run, "info", "--structure", str(tmp_path / "no.ply")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such mesh file" in bad.stderr
