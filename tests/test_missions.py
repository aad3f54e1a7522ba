"""Mission files (issue 15): every format read back by an independent reader (json for the .plan, pymavlink
for QGC WPL 110, zipfile + ElementTree with the WPML namespace for KMZ, csv.DictReader), converted back
to the mesh frame with pymap3d, and compared with the plan (within 1 cm, bearings 0, 90 and 217); the
yaw checked against the geometry (perpendicular to the edge, facing the structure); the snapshot poses
against coverage.views.edge_views; the safety refusals and warnings through the real CLI."""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pymap3d
import pytest
from scipy.spatial import cKDTree

from mocpp_app.cli import main
from mocpp_app.coverage.views import edge_views
from mocpp_app.errors import MocppError
from mocpp_app.geometry.headings import look_directions, yaw_degrees
from mocpp_app.geometry.structure import load_structure
from mocpp_app.missions import MissionOptions, build_mission
from mocpp_app.runs import RUN_FORMAT, plan_file
from mocpp_app.settings import ModelSettings

ORIGIN = (47.3977418, 8.5455938, 488.0)
WPML = "{http://www.dji.com/wpmz/1.0.2}"
KML = "{http://www.opengis.net/kml/2.2}"
R = 14.0  # waypoints 14 m from the sphere's centre: 4 m clear of its 10 m surface

# Key sets of a .plan QGroundControl itself saved (MAVSDK src/mavsdk/plugins/mission_raw/test_plans/
# qgroundcontrol_sample*.plan and QGC's dev guide file_formats/plan.md).
QGC_TOP = {"fileType", "geoFence", "groundStation", "mission", "rallyPoints", "version"}
QGC_MISSION = {
    "cruiseSpeed",
    "firmwareType",
    "globalPlanAltitudeMode",
    "hoverSpeed",
    "items",
    "plannedHomePosition",
    "vehicleType",
    "version",
}
QGC_NAV_ITEM = {
    "AMSLAltAboveTerrain",
    "Altitude",
    "AltitudeMode",
    "autoContinue",
    "command",
    "doJumpId",
    "frame",
    "params",
    "type",
}
QGC_CMD_ITEM = {"autoContinue", "command", "doJumpId", "frame", "params", "type"}


@pytest.fixture(scope="module")
def sphere():
    return load_structure("sphere")


def ring(n: int, z: float = 2.0, closed: bool = True) -> np.ndarray:
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    pts = np.stack([R * np.cos(t), R * np.sin(t), np.full(n, z)], axis=1)
    return np.vstack([pts, pts[:1]]) if closed else pts


def make_run(sphere, plans: list[np.ndarray], collisions=None, settings: dict | None = None) -> dict:
    """A hand-built run file on the bundled sphere, yaw from geometry/headings.py as planners record it."""
    out = []
    for i, pts in enumerate(plans):
        yaw = yaw_degrees(look_directions(pts[:-1], pts[1:], sphere.centre))
        out.append(
            {
                "id": i,
                "nondominated": True,
                "coverage_score": 0.2,
                "energy": 10.0,
                "collisions": 0 if collisions is None else collisions[i],
                "waypoint_ids": None,
                "waypoints": pts.round(4).tolist(),
                "yaw_deg": [round(float(v), 3) for v in yaw],
            }
        )
    return {
        "format": RUN_FORMAT,
        "structure": sphere.describe(),
        "settings": settings or ModelSettings().to_dict(),
        "planner": {"name": "hand", "params": {}, "seed": 0},
        "plans": out,
        "history": [],
    }


def plan_doc(run: dict, k: int = 0) -> dict:
    return plan_file(run, run["plans"][k], "hand")


def plan_points(run: dict, k: int = 0) -> np.ndarray:
    return np.asarray(run["plans"][k]["waypoints"], dtype=float)


def to_mesh(lat, lon, alt, bearing: float, mode: str = "relative") -> np.ndarray:
    """An independent inverse: pymap3d geodetic -> ENU, then undo the bearing by its rotation matrix."""
    h = np.asarray(alt, float) + (ORIGIN[2] if mode == "relative" else 0.0)
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat, float), np.asarray(lon, float), h, *ORIGIN)
    b = math.radians(bearing)
    x_axis = np.array([math.sin(b), math.cos(b)])  # +x in (east, north)
    y_axis = np.array([-math.cos(b), math.sin(b)])  # +y: +x turned 90 degrees counter-clockwise
    en = np.stack([e, n], axis=1)
    return np.stack([en @ x_axis, en @ y_axis, u], axis=1)


