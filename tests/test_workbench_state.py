"""The workbench's server-side state without a browser: grid builds, runs in worker threads, Stop,
selection and stepping, export, sessions, comparison, and the controls generated from declarations."""

from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np
import pytest
from conftest import free_port, wait

from mocpp_app.app.charts import front_figure
from mocpp_app.app.state import WorkbenchState
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import load_structure
from mocpp_app.planners import load_planners
from mocpp_app.runs import SessionStore
from mocpp_app.settings import ModelSettings

SMALL = ModelSettings(resolution=64)
NSGA = {"generations": 6, "pop_size": 12}


@pytest.fixture()
def state(tmp_path):
    st = WorkbenchState(SessionStore(tmp_path / "sessions"), SMALL)
    token = st.set_structure(load_structure("sphere"))
    st.build_grid(token)
    yield st
    st.close()


def needs(name: str) -> None:
    if name not in load_planners():
        pytest.skip(f"planner {name} not available")


def test_grid_builds_and_a_newer_request_wins(state):
    assert state.problem is not None and state.grid_status == "ready"
    assert state.problem.grid.count > 100
    old = state.set_settings(SMALL.replace(volume_scaling=500.0))
    new = state.set_settings(SMALL.replace(volume_scaling=300.0))
    state.build_grid(old)  # superseded: must not install
    assert state.problem is None
    state.build_grid(new)
    assert state.problem is not None and state.problem.settings.volume_scaling == 300.0


def test_run_streams_progress_writes_session_and_selects(state):
    needs("nsga2")
    entry = state.start_run("nsga2", NSGA, seed=1)
    assert entry.active
    wait(lambda: not entry.active)
    assert entry.status == "finished", entry.error
    assert entry.updates >= 2
    run = state.sessions.load(entry.key)
    assert run["format"] == "mocpp-run/1" and run["plans"]
    front = entry.front_plans()
    assert front and [p["energy"] for p in front] == sorted(p["energy"] for p in front)

    sel = state.select(entry.key, front[0]["id"])
    state.evaluate_selection(sel)
    assert sel.covered is not None and sel.covered.dtype == bool
    assert sel.evaluation["coverage_score"] == pytest.approx(front[0]["coverage_score"], abs=1e-6)
    assert sel.evaluation["energy"] == pytest.approx(front[0]["energy"], abs=1e-3)  # positions rounded

    nxt = state.step(1)
    if len(front) > 1:
        assert nxt.plan_id == front[1]["id"]
    last = state.select_index(10**6)
    assert last.plan_id == front[-1]["id"]
    assert state.step(1).plan_id == front[-1]["id"]  # stays at the end

    name, doc = state.export_plan()
    assert doc["format"] == "mocpp-plan/1" and name.endswith(".json")
    pts = np.array([[w["x"], w["y"], w["z"]] for w in doc["waypoints"]])
    ev = state.problem.evaluate(pts)
    assert doc["coverage_score"] == pytest.approx(ev.coverage_score, abs=1e-6)
    assert doc["energy"] == pytest.approx(ev.energy, abs=1e-6)
    run_name, run_doc = state.export_run()
    assert run_doc["format"] == "mocpp-run/1" and run_name == f"{entry.key}.json"


def test_stop_cancels_and_keeps_what_was_found(state):
    needs("nsga2")
    entry = state.start_run("nsga2", {"generations": 100000, "pop_size": 12}, seed=2)
    wait(lambda: entry.updates >= 2)
    assert state.stop_runs() == 1
    wait(lambda: not entry.active)
    assert entry.status == "cancelled"
    assert entry.plans()
    assert state.sessions.load(entry.key)["cancelled"] is True


def test_live_front_selection_while_running(state):
    needs("nsga2")
    entry = state.start_run("nsga2", {"generations": 100000, "pop_size": 12}, seed=3)
    try:
        wait(lambda: entry.updates >= 2 and len(entry.live) > 0)
        c, e = entry.live[0].objectives
        sel = state.select_objectives(entry.key, (c, e))
        assert sel.live and sel.plan["coverage_score"] == pytest.approx(c, abs=1e-6)
        assert state.step(1) is not None
        _, doc = state.export_plan()  # a plan of a running run exports too
        assert doc["format"] == "mocpp-plan/1"
    finally:
        state.stop_runs()
        wait(lambda: not entry.active)


