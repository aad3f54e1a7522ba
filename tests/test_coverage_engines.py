"""Both coverage engines against geometry whose answer is known, and against each other."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from conftest import mesh_structure, plane_mesh

from mocpp_app.coverage.engine import RASTER_MODES, make_engine
from mocpp_app.coverage.views import CameraViews, edge_views, snapshot_positions
from mocpp_app.errors import MocppError
from mocpp_app.settings import CameraSpec, ModelSettings

ENGINES = (*(f"raster:{m}" for m in RASTER_MODES), "embree")  # the raster engine in each mode


def look_along_x(camera: CameraSpec, eyes=((0.0, 0.0, 0.0),)) -> list[CameraViews]:
    eyes = np.asarray(eyes, dtype=float)
    k = len(eyes)
    return [CameraViews(camera, eyes, np.tile([1.0, 0, 0], (k, 1)), np.tile([0, 0, 1.0], (k, 1)))]


@pytest.mark.parametrize("engine", ENGINES)
def test_plane_at_known_distance_shows_the_frustum_footprint(engine):
    d, cell = 5.0, 0.05
    mesh = plane_mesh(d, 10.0, 200)
    cam = CameraSpec("h", 0.0, fov_deg=46.0, resolution=256)
    seen = make_engine(engine, mesh.vertices, mesh.faces).visible(look_along_x(cam))
    area = mesh.area_faces[seen].sum()
    side = 2 * d * math.tan(math.radians(23.0))
    # Whole triangles count: the seen area exceeds the footprint by at most one cell ring.
    assert side**2 <= area <= (side + 2 * cell * math.sqrt(2)) ** 2


@pytest.mark.parametrize("engine", ENGINES)
def test_far_plane_clips_by_depth(engine):
    near_tri = plane_mesh(9.95, 0.2, 1)
    far_tri = plane_mesh(10.05, 0.2, 1, centre=(0.5, 0.0))
    mesh = trimesh.util.concatenate([near_tri, far_tri])
    cam = CameraSpec("h", 0.0, resolution=128, near=0.1, far=10.0)
    seen = set(make_engine(engine, mesh.vertices, mesh.faces).visible(look_along_x(cam)).tolist())
    assert seen == {0, 1}  # the two triangles of the plane just inside; none of the one beyond


@pytest.mark.parametrize("engine", ENGINES)
def test_depth_is_measured_along_the_view_axis_not_the_ray(engine):
    # At the image corner a ray at depth 9.9 has length 9.9 * sqrt(1 + 2 tan^2(23)) = 11.0 > far:
    # it must still be seen, because GL-style clipping uses depth.
    t = math.tan(math.radians(23.0)) * 9.9
    corner = plane_mesh(9.9, 0.3, 1, centre=(t - 0.1, t - 0.1))
    cam = CameraSpec("h", 0.0, resolution=128)
    seen = make_engine(engine, corner.vertices, corner.faces).visible(look_along_x(cam))
    assert len(seen) > 0


@pytest.mark.parametrize("engine", ENGINES)
def test_occluder_hides_what_is_behind_it(engine):
    back = plane_mesh(8.0, 12.0, 60)
    occluder = plane_mesh(3.0, 1.0, 1)
    mesh = trimesh.util.concatenate([back, occluder])
    cam = CameraSpec("h", 0.0, resolution=256)
    seen = make_engine(engine, mesh.vertices, mesh.faces).visible(look_along_x(cam))
    n_back = len(back.faces)
    assert {n_back, n_back + 1} <= set(seen.tolist())
    centres = back.triangles_center[seen[seen < n_back]]
    shadow = 8.0 / 3.0 * 0.5  # the occluder's half-width projected onto the back plane
    hidden = (np.abs(centres[:, 1]) < shadow - 0.3) & (np.abs(centres[:, 2]) < shadow - 0.3)
    assert not hidden.any()


@pytest.mark.parametrize("mode", ENGINES[:-1])
def test_engines_agree_on_the_sphere_and_the_valve(sphere, mode):
    from mocpp_app.geometry.structure import load_structure

    for structure in (sphere, load_structure("ssiv")):
        settings = ModelSettings(resolution=256)
        raster = make_engine(mode, structure.vertices, structure.faces)
        embree = make_engine("embree", structure.vertices, structure.faces)
        areas = structure.face_areas
        lo, hi = structure.bounds
        span = hi - lo
        rng = np.random.default_rng(1)
        both = only_r = only_e = 0.0
        for _ in range(4):
            a = lo + rng.uniform([-0.6, -0.6, 0.1], [1.6, 1.6, 1.3]) * span
            b = a + rng.normal(size=3) * span.max() * 0.3
            views = edge_views(a, b, settings.cameras(), structure.centre, settings.snapshot_spacing)
            r = set(raster.visible(views).tolist())
            e = set(embree.visible(views).tolist())
            both += areas[list(r & e)].sum()
            only_r += areas[list(r - e)].sum()
            only_e += areas[list(e - r)].sum()
        assert both > 0
        assert both / (both + only_e) > 0.98  # recall of raster against embree, area weighted
        assert both / (both + only_r) > 0.98  # precision


def test_raster_mode_follows_the_mesh_size(sphere):
    from mocpp_app.coverage.raster import PREPASS_MAX_PIECES, RasterEngine

    light = RasterEngine(sphere.vertices, sphere.faces)
    big = plane_mesh(5.0, 10.0, int(np.ceil(np.sqrt(PREPASS_MAX_PIECES / 2))) + 1)
    heavy = RasterEngine(big.vertices, big.faces)
    assert light.n_pieces <= PREPASS_MAX_PIECES < heavy.n_pieces
    assert (light.mode, heavy.mode) == ("prepass", "single")
    with pytest.raises(MocppError, match="unknown raster mode"):
        RasterEngine(sphere.vertices, sphere.faces, mode="fast")
    with pytest.raises(MocppError, match="unknown coverage engine"):
        make_engine("raster:fast", sphere.vertices, sphere.faces)


def test_snapshots_include_both_ends_and_respect_spacing():
    pts = snapshot_positions(np.zeros(3), np.array([5.0, 0, 0]), 2.0)
    assert np.allclose(pts[0], 0) and np.allclose(pts[-1], [5, 0, 0])
    assert len(pts) == 4 and np.diff(pts[:, 0]).max() <= 2.0
    rev = snapshot_positions(np.array([5.0, 0, 0]), np.zeros(3), 2.0)
    assert np.allclose(np.sort(pts[:, 0]), np.sort(rev[:, 0]))


def test_views_of_an_edge_are_the_same_both_ways(sphere):
    cams = ModelSettings().cameras()
    a, b = np.array([14.0, 0, 10]), np.array([12.0, 8, 12])
    for fwd, back in zip(
        edge_views(a, b, cams, sphere.centre, 2.0), edge_views(b, a, cams, sphere.centre, 2.0)
    ):
        assert np.allclose(fwd.eyes, back.eyes) and np.allclose(fwd.forward, back.forward)
    horizontal = edge_views(a, b, cams, sphere.centre, 2.0)[0]
    d = (b - a) * np.array([1, 1, 0])
    assert abs(horizontal.forward[0] @ d) < 1e-9  # perpendicular to the edge in x-y
    assert horizontal.forward[0] @ (sphere.centre - a) > 0  # facing the structure
    down = edge_views(a, b, cams, sphere.centre, 2.0)[1]
    assert np.allclose(down.forward[0], [0, 0, -1])


def test_mesh_structure_helper_keeps_faces():
    s = mesh_structure(plane_mesh(1.0, 1.0, 2))
    assert s.triangles == 8


def test_two_raster_engines_in_one_process_do_not_disturb_each_other(sphere):
    views = edge_views(
        np.array([14.0, 0, 10]),
        np.array([12.0, 8, 12]),
        ModelSettings(resolution=64).cameras(),
        sphere.centre,
        2.0,
    )
    first = make_engine("raster", sphere.vertices, sphere.faces)
    expected = first.visible(views)
    box = trimesh.creation.box(extents=(1, 1, 1))
    second = make_engine("raster", box.vertices, box.faces)  # its context becomes current on creation
    assert np.array_equal(first.visible(views), expected)
    assert len(second.visible(look_along_x(CameraSpec("h", 0.0, resolution=32), eyes=((-3.0, 0, 0),)))) > 0
    assert np.array_equal(first.visible(views), expected)


def test_scan_rectangle_holds_every_drawn_pixel():
    """The ID buffer is scanned only inside the rectangle the drawn chunks can reach: render the ssiv
    from poses near and far, some chunks straddling the near plane, and look for IDs outside it."""
    import moderngl

    from mocpp_app.coverage.raster import BOTH_SIDES, RasterEngine, look_at, perspective
    from mocpp_app.geometry.structure import load_structure

    ssiv = load_structure("ssiv")
    engine = RasterEngine(ssiv.vertices, ssiv.faces, mode="single", cull_back=False)
    cam = CameraSpec("h", 0.0, resolution=128)
    rng = np.random.default_rng(3)
    away = rng.normal(size=(40, 3)) * [1.0, 1.0, 0.3]
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    eyes = ssiv.centre + away * rng.uniform(1.0, 9.0, size=(40, 1))
    forward = ssiv.centre + rng.normal(size=(40, 3)) - eyes
    forward[:, 2] = 0.0
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    views = CameraViews(cam, eyes, forward, np.tile([0.0, 0.0, 1.0], (40, 1)))
    in_view, rects = engine._cull(views)
    ids, fbo = engine._target(cam.resolution)
    proj = perspective(cam.tan_half_fov, cam.near, cam.far)
    drawn = partial = 0
    with engine.ctx:
        engine.ctx.enable(moderngl.DEPTH_TEST)
        for k in range(len(views)):
            chunks = np.flatnonzero(in_view[k])
            if len(chunks) == 0:
                continue
            fbo.use()
            fbo.clear(color=(0, 0, 0, 0), depth=1.0)
            mvp = (proj @ look_at(eyes[k], forward[k], views.up[k])).T.astype("f4").tobytes()
            engine._draw(engine._id, mvp, engine._runs(chunks), BOTH_SIDES)
            image = np.frombuffer(ids.read(), dtype="<u4").reshape(cam.resolution, cam.resolution)
            rows, cols = np.nonzero(image)  # row = window y (GL reads bottom-up), col = window x
            x0, y0, x1, y1 = rects[k]
            assert ((cols >= x0) & (cols < x1) & (rows >= y0) & (rows < y1)).all()
            drawn += len(rows) > 0
            partial += (x1 - x0) * (y1 - y0) < cam.resolution**2
    assert drawn >= 10 and partial >= 5  # the check saw real images and rectangles that cut something


def test_closed_outward_meshes_are_recognised():
    from mocpp_app.geometry.structure import closed_outward

    box = trimesh.creation.box(extents=(1, 2, 3))
    assert closed_outward(box.vertices, box.faces)
    soup = box.triangles.reshape(-1, 3)  # unshared vertices, as an STL stores them
    assert closed_outward(soup, np.arange(len(soup)).reshape(-1, 3))
    assert not closed_outward(box.vertices, box.faces[:, ::-1])  # inside out
    cube = trimesh.creation.box(extents=(1, 1, 1)).apply_translation([5, 0, 0])
    two = trimesh.util.concatenate([box, cube])
    flipped = two.faces.copy()
    flipped[len(box.faces) :] = flipped[len(box.faces) :, ::-1]
    assert closed_outward(two.vertices, two.faces) and not closed_outward(two.vertices, flipped)
    assert not closed_outward(box.vertices, box.faces[1:])  # a hole
    plane = plane_mesh(1.0, 1.0, 2)
    assert not closed_outward(plane.vertices, plane.faces)


@pytest.mark.parametrize("mode", RASTER_MODES)
def test_front_faces_only_see_what_both_sides_see_on_closed_meshes(sphere, mode):
    """Culling back faces of a closed outward mesh changes nothing seen from outside it but tie pixels
    on silhouettes (drawn with both sides and no depth bias, a back face just behind the silhouette
    edge wins a few of them: up to 0.3 % of the area here); planners only render edges outside the
    bodies."""
    from mocpp_app.bench.coverage import random_clear_edges
    from mocpp_app.coverage.raster import RasterEngine
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem

    settings = ModelSettings(resolution=256)
    for structure in (sphere, load_structure("ssiv")):
        culled = RasterEngine(structure.vertices, structure.faces, mode=mode)
        both = RasterEngine(structure.vertices, structure.faces, mode=mode, cull_back=False)
        assert culled.cull_back and not both.cull_back
        areas = structure.face_areas
        same = differ = 0.0
        a, b = random_clear_edges(InspectionProblem(structure, settings), 6, 2)
        for p, q in zip(a, b):
            views = edge_views(p, q, settings.cameras(), structure.centre, settings.snapshot_spacing)
            x, y = culled.visible(views), both.visible(views)
            same += areas[np.intersect1d(x, y)].sum()
            differ += areas[np.setxor1d(x, y)].sum()
        assert same > 0 and differ <= 3e-3 * same


def _edges_around(structure, n: int, seed: int, settings: ModelSettings) -> list[list[CameraViews]]:
    """Views of n random edges around and through the structure (near, far, inside the box)."""
    lo, hi = structure.bounds
    span = hi - lo
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = lo + rng.uniform([-0.6, -0.6, 0.1], [1.6, 1.6, 1.3]) * span
        b = a + rng.normal(size=3) * min(span.max() * 0.3, 12.0)
        out.append(edge_views(a, b, settings.cameras(), structure.centre, settings.snapshot_spacing))
    return out


@pytest.mark.parametrize("cull_back", [None, False])
def test_readback_sees_exactly_what_the_compute_scan_sees(sphere, cull_back):
    """raster:readback (OpenGL 3.3 core: the ID image read back, marked with numpy) draws the same
    passes as `single` (compute shader scan), so the sets are identical, on every bundled structure:
    16-bit IDs on the sphere and the valve, 32-bit on the manifold (399k drawn pieces); with back
    faces culled and, `cull_back=False`, with both sides in one pass (back faces lose depth ties)."""
    from mocpp_app.coverage.raster import RasterEngine
    from mocpp_app.geometry.structure import load_structure

    settings = ModelSettings(resolution=128)
    for structure in (sphere, load_structure("ssiv"), load_structure("manifold")):
        readback = RasterEngine(structure.vertices, structure.faces, mode="readback", cull_back=cull_back)
        single = RasterEngine(structure.vertices, structure.faces, mode="single", cull_back=cull_back)
        assert readback._id_dtype == ("u2" if readback.n_pieces < 0xFFFF else "u4")
        seen = 0
        for views in _edges_around(structure, 4, 7, settings):
            r = readback.visible(views)
            assert np.array_equal(r, single.visible(views))
            seen += len(r)
        assert seen > 50  # the edges really saw the structure
        assert readback.frames_rendered == single.frames_rendered
        readback.close()
        single.close()


def test_readback_agrees_with_the_prepass_mode_on_the_sphere(sphere):
    """The sphere's own mode (prepass, depth EQUAL) and readback: the same area up to depth ties."""
    settings = ModelSettings(resolution=128)
    readback = make_engine("raster:readback", sphere.vertices, sphere.faces)
    prepass = make_engine("raster:prepass", sphere.vertices, sphere.faces)
    same = differ = 0.0
    for views in _edges_around(sphere, 4, 3, settings):
        x, y = readback.visible(views), prepass.visible(views)
        same += sphere.face_areas[np.intersect1d(x, y)].sum()
        differ += sphere.face_areas[np.setxor1d(x, y)].sum()
    assert same > 0 and differ <= 1e-3 * same


