"""Inspection quality (issue 23): incidence and GSD limits in both engines, the operator's camera rig,
and what evaluate and grid say about them. Real engines, real plans, the real CLI; small images."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mocpp_app.coverage.engine import make_engine
from mocpp_app.coverage.views import counts, edge_views
from mocpp_app.errors import MocppError
from mocpp_app.geometry.raycast import RayScene
from mocpp_app.geometry.structure import load_structure
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import CameraSpec, ModelSettings, load_cameras

RES = 96
# At 96 px the pixel angle is 2 tan(23 deg) / 96 = 8.8 mm per metre: 40 mm is met head-on within 4.5 m.
LIMITS = dict(max_gsd_mm=40.0, max_incidence_deg=60.0)
MODES = ["raster:single", "raster:culled", "raster:prepass", "raster:readback", "embree"]


def mocpp(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def sphere_plans(tmp_path_factory):
    """Real plans: the circling planner's sweeps of the sphere at RES px, exported as plan files."""
    folder = tmp_path_factory.mktemp("plans")
    run = folder / "run.json"
    out = mocpp("plan", "--structure", "sphere", "--planner", "circling", "--resolution", str(RES),
                "--out", str(run), "--quiet")  # fmt: skip
    assert out.returncode == 0, out.stderr
    doc = json.loads(run.read_text())
    paths = []
    for k in (1, 2, len(doc["plans"]) - 1):  # as `mocpp export` writes them: structure, settings, waypoints
        path = folder / f"plan{k}.json"
        wps = [dict(zip("xyz", p)) for p in doc["plans"][k]["waypoints"]]
        path.write_text(
            json.dumps({"structure": doc["structure"], "settings": doc["settings"], "waypoints": wps})
        )
        paths.append(path)
    return paths


def plan_points(path) -> np.ndarray:
    return np.array([[w["x"], w["y"], w["z"]] for w in json.loads(path.read_text())["waypoints"]])