def test_sessions_reopen_in_a_new_server_and_compare(state, tmp_path):
    needs("nsga2")
    needs("circling")
    a = state.start_run("nsga2", NSGA, seed=4)
    b = state.start_run("circling", {}, seed=0)
    wait(lambda: not a.active and not b.active, timeout=120)
    rows, ref = state.comparison_rows()
    assert {r["key"] for r in rows} == {a.key, b.key}
    assert all(r["hypervolume"] > 0 for r in rows)

    other = WorkbenchState(SessionStore(tmp_path / "sessions"), SMALL)
    try:
        other.set_structure(load_structure("sphere"), SMALL)
        assert set(other.sessions.list()) == {a.key, b.key}
        entry = other.reopen(a.key)
        assert entry.status == "reopened" and len(entry.plans()) == len(a.plans())
        assert other.reopen(a.key) is entry
        np.testing.assert_allclose(np.sort(entry.front, axis=0), np.sort(a.front, axis=0))
        sel = other.select(a.key, entry.front_plans()[0]["id"])
        other.evaluate_selection(sel)  # inspected with the run's own settings
        assert sel.evaluation["energy"] == pytest.approx(sel.plan["energy"], abs=1e-3)
        fig, keys = front_figure(other)
        assert keys == [a.key]
        custom = fig.data[1].customdata
        uids = {entry.uid_of(p) for p in entry.front_plans()}
        assert all(c[0] == a.key and c[1] in uids for c in custom)
    finally:
        other.close()
    with pytest.raises(MocppError):
        state.sessions.load("../etc")


def test_bad_planner_params_are_one_line_errors(state):
    needs("nsga2")
    with pytest.raises(MocppError):
        state.start_run("nsga2", {"pop_size": -3}, seed=0)
    with pytest.raises(MocppError):
        state.start_run("no-such-planner", {}, seed=0)


def test_controls_come_from_declarations():
    import viser

    from mocpp_app.app.controls import PlannerControls, SettingsControls

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        settings = SettingsControls(server.gui, ModelSettings(), lambda _e: None)
        assert set(settings.handles) == {f.name for f in dataclasses.fields(ModelSettings)}
        assert ModelSettings(**settings.values()) == ModelSettings()
        planners = load_planners()
        controls = PlannerControls(server.gui, planners)
        for name, cls in planners.items():
            assert set(controls.handles[name]) == {p.name for p in cls.params}
            assert cls.resolve_params(controls.values(name)) == cls.resolve_params({})
    finally:
        server.stop()


def test_click_bridge_payloads_are_parsed():
    import viser

    from mocpp_app.app.plotly_click import PREFIX, PlotlyClickBridge

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    clicks, keys = [], []
    try:
        bridge = PlotlyClickBridge(server, clicks.append, keys.append)
        bridge.field.value = PREFIX + '1.1:{"c": 1, "p": 2, "d": [0, 5, 0.1, 20.0]}'
        bridge.field.value = PREFIX + '1.2:{"k": -1}'
        bridge.field.value = PREFIX + "1.3:not json"
        assert clicks == [{"c": 1, "p": 2, "d": [0, 5, 0.1, 20.0]}]
        assert keys == [-1]
    finally:
        server.stop()