def read_qgc(data: bytes) -> tuple[np.ndarray, list[float], dict]:
    doc = json.loads(data)
    nav = [it for it in doc["mission"]["items"] if it["command"] == 16]
    geo = np.array([it["params"][4:7] for it in nav], dtype=float)
    return geo, [it["params"][3] for it in nav], doc


def read_wpl(path) -> tuple[np.ndarray, list[float], list]:
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    loader.load(str(path))
    items = [loader.wp(i) for i in range(loader.count())]
    nav = [w for w in items[1:] if w.command == 16]
    return np.array([[w.x, w.y, w.z] for w in nav], dtype=float), [w.param4 for w in nav], items


def read_kmz(data: bytes) -> tuple[np.ndarray, list[float], dict]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        names = set(zf.namelist())
        docs = {n: ET.fromstring(zf.read(n)) for n in ("wpmz/template.kml", "wpmz/waylines.wpml")}
    way = docs["wpmz/waylines.wpml"]
    rows, headings = [], []
    for pm in way.iter(f"{KML}Placemark"):
        lon, lat = (float(v) for v in pm.find(f"{KML}Point/{KML}coordinates").text.split(","))
        rows.append([lat, lon, float(pm.find(f"{WPML}executeHeight").text)])
        hp = pm.find(f"{WPML}waypointHeadingParam")
        assert hp.find(f"{WPML}waypointHeadingMode").text == "fixed"
        headings.append(float(hp.find(f"{WPML}waypointHeadingAngle").text))
    return np.array(rows), headings, {"names": names, **docs}


def read_csv(data: bytes) -> tuple[list[dict], list[dict]]:
    rows = list(csv.DictReader(io.StringIO(data.decode())))
    return [r for r in rows if r["kind"] == "waypoint"], [r for r in rows if r["kind"] == "snapshot"]


def check_headings(geo_pts: np.ndarray, headings: np.ndarray, bearing: float, sphere, arrival: bool) -> None:
    """In ENU (from the file's own coordinates): the heading is perpendicular to its edge and faces
    the structure's centre, so the horizontal camera looks at it across the edge."""
    enu = np.stack(pymap3d.geodetic2enu(geo_pts[:, 0], geo_pts[:, 1], geo_pts[:, 2], *ORIGIN), axis=1)
    edges = np.diff(enu[:, :2], axis=0)
    h = np.radians(np.asarray(headings, float))
    look = np.stack([np.sin(h), np.cos(h)], axis=1)  # compass heading -> (east, north)
    look = look[1:] if arrival else look[:-1]  # the yaw held on each edge
    centre_en = to_mesh_inverse_centre(sphere, bearing)
    mid = 0.5 * (enu[:-1, :2] + enu[1:, :2])
    unit = edges / np.linalg.norm(edges, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", look, unit)).max() < 1e-3
    assert (np.einsum("ij,ij->i", look, centre_en - mid) > 0).all()


def to_mesh_inverse_centre(sphere, bearing: float) -> np.ndarray:
    c = sphere.centre
    b = math.radians(bearing)
    return np.array([c[0] * math.sin(b) - c[1] * math.cos(b), c[0] * math.cos(b) + c[1] * math.sin(b)])


@pytest.mark.parametrize("bearing", [0.0, 90.0, 217.0])
def test_every_format_round_trips_within_1cm(sphere, tmp_path, bearing):
    run = make_run(sphere, [ring(9)])
    doc, want = plan_doc(run), plan_points(run)
    opts = MissionOptions(origin=ORIGIN, bearing=bearing)

    _, data, _ = build_mission(doc, "qgc", opts)
    geo, yaw, _ = read_qgc(data)
    assert np.abs(to_mesh(*geo.T, bearing) - want).max() < 0.01
    check_headings(geo + [0, 0, ORIGIN[2]], yaw, bearing, sphere, arrival=True)

    _, data, _ = build_mission(doc, "wpl", opts)
    path = tmp_path / "m.waypoints"
    path.write_bytes(data)
    geo, yaw, items = read_wpl(path)
    assert np.abs(to_mesh(*geo.T, bearing) - want).max() < 0.01
    assert (items[0].x, items[0].y, items[0].z) == pytest.approx(ORIGIN)  # item 0: home
    check_headings(geo + [0, 0, ORIGIN[2]], yaw, bearing, sphere, arrival=True)

    _, data, _ = build_mission(doc, "kmz", opts)
    geo, yaw, _ = read_kmz(data)
    assert np.abs(to_mesh(*geo.T, bearing) - want).max() < 0.01
    check_headings(geo + [0, 0, ORIGIN[2]], yaw, bearing, sphere, arrival=False)

    _, data, _ = build_mission(doc, "csv", opts)
    wps, _ = read_csv(data)
    geo = np.array([[float(r["lat"]), float(r["lon"]), float(r["alt"])] for r in wps])
    assert np.abs(to_mesh(*geo.T, bearing) - want).max() < 0.01
    local = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in wps])
    assert np.abs(local - want).max() < 1e-4
    check_headings(geo + [0, 0, ORIGIN[2]], [float(r["heading_deg"]) for r in wps], bearing, sphere, False)


