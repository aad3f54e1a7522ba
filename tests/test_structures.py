"""Loading structures: bundled ones, user meshes, and every kind of bad file."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import load_structure, structure_from_bytes


def test_bundled_structures_have_the_reference_sizes():
    sphere, ssiv, manifold = (load_structure(n) for n in ("sphere", "ssiv", "manifold"))
    assert sphere.triangles == 960 and np.allclose(sphere.extents, 20, atol=0.01)
    assert 20_000 <= ssiv.triangles <= 30_000 and np.allclose(ssiv.extents, [4, 3.2, 2.6], rtol=0.1)
    assert 80_000 <= manifold.triangles <= 100_000
    assert np.allclose(manifold.extents, [117, 17, 11], rtol=0.1)
    assert sphere.base_z == 0.0


def test_a_multi_part_glb_scene_is_merged(tmp_path):
    scene = trimesh.Scene(
        [trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1).apply_translation([3, 0, 0])]
    )
    path = tmp_path / "two.glb"
    path.write_bytes(scene.export(file_type="glb"))
    s = load_structure(path)
    assert s.triangles == 12 + 80


def test_zero_area_triangles_are_dropped_and_counted():
    mesh = trimesh.creation.box()
    faces = np.vstack([mesh.faces, [[0, 0, 1], [2, 2, 2]]])
    data = trimesh.Trimesh(mesh.vertices, faces, process=False).export(file_type="ply")
    s = structure_from_bytes(data, "box.ply")
    assert s.triangles == 12 and s.dropped_degenerate == 2


@pytest.mark.parametrize(
    ("filename", "content", "message"),
    [
        ("empty.stl", b"", "empty"),
        ("junk.stl", b"\x00\x01garbage" * 3, "no triangles"),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("flat.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero area"),
        ("mesh.xyz", b"1 2 3", "unsupported"),
    ],
)
def test_bad_meshes_give_one_line_errors(filename, content, message):
    with pytest.raises(MocppError) as info:
        structure_from_bytes(content, filename)
    text = str(info.value)
    assert message in text and "\n" not in text and filename in text


def test_unknown_structure_and_missing_file_name_the_problem(tmp_path):
    with pytest.raises(MocppError, match="unknown structure 'nope'"):
        load_structure("nope")
    with pytest.raises(MocppError, match="no such mesh file"):
        load_structure(tmp_path / "missing.stl")


def test_a_local_mesh_file_may_be_larger_than_an_upload(tmp_path):
    """The 64 MiB limit is the workbench's upload limit; a mesh file on disk may be bigger."""
    from mocpp_app.geometry.structure import MAX_FILE_BYTES, MAX_UPLOAD_BYTES

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    ascii_stl = sphere.export(file_type="stl_ascii").encode()
    padded = ascii_stl + b"\n" * (MAX_UPLOAD_BYTES + 1 - len(ascii_stl))  # trailing blank lines
    path = tmp_path / "big.stl"
    path.write_bytes(padded)
    assert MAX_FILE_BYTES > len(padded) > MAX_UPLOAD_BYTES
    assert load_structure(path).triangles == len(sphere.faces)
    with pytest.raises(MocppError, match="byte limit"):
        structure_from_bytes(padded, "big.stl")


def test_the_box_is_computed_once_and_cannot_be_changed_by_a_caller():
    """bounds, extents and centre are cached (the collision penalty reads them per evaluated plan),
    so they are read-only: a caller padding them in place would shift every later reader's box."""
    s = load_structure("manifold")
    v = s.vertices
    assert np.array_equal(s.bounds, [v.min(axis=0), v.max(axis=0)])
    assert np.array_equal(s.extents, np.ptp(v, axis=0)) and s.longest_side == float(np.ptp(v, axis=0).max())
    assert s.base_z == float(v[:, 2].min()) and np.allclose(s.centre, v.min(axis=0) / 2 + v.max(axis=0) / 2)
    assert s.bounds is s.bounds  # computed once
    for box in (s.bounds, s.extents, s.centre):
        with pytest.raises(ValueError):
            box[0] += 1.0