def test_the_same_file_read_in_other_units_is_another_structure(tmp_path):
    """Runs on a file read in millimetres are not compared with runs on it read in centimetres."""
    import trimesh

    from mocpp_app.geometry.structure import structure_from_bytes

    box = trimesh.creation.box((4000, 4000, 4000))
    box.apply_translation((0, 0, 2000))
    data = box.export(file_type="stl")
    st = WorkbenchState(SessionStore(tmp_path / "sessions"), ModelSettings(resolution=32))
    try:
        keys = {}
        for units in ("mm", "cm"):
            st.build_grid(st.set_structure(structure_from_bytes(data, "box.stl", units=units)))
            entry = st.start_run("circling", {}, 0)
            wait(lambda e=entry: not e.active, timeout=120)
            keys[units] = entry.key
            assert [e.key for e in st.comparable()] == [entry.key]  # only the run on this reading
        reopened = WorkbenchState(SessionStore(tmp_path / "sessions"), ModelSettings(resolution=32))
        try:
            a, b = (reopened.reopen(keys[u]) for u in ("mm", "cm"))
            assert a.structure_sha == b.structure_sha and a.structure_key != b.structure_key
        finally:
            reopened.close()
    finally:
        st.close()


# -- bounds, proxy, worker restarts, uploads (issue 14 leftovers, issue 19 in the workbench) ----------
def test_problem_cache_is_bounded_lru_and_keeps_what_is_in_use(tmp_path):
    """At most max_problems problems stay cached; the least recently used one that nothing shows or
    runs on is closed (its coverage service refuses work), the shown one is never evicted."""
    st = WorkbenchState(SessionStore(tmp_path / "sessions"), SMALL, max_problems=2)
    sphere = load_structure("sphere")
    try:
        st.build_grid(st.set_structure(sphere))
        shown = st.problem
        probs = [st.problem_for(sphere, SMALL.replace(volume_scaling=v)) for v in (300.0, 400.0, 500.0)]
        assert st.cached_problems() == 2
        assert shown in st._problems.values() and probs[-1] in st._problems.values()
        assert probs[0] not in st._problems.values() and probs[1] not in st._problems.values()
        assert probs[0].visibility._closes > 0 and probs[1].visibility._closes > 0
        assert shown.visibility._closes == 0 and probs[-1].visibility._closes == 0
        # a hit is "recently used": asking for the 500 one again, then a new one, evicts the other
        again = st.problem_for(sphere, SMALL.replace(volume_scaling=500.0))
        assert again is probs[-1]
        st.problem_for(sphere, SMALL.replace(volume_scaling=600.0))
        assert st.cached_problems() == 2 and probs[-1] not in st._problems.values()
        assert shown in st._problems.values()  # in use: kept whatever its age
        # the shown problem still works after all this
        assert st.problem.evaluate(st.problem.grid.points[:3]).energy > 0
    finally:
        st.close()


def test_a_run_on_a_big_mesh_plans_on_the_proxy_and_is_rescored_on_the_full_mesh(tmp_path):
    """Above the budget (here --decimate 300 on the 960-triangle sphere) a workbench run plans on
    the proxy, says so, and its run file has full-mesh scores, as `mocpp plan` does."""
    from mocpp_app.app.run_panel import proxy_outcome

    st = WorkbenchState(SessionStore(tmp_path / "sessions"), SMALL, decimate=300)
    try:
        st.build_grid(st.set_structure(load_structure("sphere")))
        entry = st.start_run("circling", {}, 0)
        wait(lambda: not entry.active, timeout=120)
        assert entry.status == "finished", entry.error
        assert "proxy of" in entry.proxy and "of 960 triangles" in entry.proxy
        report = entry.run["extra"]["proxy"]
        assert report["full_triangles"] == 960 and report["proxy_triangles"] <= 300
        assert "worst coverage-score difference" in proxy_outcome(entry.run["extra"])
        plan = entry.front_plans()[0]
        full = st.problem.evaluate(np.asarray(plan["waypoints"], float))
        assert full.coverage_score == pytest.approx(plan["coverage_score"], abs=1e-6)
        # the proxy is made once per mesh: a second run reuses it
        assert len(st._proxies) == 1
    finally:
        st.close()
    small = WorkbenchState(SessionStore(tmp_path / "s2"), SMALL)  # default budget: the sphere is small
    try:
        small.build_grid(small.set_structure(load_structure("sphere")))
        entry = small.start_run("circling", {}, 0)
        wait(lambda: not entry.active, timeout=120)
        assert entry.proxy == "" and "proxy" not in entry.run.get("extra", {})
    finally:
        small.close()