def independent_score(structure, settings: ModelSettings, points: np.ndarray, collides: np.ndarray) -> float:
    """The rule computed from scratch: own pixel rays, embree first hits, the hit distance by
    Moller-Trumbore on the hit triangle, GSD = distance x 2 tan(fov/2)/resolution / cos(incidence)."""
    scene = RayScene(structure.vertices, structure.faces)
    tri = structure.vertices[structure.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    covered = np.zeros(structure.triangles, dtype=bool)
    max_inc, max_gsd = settings.max_incidence_deg, settings.max_gsd_mm
    for i in np.flatnonzero(~collides):
        for v in edge_views(points[i], points[i + 1], settings.cameras(), structure.centre, 2.0, (0, 0)):
            cam = v.camera
            w, h = cam.resolution, cam.resolution_y
            tx, ty = np.tan(np.radians(cam.fov_deg) / 2), np.tan(np.radians(cam.fov_v_deg) / 2)
            u = (2 * (np.arange(w) + 0.5) / w - 1) * tx
            s = (2 * (np.arange(h) + 0.5) / h - 1) * ty
            uu, ss = np.meshgrid(u, s)
            right = np.cross(v.forward, v.up)
            for k in range(len(v)):
                d = v.forward[k] + uu.reshape(-1, 1) * right[k] + ss.reshape(-1, 1) * v.up[k]
                o = np.broadcast_to(v.eyes[k], d.shape)
                ids = scene.first_hit(o, d, cam.near, cam.far)
                hit = ids >= 0
                f, dd = ids[hit], d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
                e1, e2 = tri[f, 1] - tri[f, 0], tri[f, 2] - tri[f, 0]
                p = np.cross(dd, e2)
                t = np.einsum("ij,ij->i", e2, np.cross(v.eyes[k] - tri[f, 0], e1)) / np.einsum(
                    "ij,ij->i", e1, p
                )
                cos = np.abs(np.einsum("ij,ij->i", dd, normal[f]))
                gsd = 1000.0 * t * (2 * tx / w) / cos
                ok = np.ones(len(f), dtype=bool)
                if max_inc > 0:
                    ok &= cos >= np.cos(np.radians(max_inc))
                if max_gsd > 0:
                    ok &= gsd <= max_gsd
                covered[f[ok]] = True
    areas = structure.face_areas
    return 1.0 - areas[covered].sum() / areas.sum()


def test_limits_off_and_limits_never_reached_see_exactly_the_same(sphere):
    """(0, 0) takes the unlimited path; limits no pixel can break give the same sets in every mode."""
    off = ModelSettings(resolution=RES)
    loose = off.replace(max_gsd_mm=1e5, max_incidence_deg=90.0)
    assert off.cameras().limits == (0.0, 0.0)
    views_off = [
        edge_views(np.array([14.0, -6, 10]), np.array([12.0, 8, 12]), off.cameras(), sphere.centre, 2.0)
    ]
    views_loose = [
        edge_views(np.array([14.0, -6, 10]), np.array([12.0, 8, 12]), loose.cameras(), sphere.centre, 2.0)
    ]
    assert not any(v.limited for v in views_off[0]) and all(v.limited for v in views_loose[0])
    for mode in MODES:
        engine = make_engine(mode, sphere.vertices, sphere.faces)
        a = [engine.visible(g) for g in views_off]
        b = [engine.visible(g) for g in views_loose]
        assert all(len(x) > 50 and np.array_equal(x, y) for x, y in zip(a, b)), mode


@pytest.mark.parametrize("name", ["sphere", "ssiv"])
def test_engines_agree_with_limits(sphere, name):
    """On collision-free edges around the structure (as plans fly them), raster and embree count the
    same area under limits that bind."""
    from mocpp_app.bench.coverage import random_clear_edges

    structure = sphere if name == "sphere" else load_structure(name)
    settings = ModelSettings(resolution=128, max_gsd_mm=40.0, max_incidence_deg=60.0)
    areas = structure.face_areas
    with InspectionProblem(structure, settings) as problem:
        a, b = random_clear_edges(problem, 6, 3)
    ref = make_engine("embree", structure.vertices, structure.faces)
    both, only_r, only_e = np.zeros(2), np.zeros(2), np.zeros(2)
    unlimited = 0.0
    for p, q in zip(a, b):
        views = edge_views(p, q, settings.cameras(), structure.centre, 2.0)
        e = set(ref.visible(views).tolist())
        unlimited += areas[
            ref.visible(edge_views(p, q, settings.cameras(), structure.centre, 2.0, (0, 0)))
        ].sum()
        for i, mode in enumerate(("raster:single", "raster:prepass")):
            r = set(make_engine(mode, structure.vertices, structure.faces).visible(views).tolist())
            both[i] += areas[list(r & e)].sum()
            only_r[i] += areas[list(r - e)].sum()
            only_e[i] += areas[list(e - r)].sum()
    assert both.min() > 0 and both.max() < 0.9 * unlimited  # the limits bind, and something counts
    assert (both / (both + only_e)).min() >= 0.99  # area-weighted recall of raster against embree
    assert (both / (both + only_r)).min() >= 0.99  # precision


def test_independent_rule_agrees_with_evaluate_and_limits_never_lower_the_score(sphere, sphere_plans):
    settings = ModelSettings(resolution=RES, **LIMITS)
    with InspectionProblem(sphere, settings, engine="raster") as problem:
        for path in sphere_plans[:1]:
            points = plan_points(path)
            ev = problem.evaluate(points)
            mine = independent_score(sphere, settings, points, ev.edge_collides)
            limits = [
                f"--max-gsd-mm={LIMITS['max_gsd_mm']}",
                f"--max-incidence-deg={LIMITS['max_incidence_deg']}",
            ]
            scores = {}
            for engine in ("raster", "embree"):
                out = mocpp("evaluate", str(path), *limits, "--engine", engine, "--quiet")
                assert out.returncode == 0, out.stderr
                scores[engine] = json.loads(out.stdout)
                assert abs(scores[engine]["coverage_score"] - mine) <= 0.02, (engine, mine, scores[engine])
                # the score at the limits is never lower (never covers more) than without them
                assert scores[engine]["coverage_score"] >= scores[engine]["coverage_score_without_limits"]
            assert mine > ev.coverage_score - 0.02 and mine > 0.02  # the limits matter on these plans


def test_tighter_limits_never_cover_more(sphere_problem, sphere_plans):
    points = plan_points(sphere_plans[2])
    scores = []
    for gsd, inc in [(0, 0), (80, 0), (40, 0), (40, 75), (40, 45), (20, 45)]:
        s = sphere_problem.settings.replace(max_gsd_mm=float(gsd), max_incidence_deg=float(inc))
        with InspectionProblem(sphere_problem.structure, s, engine="raster") as p:
            scores.append(p.evaluate(points).coverage_score)
    assert all(b >= a for a, b in zip(scores, scores[1:])), scores
    assert scores[-1] > scores[0] + 0.1


def test_evaluate_prints_the_gsd_statistics(sphere_plans):
    out = mocpp("evaluate", str(sphere_plans[0]), "--max-gsd-mm", "40")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    for key in ("coverage_score", "energy", "collisions", "covered_area", "total_area"):
        assert key in doc  # today's keys stay
    assert doc["max_gsd_mm"] == 40.0 and doc["max_incidence_deg"] == 0.0
    assert doc["coverage_at_limits"] == pytest.approx(1 - doc["coverage_score"], abs=1e-6)
    assert 0 < doc["gsd_median_mm"] <= doc["gsd_p95_mm"] <= 40.0
    assert doc["gsd_engine"] == "raster"
    # the GSD map covers what the score covers (same rule, same first hits)
    assert doc["gsd_covered_area"] == pytest.approx(doc["covered_area"], rel=0.01)
    emb = json.loads(
        mocpp("evaluate", str(sphere_plans[0]), "--max-gsd-mm", "40", "--engine", "embree").stdout
    )
    assert emb["gsd_engine"] == "embree"
    assert emb["gsd_median_mm"] == pytest.approx(doc["gsd_median_mm"], rel=0.03)
    assert emb["gsd_p95_mm"] == pytest.approx(doc["gsd_p95_mm"], rel=0.03)


RIG = [
    {"name": "survey", "pitch_deg": 0.0, "fov_h_deg": 70.0, "fov_v_deg": 55.41, "resolution_x": 4000,
     "resolution_y": 3000, "near": 0.1, "far": 10.0},
    {"name": "gimbal", "pitch_deg": -30.0, "yaw_offset_deg": 0.0, "fov_h_deg": 46.0, "fov_v_deg": 46.0,
     "resolution_x": 64, "resolution_y": 64, "near": 0.1, "far": 10.0},
]  # fmt: skip


def test_camera_rig_file_loads_and_changes_coverage(tmp_path, sphere, sphere_plans):
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(RIG))
    rig = load_cameras(path)
    assert [c.name for c in rig] == ["survey", "gimbal"]
    assert rig[0].size == (4000, 3000) and not rig[0].square and rig[1].square
    toml = tmp_path / "rig.toml"
    toml.write_text('[[cameras]]\nname = "survey"\npitch_deg = 0\nfov_h_deg = 70.0\nfov_v_deg = 55.41\n'
                    'resolution_x = 4000\nresolution_y = 3000\n')  # fmt: skip
    assert load_cameras(toml)[0] == rig[0]
    # gimbal pose: forward 30 deg below the horizon
    gimbal = edge_views(np.array([14.0, 0, 10]), np.array([14.0, 4, 10]), rig, sphere.centre, 2.0)[1]
    assert np.degrees(np.arcsin(gimbal.forward[:, 2])) == pytest.approx(np.full(len(gimbal), -30.0))
    # the 4000 x 3000 70 deg sensor resolves 7 mm within 10 m head-on; the reference 96 px camera at
    # most 0.8 m away (no waypoint is that close): with the rig the limit is met, without it not at all
    points = plan_points(sphere_plans[1])[:6]  # a few edges: 12 Mpixel frames
    base = ModelSettings(resolution=RES, max_gsd_mm=7.0)
    with InspectionProblem(sphere, base) as p0, InspectionProblem(sphere, base.with_rig(rig)) as p1:
        assert p0.evaluate(points).coverage_score == 1.0
        with_rig = p1.evaluate(points).coverage_score
        assert with_rig < 0.8
    # a rig of the two reference cameras is the reference model, exactly
    ref = ModelSettings(resolution=RES)
    same = ref.with_rig(tuple(CameraSpec.from_dict(c.to_dict()) for c in ref.cameras()))
    with InspectionProblem(sphere, ref) as p0, InspectionProblem(sphere, same) as p1:
        assert np.array_equal(p0.evaluate(points).covered, p1.evaluate(points).covered)