def test_amsl_mode_round_trips_and_uses_frame_0(sphere):
    run = make_run(sphere, [ring(7, z=-3.0)])
    opts = MissionOptions(origin=ORIGIN, bearing=217.0, altitude_mode="amsl")
    _, data, summary = build_mission(plan_doc(run), "qgc", opts)
    geo, _, doc = read_qgc(data)
    assert np.abs(to_mesh(*geo.T, 217.0, mode="amsl") - plan_points(run)).max() < 0.01
    nav = [it for it in doc["mission"]["items"] if it["command"] == 16]
    assert {it["frame"] for it in nav} == {0} and {it["AltitudeMode"] for it in nav} == {2}
    assert doc["mission"]["globalPlanAltitudeMode"] == 2
    assert any("below the origin altitude" in w for w in summary["warnings"])  # z = -3 for a drone


def test_qgc_plan_has_qgroundcontrols_keys_and_types(sphere):
    run = make_run(sphere, [ring(6)])
    _, data, summary = build_mission(plan_doc(run), "qgc", MissionOptions(origin=ORIGIN, speed=2.5))
    doc = json.loads(data)
    assert set(doc) == QGC_TOP and doc["fileType"] == "Plan" and doc["version"] == 1
    assert doc["groundStation"] == "QGroundControl"
    assert doc["geoFence"] == {"circles": [], "polygons": [], "version": 2}
    assert doc["rallyPoints"] == {"points": [], "version": 2}
    m = doc["mission"]
    assert set(m) == QGC_MISSION and m["version"] == 2 and m["firmwareType"] == 12 and m["vehicleType"] == 2
    assert m["cruiseSpeed"] == m["hoverSpeed"] == 2.5
    assert m["plannedHomePosition"] == pytest.approx(list(ORIGIN))
    items = m["items"]
    assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
    for it in items:
        assert it["type"] == "SimpleItem" and it["autoContinue"] is True
        assert len(it["params"]) == 7 and all(isinstance(v, int | float) for v in it["params"])
        if it["command"] == 16:
            assert set(it) == QGC_NAV_ITEM and it["AMSLAltAboveTerrain"] is None
            assert it["frame"] == 3 and it["AltitudeMode"] == 1 and it["Altitude"] == it["params"][6]
        else:
            assert set(it) == QGC_CMD_ITEM and it["frame"] == 2
    # camera: trigger every snapshot_spacing metres from the first waypoint, off after the last
    cams = [(k, it["params"][0]) for k, it in enumerate(items) if it["command"] == 206]
    assert [c[1] for c in cams] == [2.0, 0.0]
    assert items[cams[0][0] - 1]["command"] == 16 and cams[0][0] == 1
    assert cams[1][0] == len(items) - 1
    # lat/lon with at least 7 decimals (text), as JSON numbers
    text = data.decode()
    assert f"{items[0]['params'][4]:.7f}"[:-1] in text
    assert summary["items"] == len(items)