def test_coverage_worker_restarts_reach_the_run_status(tmp_path):
    """A coverage worker killed mid-run is replaced (the run finishes) and the reason reaches the
    run's entry and its status words."""
    import psutil

    from mocpp_app.app.run_panel import restart_words

    needs("nsga2")
    st = WorkbenchState(SessionStore(tmp_path / "sessions"), SMALL, workers=2)
    me = psutil.Process()
    try:
        st.build_grid(st.set_structure(load_structure("sphere")))
        wait(lambda: (st.reachable or {}).get("status") in ("ready", "failed"), timeout=180)
        time.sleep(0.5)  # the reachable pool's workers are gone
        before = {p.pid for p in me.children(recursive=True)}
        entry = st.start_run("nsga2", {"generations": 400, "pop_size": 12, "seeded": False}, seed=3)

        def new_workers():
            out = []
            for p in me.children(recursive=True):
                with contextlib.suppress(psutil.NoSuchProcess):
                    if p.pid not in before and "spawn_main" in " ".join(p.cmdline()) and p.num_threads() >= 2:
                        out.append(p)
            return out

        wait(lambda: len(new_workers()) >= 2 and entry.generation >= 2, timeout=120)
        victim = new_workers()[0]
        victim.kill()
        wait(lambda: entry.restarts or not entry.active, timeout=120)
        st.stop_run(entry.key)
        wait(lambda: not entry.active, timeout=120)
        assert entry.restarts, "the restart was not recorded"
        assert str(victim.pid) in entry.restarts[0]
        words = restart_words(entry.restarts)
        assert words.startswith("⚠ coverage workers restarted once") and str(victim.pid) in words
        assert entry.status == "cancelled" and entry.front_plans()
    finally:
        st.close()


def _ascii_ball(subdivisions: int) -> bytes:
    import trimesh

    text = trimesh.creation.icosphere(subdivisions, radius=3.0).export(file_type="stl_ascii")
    return text.encode() if isinstance(text, str) else text


def test_big_uploads_are_parsed_in_a_child_process(tmp_path):
    """An upload over INPROCESS_MAX_BYTES is read by a child process: the same Structure as reading
    it here, the server's memory does not take the parse's garbage, a broken file is one line."""
    import psutil

    from mocpp_app.app.mesh_parse import INPROCESS_MAX_BYTES, parse_mesh_bytes, read_mesh_bytes
    from mocpp_app.app.meshstore import MeshStore
    from mocpp_app.geometry.structure import structure_from_bytes

    data = _ascii_ball(5)  # 20480 triangles, about 5 MB of text
    assert len(data) > INPROCESS_MAX_BYTES
    rss = psutil.Process().memory_info().rss
    got = read_mesh_bytes(data, "ball.stl", name="ball", source="upload:ball.stl", units="cm")
    grown = psutil.Process().memory_info().rss - rss
    want = structure_from_bytes(data, "ball.stl", name="ball", source="upload:ball.stl", units="cm")
    assert got.sha256 == want.sha256 and got.geometry_key == want.geometry_key
    assert np.array_equal(got.vertices, want.vertices) and np.array_equal(got.faces, want.faces)
    assert got.closed_outward and got.units == "cm" and got.notes == want.notes
    assert grown < 40 * 2**20, f"the server grew {grown / 2**20:.0f} MB reading a {len(data) >> 20} MB upload"
    # a kept upload re-read on reopen goes the same way
    store = MeshStore(tmp_path / "sessions")
    sha = store.keep(data, "ball.stl", "ball")
    assert store.load(sha, units="cm").geometry_key == want.geometry_key
    # broken files: one line each, from the child
    broken = data[: len(data) // 2].replace(b"vertex", b"vertex nan", 50)
    for bad, name in ((broken + b"x" * INPROCESS_MAX_BYTES, "half.stl"), (b"\0" * (2 << 20), "zeros.ply")):
        with pytest.raises(MocppError) as err:
            parse_mesh_bytes(bad, name)
        message = str(err.value)
        assert "\n" not in message and message.startswith(name) and "Traceback" not in message