def test_embree_drops_rays_that_slip_through_a_crack_of_a_closed_mesh():
    """Seen on the ssiv: from this pose, one ray slips between two triangles at the base plate's edge
    and meets the plate's underside (6.4 m², resting on the seabed) from inside. On a closed outward
    mesh such a back-face first hit is dropped, so embree agrees with the (watertight) rasterizer."""
    from mocpp_app.geometry.structure import load_structure

    ssiv = load_structure("ssiv")
    tri = ssiv.vertices[ssiv.faces]
    underside = np.flatnonzero(np.all(np.abs(tri[:, :, 2]) < 1e-9, axis=1))  # the plate's bottom
    assert ssiv.face_areas[underside].sum() == pytest.approx(12.8) and ssiv.closed_outward
    camera = CameraSpec("horizontal", 0.0)
    view = CameraViews(
        camera,
        np.array([[-4.0783, 2.08665, 1.9217]]),
        np.array([[1.0, 0.0, 0.0]]),
        np.array([[0.0, 0.0, 1.0]]),
    )
    leaky = make_engine("embree", ssiv.vertices, ssiv.faces)
    leaky.cull_back = False
    assert np.isin(underside, leaky.visible([view])).any()  # the crack is real: embree is not watertight
    embree = make_engine("embree", ssiv.vertices, ssiv.faces).visible([view])
    raster = make_engine("raster", ssiv.vertices, ssiv.faces).visible([view])
    assert not np.isin(underside, embree).any() and not np.isin(underside, raster).any()
    areas = ssiv.face_areas
    differ = np.setxor1d(embree, raster)
    assert areas[differ].sum() < 1e-3 * areas[np.union1d(embree, raster)].sum()
