"""Geometry on hostile meshes: any units and up axis, inside-out bodies, huge or degenerate sizes,
with bounded memory (checked in a capped subprocess) and the distance guarantees kept exactly."""

from __future__ import annotations

import json
import resource
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from mocpp_app.errors import MocppError
from mocpp_app.geometry.distance import MeshDistance, bisect_within
from mocpp_app.geometry.grid import build_grid
from mocpp_app.geometry.structure import load_structure, structure_from_bytes, unit_hint
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings

CAP = int(1.5 * 1024**3)  # address space for a capped `mocpp grid`: a regression fails, not the machine


def cube(side: float) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=[side] * 3)
    box.apply_translation([0.0, 0.0, side / 2])
    return box


def stl(path, mesh: trimesh.Trimesh):
    path.write_bytes(mesh.export(file_type="stl"))
    return path


def capped_grid(*argv: str) -> subprocess.CompletedProcess:
    """`mocpp grid` in a fresh process whose address space is capped at CAP."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))

    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", "grid", *argv],
        capture_output=True,
        text=True,
        preexec_fn=limit,
        timeout=300,
    )


def test_the_mm_cube_builds_its_grid_in_bounded_memory_and_equals_the_metre_cube(tmp_path):
    mm, m = stl(tmp_path / "cube_mm.stl", cube(4000.0)), stl(tmp_path / "cube_m.stl", cube(4.0))
    assert mm.stat().st_size == 684
    as_mm = capped_grid("--structure", str(mm), "--units", "mm", "--out", str(tmp_path / "a.json"))
    assert as_mm.returncode == 0, as_mm.stderr
    as_m = capped_grid("--structure", str(m), "--out", str(tmp_path / "b.json"))
    assert as_m.returncode == 0, as_m.stderr
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a["count"] == b["count"] > 500 and a["shape"] == b["shape"]
    assert np.allclose(a["points"], b["points"], atol=1e-6)
    # Read as metres it is a 4 km cube: one warning naming --units mm, then a one-line refusal.
    misread = capped_grid("--structure", str(mm))
    assert misread.returncode == 2
    lines = misread.stderr.strip().splitlines()
    assert len(lines) == 2 and "--units mm" in lines[0] and lines[0].startswith("warning:")
    assert lines[1].startswith("mocpp: error: grid spacing") and "--units" in lines[1]


def test_units_hint_describe_and_hash(tmp_path):
    data = cube(4000.0).export(file_type="stl")
    raw = structure_from_bytes(data, "c.stl")
    scaled = structure_from_bytes(data, "c.stl", units="mm")
    assert unit_hint(raw) == "mm" and unit_hint(scaled) is None
    assert unit_hint(structure_from_bytes(cube(4.0).export(file_type="stl"), "c.stl")) is None
    assert any("--units mm" in n for n in raw.notes) and not scaled.notes
    assert np.allclose(scaled.extents, 4.0) and np.isclose(scaled.area, raw.area * 1e-6)
    assert raw.sha256 == scaled.sha256  # the file's hash, however it is read
    assert raw.geometry_key == raw.sha256 and scaled.geometry_key != raw.geometry_key  # for caches
    d = scaled.describe()
    assert d["units"] == "mm" and d["up_axis"] == "z" and d["extents"] == [4.0, 4.0, 4.0]
    inches = structure_from_bytes(data, "c.stl", units="in")
    assert np.allclose(inches.extents, 4000 * 0.0254)
    with pytest.raises(MocppError, match="unknown units 'furlong'"):
        structure_from_bytes(data, "c.stl", units="furlong")


def test_a_y_up_mesh_read_with_up_axis_y_equals_the_z_up_one(tmp_path):
    z_up = trimesh.creation.box(extents=[6.0, 4.0, 3.0])
    z_up.apply_translation([1.0, -2.0, 1.5])
    z_up = trimesh.util.concatenate([z_up, trimesh.creation.icosphere(1, 1.0).apply_translation([5, 0, 4])])
    y_up = z_up.copy()
    y_up.vertices = z_up.vertices[:, [0, 2, 1]] * [1.0, 1.0, -1.0]  # (x, y, z) -> (x, z, -y)
    a = structure_from_bytes(z_up.export(file_type="ply"), "z.ply")
    b = structure_from_bytes(y_up.export(file_type="ply"), "y.ply", up_axis="y")
    assert np.allclose(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert b.closed_outward and b.flipped_bodies == 0  # a rotation keeps the winding outward
    assert b.describe()["up_axis"] == "y"
    settings = ModelSettings()
    ga, gb = (build_grid(s, settings, MeshDistance(s)) for s in (a, b))
    assert ga.count == gb.count > 0 and np.allclose(ga.points, gb.points)
    for axis in ("x", "-x", "-y", "-z"):  # every up axis is a proper rotation: volume stays positive
        s = structure_from_bytes(z_up.export(file_type="ply"), "z.ply", up_axis=axis)
        assert s.closed_outward and s.flipped_bodies == 0


def test_an_inside_out_sphere_is_flipped_and_scores_like_the_outward_one(tmp_path, sphere):
    inverted = trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False)
    notes: list[str] = []
    flipped = load_structure(stl(tmp_path / "inv.stl", inverted), warn=notes.append)
    assert flipped.flipped_bodies == 1 and flipped.closed_outward
    assert notes == [
        "warning: inv.stl: flipped 1 inside-out closed body; `mocpp info --structure` lists every count"
    ]
    settings = ModelSettings(resolution=64)
    c = sphere.centre
    inside = np.array([c + [-3, 0, 0], c + [3, 0, 0], c + [14, 0, 0], c + [14, 6, 0]])
    results = []
    for s in (sphere, flipped):
        with InspectionProblem(s, settings, engine="raster") as p:
            ev = p.evaluate(inside)
            results.append((p.grid.count, ev.collisions, round(ev.coverage_score, 9)))
    assert results[0] == results[1] and results[0][1] >= 2


def test_only_the_inside_out_body_of_two_is_flipped():
    box = trimesh.creation.box(extents=[2, 2, 2])
    ball = trimesh.creation.icosphere(2, 1.0).apply_translation([5, 0, 0])
    faces = np.vstack([box.faces, ball.faces[:, ::-1] + len(box.vertices)])
    mesh = trimesh.Trimesh(np.vstack([box.vertices, ball.vertices]), faces, process=False)
    s = structure_from_bytes(mesh.export(file_type="ply"), "two.ply")
    assert s.flipped_bodies == 1 and s.closed_outward
    assert np.array_equal(s.faces[: len(box.faces)], box.faces)  # the outward box is untouched
    open_half = trimesh.Trimesh(box.vertices, box.faces[2:][:, ::-1], process=False)  # no inside
    assert structure_from_bytes(open_half.export(file_type="ply"), "open.ply").flipped_bodies == 0


def _exact_distances(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    _, d, _ = trimesh.proximity.closest_point(mesh, points)
    return d


@pytest.mark.parametrize("case", ["sphere", "coarse-budget-cube", "sliver"])
def test_distance_guarantees_against_trimesh(case, sphere):
    rng = np.random.default_rng(7)
    if case == "sphere":
        s, d = sphere, MeshDistance(sphere)
    elif case == "coarse-budget-cube":  # a 40 m cube with 2,000 pieces: a wide band, still exact
        s = structure_from_bytes(cube(40.0).export(file_type="stl"), "c.stl")
        d = MeshDistance(s, max_pieces=2_000)
        assert d.pieces <= 2_000 and d.max_edge > 1.0
    else:  # a 300 m sliver next to a box
        sliver = trimesh.Trimesh([[0, 0, 0], [300, 0, 0], [300, 0.01, 3]], [[0, 1, 2]], process=False)
        s = structure_from_bytes(
            trimesh.util.concatenate([sliver, cube(3.0)]).export(file_type="ply"), "s.ply"
        )
        d = MeshDistance(s)
    mesh = s.mesh
    lo, hi = s.bounds
    pts = rng.uniform(lo - 5, hi + 5, size=(1500, 3))
    exact = _exact_distances(mesh, pts)
    for thr in (0.5, 1.5, 2.0, 5.0):
        assert np.array_equal(d.points_clear(pts, thr), exact > thr)
        got = d.distances(pts, thr)
        above = got > thr
        assert np.all(got[above] <= exact[above] + 1e-9)  # above the threshold: never more than true
    # Segments: identical to testing every sample (every 0.25 m, margin half the spacing) exactly,
    # and never clear when a dense sampling finds the segment within the threshold.
    a = rng.uniform(lo - 5, hi + 5, size=(80, 3))
    b = a + rng.normal(size=(80, 3)) * rng.choice([1.0, 4.0, 15.0], size=(80, 1))
    thr, step = 1.5, 0.25
    got = d.segments_clear(a, b, thr, step)
    lengths = np.linalg.norm(b - a, axis=1)
    counts = np.maximum(2, np.ceil(lengths / step).astype(int) + 1)
    for k in range(len(a)):
        t = np.arange(counts[k]) / (counts[k] - 1)
        samples = a[k] + t[:, None] * (b[k] - a[k])
        need = thr + 0.5 * lengths[k] / (counts[k] - 1)
        assert got[k] == bool((_exact_distances(mesh, samples) > need).all()), k
        dense = a[k] + np.linspace(0, 1, 400)[:, None] * (b[k] - a[k])
        if _exact_distances(mesh, dense).min() <= thr:
            assert not got[k]
    assert 0 < got.sum() < len(got)
    # Few samples at a time take the all-at-once path: the same answers.
    one_by_one = np.array([d.segments_clear(a[k : k + 1], b[k : k + 1], thr, step)[0] for k in range(len(a))])
    assert np.array_equal(one_by_one, got)


def test_a_long_segment_is_tested_without_sampling_all_of_it(sphere):
    d = MeshDistance(sphere)
    c = sphere.centre
    far = d.segments_clear(c + [-1e9, 30, 0], c + [1e9, 30, 0], 1.5)  # 8e9 samples if enumerated
    through = d.segments_clear(c + [-1e9, 0, 0], c + [1e9, 0, 0], 1.5)
    assert far[0] and not through[0]
    with pytest.raises(MocppError, match="longer than"):
        d.segments_clear(c, c + [1e300, 0, 0], 1.5)


def test_the_piece_budget_holds_for_any_area():
    tri = cube(4000.0).triangles
    pieces, parent, edge = bisect_within(tri, 1.0, 50_000)
    assert len(pieces) <= 50_000 and edge > 1.0
    assert np.isclose(trimesh.triangles.area(pieces).sum(), trimesh.triangles.area(tri).sum())
    assert np.array_equal(np.unique(parent), np.arange(12))
    sphere_tri = trimesh.creation.icosphere(3, 10.0).triangles  # small: the budget changes nothing
    assert bisect_within(sphere_tri, 1.0, 50_000)[2] == 1.0


def _ply(mesh: trimesh.Trimesh) -> bytes:
    return mesh.export(file_type="ply")


@pytest.mark.parametrize(
    ("mesh", "message"),
    [
        (cube(1.0).apply_translation([1e12, 0, 0]), "move the mesh near the origin"),
        (
            trimesh.Trimesh([[0, 0, 0], [1e12, 0, 0], [0, 1e12, 0]], [[0, 1, 2]], process=False),
            "longest side",
        ),
        (
            trimesh.util.concatenate([cube(1.0), cube(1.0).apply_translation([2e6, 0, 0])]),
            "longest side",
        ),
    ],
    ids=["offset-1e12", "huge-triangle", "far-apart-bodies"],
)
def test_absurd_sizes_are_refused_in_one_line(mesh, message):
    with pytest.raises(MocppError) as info:
        structure_from_bytes(_ply(mesh), "bad.ply")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_far_apart_bodies_and_thin_or_flat_boxes_give_one_line_grid_errors():
    settings = ModelSettings()
    apart = structure_from_bytes(
        _ply(trimesh.util.concatenate([cube(1.0), cube(1.0).apply_translation([3e4, 3e4, 3e4])])), "apart.ply"
    )
    assert unit_hint(apart) == "mm"
    with pytest.raises(MocppError, match="grid spacing .* --units"):
        build_grid(apart, settings, MeshDistance(apart))
    flat = structure_from_bytes(
        _ply(trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 1, 2]])), "f.ply"
    )
    assert build_grid(flat, settings, MeshDistance(flat)).count > 0  # z extent 0, padded on top
    with pytest.raises(MocppError, match="no volume"):
        build_grid(flat, ModelSettings(pad=0.0), MeshDistance(flat))
    rod = trimesh.Trimesh([[0, 0, 0], [100, 0, 0], [100, 1e-6, 1e-6]], [[0, 1, 2]])
    thin = structure_from_bytes(_ply(rod), "rod.ply")
    with pytest.raises(MocppError, match="too thin"):
        build_grid(thin, ModelSettings(pad=0.0), MeshDistance(thin))


def test_a_huge_zero_area_needle_does_not_stretch_the_box_or_drop_the_rest():
    box = cube(2.0)
    needle_v = np.array([[0, 0, 0], [5e5, 0, 0], [1e6, 0, 0]], dtype=float)  # collinear: zero area
    verts = np.vstack([box.vertices, needle_v])
    faces = np.vstack([box.faces, [[8, 9, 10]]])
    s = structure_from_bytes(_ply(trimesh.Trimesh(verts, faces, process=False)), "needle.ply")
    assert s.triangles == 12 and s.dropped_degenerate == 1
    assert np.allclose(s.extents, 2.0) and len(s.vertices) == 8


def test_bench_grid_reports_seconds_and_peak_rss_per_case():
    out = subprocess.run(
        [sys.executable, "-m", "mocpp_app", "bench", "grid", "--cases", "cube-4000mm --units mm"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    (line,) = [x for x in out.stdout.splitlines() if x.startswith("grid ")]
    assert line.startswith("grid cube-4000mm --units mm: ") and line.endswith("count 816")
    assert " s, peak RSS " in line and "host_cpu" in out.stdout