def test_non_square_camera_agrees_between_engines(sphere):
    cam = CameraSpec("wide", -10.0, 70.0, 120, 0.1, 10.0, 20.0, None, 80)
    assert cam.tan_half_v == pytest.approx(np.tan(np.radians(35)) * 80 / 120)
    areas = sphere.face_areas
    sets = []
    for mode in ("raster:single", "raster:readback", "embree"):
        engine = make_engine(mode, sphere.vertices, sphere.faces)
        views = edge_views(
            np.array([14.0, -6, 10]), np.array([13.0, 6, 4]), (cam,), sphere.centre, 2.0, (40, 60)
        )
        sets.append(engine.visible(views))
    for r in sets[:2]:
        both = areas[np.intersect1d(r, sets[2])].sum()
        assert both / areas[sets[2]].sum() >= 0.97 and both / areas[r].sum() >= 0.97


def test_rig_is_recorded_in_run_files_and_reused_by_evaluate(tmp_path):
    rig = [
        dict(RIG[1], resolution_x=80, resolution_y=60, fov_v_deg=35.0),
        dict(RIG[1], name="down", pitch_deg=-90.0),
    ]
    (tmp_path / "rig.json").write_text(json.dumps({"cameras": rig}))
    run = tmp_path / "run.json"
    out = mocpp("plan", "--structure", "sphere", "--planner", "circling", "--cameras", "rig.json",
                "--max-incidence-deg", "70", "--out", "run.json", "--quiet", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    doc = json.loads(run.read_text())
    cams = doc["settings"]["cameras"]
    assert [c["name"] for c in cams] == ["gimbal", "down"] and cams[0]["resolution_y"] == 60
    assert doc["settings"]["max_incidence_deg"] == 70.0
    assert mocpp("export", "run.json", "--plan-id", "1", "--out", "plan.json", cwd=tmp_path).returncode == 0
    ev = mocpp("evaluate", "plan.json", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    assert json.loads(ev.stdout)["coverage_score"] == pytest.approx(
        doc["plans"][1]["coverage_score"], abs=1e-6
    )


def test_bad_camera_files_and_unreachable_gsd_are_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"name": "x", "pitch_deg": 0, "resolution_x": 4.5}]))
    out = mocpp("grid", "--structure", "sphere", "--cameras", str(bad))
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "resolution_x" in out.stderr
    with pytest.raises(MocppError):
        load_cameras(tmp_path / "missing.json")
    out = mocpp("grid", "--structure", "sphere", "--resolution", str(RES), "--max-gsd-mm", "8")
    assert out.returncode == 0
    assert "--max-gsd-mm 8 is met head-on only within 0.905 m" in out.stderr and "--buffer" in out.stderr
    out = mocpp("grid", "--structure", "sphere", "--max-gsd-mm", "0.4", "--volume-scaling", "30",
                "--buffer", "0.45", "--safety-buffer", "0.3")  # fmt: skip
    assert "the closest candidate waypoint is 0.548 m away" in out.stderr and "smaller --buffer" in out.stderr