def test_wpl_is_tab_separated_and_pymavlink_reads_every_item(sphere, tmp_path):
    run = make_run(sphere, [ring(6)])
    _, data, summary = build_mission(plan_doc(run), "wpl", MissionOptions(origin=ORIGIN))
    lines = data.decode().splitlines()
    assert lines[0] == "QGC WPL 110"
    assert all(len(line.split("\t")) == 12 for line in lines[1:])
    assert lines[1].split("\t")[:4] == ["0", "1", "0", "16"]
    path = tmp_path / "m.waypoints"
    path.write_bytes(data)
    _, _, items = read_wpl(path)
    assert len(items) == summary["items"] + 1
    assert [w.seq for w in items] == list(range(len(items)))
    assert [w.command for w in items].count(206) == 2
    assert {w.frame for w in items if w.command == 16 and w.seq > 0} == {3}


def test_kmz_is_dji_wpml_with_fixed_headings_and_camera_pitch(sphere):
    settings = ModelSettings().to_dict()
    settings["cameras"][0]["pitch_deg"] = -20.0  # a tilted "horizontal" camera: the gimbal follows it
    run = make_run(sphere, [ring(6)], settings=settings)
    _, data, summary = build_mission(plan_doc(run), "kmz", MissionOptions(origin=ORIGIN, speed=3.0))
    _, headings, docs = read_kmz(data)
    assert {"wpmz/template.kml", "wpmz/waylines.wpml"} <= docs["names"]
    for name in ("wpmz/template.kml", "wpmz/waylines.wpml"):
        root = docs[name]
        assert root.tag == f"{KML}kml"
        mc = root.find(f"{KML}Document/{WPML}missionConfig")
        assert mc.find(f"{WPML}flyToWaylineMode").text == "safely"
        assert mc.find(f"{WPML}droneInfo/{WPML}droneEnumValue") is not None
        folder = root.find(f"{KML}Document/{KML}Folder")
        assert folder.find(f"{WPML}templateId").text == "0"
        pms = folder.findall(f"{KML}Placemark")
        assert [int(p.find(f"{WPML}index").text) for p in pms] == list(range(summary["waypoints"]))
        pitches = {float(e.text) for e in root.iter(f"{WPML}gimbalPitchRotateAngle")}
        assert pitches == {-20.0}
        yaws = [float(e.text) for e in root.iter(f"{WPML}aircraftHeading")]
        assert yaws == pytest.approx(headings) and all(-180 <= h <= 180 for h in yaws)
        trig = [t for t in root.iter(f"{WPML}actionTrigger")]
        dist = [t for t in trig if t.find(f"{WPML}actionTriggerType").text == "multipleDistance"]
        assert len(dist) == 1 and float(dist[0].find(f"{WPML}actionTriggerParam").text) == 2.0
    way = docs["wpmz/waylines.wpml"].find(f"{KML}Document/{KML}Folder")
    assert way.find(f"{WPML}executeHeightMode").text == "relativeToStartPoint"
    assert float(way.find(f"{WPML}autoFlightSpeed").text) == 3.0
    tpl = docs["wpmz/template.kml"].find(f"{KML}Document/{KML}Folder")
    assert tpl.find(f"{WPML}templateType").text == "waypoint"
    assert summary["gimbal_pitch_deg"] == -20.0
    with pytest.raises(MocppError, match="relative"):
        build_mission(plan_doc(run), "kmz", MissionOptions(origin=ORIGIN, altitude_mode="amsl"))


def test_csv_snapshot_poses_are_the_coverage_models(sphere):
    run = make_run(sphere, [ring(5, closed=False)])
    settings = ModelSettings.from_dict({k: v for k, v in run["settings"].items() if k != "cameras"})
    _, data, summary = build_mission(plan_doc(run), "csv", MissionOptions())
    wps, snaps = read_csv(data)
    assert wps[0]["lat"] == "" and len(wps) == 5  # no origin: local columns only
    pts = plan_points(run)
    want: dict[str, list] = {}
    for a, b in zip(pts[:-1], pts[1:]):
        for views in edge_views(a, b, settings.cameras(), sphere.centre, settings.snapshot_spacing):
            want.setdefault(views.camera.name, []).extend(np.hstack([views.eyes, views.forward]))
    got: dict[str, list] = {}
    for r in snaps:
        yaw, pitch = math.radians(float(r["yaw_deg"])), math.radians(float(r["pitch_deg"]))
        fwd = [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)]
        got.setdefault(r["camera"], []).append([float(r[k]) for k in "xyz"] + fwd)
    assert set(got) == set(want) == {"horizontal", "down"}
    for cam in want:  # the same poses, one for one (eye within 0.1 mm, view direction within 1e-3)
        g, w = np.array(got[cam]), np.array(want[cam])
        dist, idx = cKDTree(w).query(g)
        assert len(g) == len(w) and sorted(idx) == list(range(len(w))) and dist.max() < 1e-3
    n_want = sum(len(v) for v in want.values())
    assert summary["photos"] == len(snaps) == n_want


