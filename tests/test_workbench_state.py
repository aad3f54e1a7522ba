"""The workbench's server-side state without a browser: grid builds, runs in worker threads, Stop,
selection and stepping, export, sessions, comparison, and the controls generated from declarations."""

from __future__ import annotations

import dataclasses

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