@pytest.mark.parametrize("name", ["sphere", "ssiv"])
def test_prepass_split_covers_exactly_what_the_rule_on_every_fragment_covers(sphere, name):
    """The prepass marks pieces wholly inside the counting ball with the unlimited shader and skips
    those wholly outside (raster.SPLIT_VERTEX_SHADER): the covered sets are identical to the rule
    applied on every fragment, for GSD only, incidence only and both, and the limits bind."""
    from mocpp_app.bench.coverage import random_clear_edges
    from mocpp_app.coverage.raster import RasterEngine

    structure = sphere if name == "sphere" else load_structure(name)
    with InspectionProblem(structure, ModelSettings(resolution=RES)) as problem:
        a, b = random_clear_edges(problem, 6, 5)
    split = RasterEngine(structure.vertices, structure.faces, mode="prepass")
    every = RasterEngine(structure.vertices, structure.faces, mode="prepass", quality_split=False)
    assert split.quality_split and not every.quality_split
    cams = ModelSettings(resolution=256).cameras()
    for limits in ((0.0, 8.0), (45.0, 0.0), (60.0, 8.0)):
        unlimited = limited = 0
        for p, q in zip(a, b):
            views = edge_views(p, q, cams, structure.centre, 2.0, limits)
            got, want = split.visible(views), every.visible(views)
            assert np.array_equal(got, want), (limits, len(np.setxor1d(got, want)))
            unlimited += len(split.visible(edge_views(p, q, cams, structure.centre, 2.0, (0.0, 0.0))))
            limited += len(got)
        assert 0 < limited < unlimited, limits