def test_route_start_direction_and_stats(sphere):
    run = make_run(sphere, [ring(8), ring(5, closed=False)])
    loop = plan_points(run, 0)
    _, _, s = build_mission(plan_doc(run, 0), "csv", MissionOptions(start_waypoint=3, reverse=True))
    assert s["plan_order"] == [3, 2, 1, 0, 7, 6, 5, 4, 3] and s["closed"]
    assert s["first"]["x"] == pytest.approx(loop[3][0]) and s["last"]["y"] == pytest.approx(loop[3][1])
    lengths = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    turns = 7 * 45.0  # a regular octagon turns 45 degrees at each inner waypoint
    _, _, s = build_mission(plan_doc(run, 0), "csv", MissionOptions(speed=2.0, yaw_rate=15.0))
    assert s["distance_m"] == pytest.approx(lengths.sum(), abs=1e-3)
    assert s["time_s"] == pytest.approx(lengths.sum() / 2.0 + turns / 15.0, abs=0.1)
    # an open path: start at 0 or (reversed) at its end, nowhere else
    _, _, s = build_mission(plan_doc(run, 1), "csv", MissionOptions(start_waypoint=4))
    assert s["plan_order"] == [4, 3, 2, 1, 0]
    with pytest.raises(MocppError, match="open path"):
        build_mission(plan_doc(run, 1), "csv", MissionOptions(start_waypoint=2))


def test_return_leg_is_checked_against_the_structure(sphere):
    half = np.array([[R, 0.0, 0.0], [0.0, R, 0.0], [-R, 0.0, 0.0]])  # back to start: through the sphere
    quarter = np.array([[R, 0.0, 0.0], [R + 4, R, 0.0], [R + 8, 0.0, 0.0]])  # back to start: clear
    run = make_run(sphere, [half, quarter])
    with pytest.raises(MocppError, match="return leg passes closer than 1.5 m"):
        build_mission(plan_doc(run, 0), "qgc", MissionOptions(ORIGIN, return_to_start=True, structure=sphere))
    opts = MissionOptions(ORIGIN, return_to_start=True, structure=sphere, allow_collisions=True)
    _, data, s = build_mission(plan_doc(run, 0), "qgc", opts)
    assert s["return_leg"] and any("return leg" in w for w in s["warnings"])
    items = json.loads(data)["mission"]["items"]
    assert [it["command"] for it in items][-2:] == [206, 16]  # camera off, then the transit leg
    _, _, s = build_mission(
        plan_doc(run, 1), "qgc", MissionOptions(ORIGIN, return_to_start=True, structure=sphere)
    )
    assert (
        s["waypoints"] == 4
        and s["distance_m"] == pytest.approx(2 * math.hypot(4, R) + 8, abs=1e-3)
        and not s["warnings"]
    )
    per_edge = math.ceil(math.hypot(4, R) / 2.0) + 1  # snapshots every 2 m, both ends
    assert s["photos"] == s["cameras"] * 2 * per_edge  # the transit leg takes none
    with pytest.raises(MocppError, match="not at hand"):
        build_mission(plan_doc(run, 1), "qgc", MissionOptions(ORIGIN, return_to_start=True))


def test_depth_mode_for_an_auv(sphere):
    pts = ring(6, z=-5.0)
    pts[2, 2] = 12.0  # one waypoint 2 m above the surface (origin -10 m)
    run = make_run(sphere, [pts])
    opts = MissionOptions(origin=(ORIGIN[0], ORIGIN[1], -10.0), altitude_mode="depth")
    _, data, s = build_mission(plan_doc(run), "qgc", opts)
    m = json.loads(data)["mission"]
    assert m["vehicleType"] == 12 and m["firmwareType"] == 3 and m["plannedHomePosition"][2] == 0
    nav = [it for it in m["items"] if it["command"] == 16]
    assert [it["Altitude"] for it in nav] == pytest.approx(pts[:, 2] - 10.0, abs=0.01)
    assert any(it["command"] == 115 for it in m["items"])  # ArduSub turns with CONDITION_YAW
    assert s["warnings"] == ["1 waypoint(s) above the water surface (depth mode): mission waypoint(s) 2"]