def test_a_rigs_far_plane_sets_the_grids_far_filter(tmp_path, sphere):
    """With --cameras the grid drops the points no camera of the rig reaches (its largest far), not
    those beyond the square --far: a rig of 4 m cameras gives the grid of --far 4, whatever --far is."""
    rig = [
        {"name": "side", "pitch_deg": 0, "fov_h_deg": 46, "resolution_x": RES, "near": 0.1, "far": 3.0},
        {"name": "down", "pitch_deg": -90, "fov_h_deg": 46, "resolution_x": RES, "near": 0.1, "far": 4.0},
    ]
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(rig))
    settings = ModelSettings(resolution=RES).with_rig(load_cameras(path))
    assert settings.far == 10.0 and settings.camera_far == 4.0
    assert ModelSettings(far=7.0).camera_far == 7.0  # no rig: the square cameras' --far

    def count(*args: str) -> int:
        out = mocpp("grid", "--structure", "sphere", *args)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)["count"]

    with_rig, far4, far10 = count("--cameras", str(path)), count("--far", "4"), count()
    assert with_rig == far4 < far10
    keep_far = "--no-drop-far-points"
    assert count("--cameras", str(path), keep_far) == count("--far", "4", keep_far)


def test_coarse_settings_shrink_every_camera_by_one_factor_and_keep_the_gsd_rule():
    """ModelSettings.coarse: images about `pixels` on their smaller side, every camera by the same
    whole factor, the GSD limit scaled so that the same hits count (pixel angle times the factor)."""
    s = ModelSettings(max_gsd_mm=8.0, max_incidence_deg=60.0)
    c = s.coarse(256)
    assert [cam.size for cam in c.cameras()] == [(256, 256), (256, 256)]
    assert c.max_gsd_mm == 32.0 and c.max_incidence_deg == 60.0 and c.far == s.far
    wide = CameraSpec("wide", -30.0, fov_deg=70.0, resolution=4000, resolution_y=3000)
    rig = (wide, CameraSpec("down", -90.0))
    cr = s.with_rig(rig).coarse(256)
    assert [cam.size for cam in cr.cameras()] == [(1000, 750), (256, 256)]  # factor 1024 // 256 = 4
    assert cr.cameras()[0].fov_v_deg == pytest.approx(rig[0].fov_v_deg)
    rng = np.random.default_rng(1)
    dist, cos = rng.uniform(0.5, 10.0, 5000), rng.uniform(0.05, 1.0, 5000)
    for full, small in zip(s.with_rig(rig).cameras(), cr.cameras()):
        assert (counts(full, s.limits, dist, cos) == counts(small, cr.limits, dist, cos)).all()
    assert ModelSettings(resolution=500).coarse(256) is None
    assert ModelSettings(max_gsd_mm=9e4).coarse(64).max_gsd_mm == 1e5  # at most the setting's bound