def write_run(tmp_path, run: dict):
    path = tmp_path / "run.json"
    path.write_text(json.dumps(run))
    return path


def test_cli_refuses_collisions_and_bad_requests_in_one_line(sphere, tmp_path, capsys):
    run = make_run(sphere, [ring(6), ring(6)], collisions=[0, 2])
    path = write_run(tmp_path, run)
    out = tmp_path / "m.plan"
    base = ["export", str(path), "--format", "qgc", "--origin", "47.39,8.54,488", "--out", str(out)]
    capsys.readouterr()
    assert main([*base[:2], "--plan-id", "1", *base[2:]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 colliding edge(s)" in err[0] and err[0].startswith("mocpp: error:")
    assert not out.exists()
    assert main([*base[:2], "--plan-id", "1", *base[2:], "--allow-collisions"]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith("mocpp: warning: the plan has 2 colliding edge(s)")
    assert cap.out.startswith("mission qgc: 7 waypoints, closed loop") and str(out) in cap.out
    assert json.loads(out.read_text())["fileType"] == "Plan"
    bad = [
        ["--format", "qgc"],  # no origin
        ["--format", "kmz", "--origin", "47,8,0"],  # kmz without --out
        ["--format", "qgc", "--origin", "47,8"],
        ["--format", "qgc", "--origin", "95,8,0"],
        ["--reverse"],  # a route option with the json plan file
        ["--format", "csv", "--speed", "0"],
        ["--format", "csv", "--start-waypoint", "9"],
    ]
    for extra in bad:
        assert main(["export", str(path), "--plan-id", "0", *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("mocpp: error:"), (extra, err)


def test_cli_json_default_is_still_the_plan_file(sphere, tmp_path, capsys):
    run = make_run(sphere, [ring(6)])
    path = write_run(tmp_path, run)
    out = tmp_path / "plan.json"
    assert main(["export", str(path), "--plan-id", "0", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(json.dumps(plan_file(run, run["plans"][0], "hand")))
    capsys.readouterr()
    assert main(["export", str(path), "--plan-id", "0", "--format", "wpl", "--origin", "47.39,8.54,488"]) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("QGC WPL 110\n") and cap.err.startswith("mission wpl: 7 waypoints")


def test_a_real_run_exports_to_every_format(tmp_path, capsys):
    """A circling run on the sphere (64 px) through the CLI: read_run_file, plan_file, every writer."""
    run_path = tmp_path / "run.json"
    argv = ["plan", "--structure", "sphere", "--planner", "circling", "--resolution", "64", "--quiet"]
    assert main([*argv, "--out", str(run_path)]) == 0
    run = json.loads(run_path.read_text())
    k = min((p for p in run["plans"] if p["collisions"] == 0), key=lambda p: p["energy"])["id"]
    want = np.asarray(next(p for p in run["plans"] if p["id"] == k)["waypoints"])
    for fmt in ("qgc", "wpl", "kmz", "csv"):
        out = tmp_path / f"m.{fmt}"
        cmd = ["export", str(run_path), "--plan-id", str(k), "--format", fmt, "--out", str(out)]
        assert main([*cmd, "--origin", ",".join(map(str, ORIGIN)), "--bearing", "217"]) == 0, fmt
    geo, _, _ = read_qgc((tmp_path / "m.qgc").read_bytes())
    assert np.abs(to_mesh(*geo.T, 217.0) - want).max() < 0.01
    geo, _, _ = read_wpl(tmp_path / "m.wpl")
    assert np.abs(to_mesh(*geo.T, 217.0) - want).max() < 0.01
    geo, _, _ = read_kmz((tmp_path / "m.kmz").read_bytes())
    assert np.abs(to_mesh(*geo.T, 217.0) - want).max() < 0.01
    assert "mission csv:" in capsys.readouterr().out
