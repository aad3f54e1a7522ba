"""Workbench features driven through a real server (viser, real coverage engine, real files), without a
browser: mission export from the shown plan with the georeference kept per session (issue 15),
"Refine this plan" in the background (issue 17), the engine line (issue 22), compare/sessions
wording and stable run colours (issue 16)."""

from __future__ import annotations

import json
import time

import pytest
from conftest import start_workbench, wait

from mocpp_app.app.mission_panel import FORMAT_LABELS, load_kept, mission_path
from mocpp_app.app.server import Workbench
from mocpp_app.errors import MocppError
from mocpp_app.settings import ModelSettings

SMALL = ModelSettings(resolution=64)
ORIGIN = "63.4305, 10.3951, 5"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    wb = start_workbench(tmp_path_factory.mktemp("sessions"), chart_interval=0.2)
    yield wb
    wb.stop()


def _run(wb: Workbench, planner: str, params: dict):
    entry = wb.state.start_run(planner, params, seed=0)
    wait(lambda: not entry.active, timeout=120)
    assert entry.status == "finished", entry.error
    return entry


def _show(wb: Workbench, key: str, plan_id: int):
    wb._submit_select(lambda: wb.state.select(key, plan_id))

    def shown() -> bool:
        sel = wb.state.selection
        return sel is not None and sel.plan_id == plan_id and wb._shown == (key, sel.uid)

    wait(shown)
    return wb.state.selection


@pytest.fixture(scope="module")
def circling(bench):
    return _run(bench, "circling", {})


def test_mission_from_the_shown_plan_and_origin_kept_with_the_session(bench, circling):
    plans = [p for p in circling.front_plans() if p["collisions"] == 0]
    sel = _show(bench, circling.key, plans[0]["id"])
    panel = bench.mission
    assert not panel.button.disabled
    panel.format_dd.value = FORMAT_LABELS["qgc"]
    panel.origin_in.value = ""
    with pytest.raises(MocppError, match="origin"):
        panel.build(bench._shown)  # qgc needs a georeference: one line, nothing built
    panel.origin_in.value = ORIGIN
    panel.bearing_in.value = 217.0
    name, data, summary = panel.build(bench._shown)
    doc = json.loads(data)
    assert doc["fileType"] == "Plan" and name.endswith(".plan") and circling.key in name
    nav = [it for it in doc["mission"]["items"] if it["command"] == 16]
    assert len(nav) == len(sel.plan["waypoints"])
    assert summary["line"].startswith("mission qgc:") and summary["waypoints"] == len(nav)
    panel.say(summary)
    assert "mission qgc" in panel.summary_md.content

    panel.direction_dd.value = "reversed"
    panel.format_dd.value = FORMAT_LABELS["csv"]
    _, csv_bytes, s2 = panel.build(bench._shown)
    assert csv_bytes.decode().splitlines()[0].startswith("kind,")
    assert s2["plan_order"] != summary["plan_order"]
    panel.direction_dd.value = "as planned"

    panel.save(circling.key)  # what Download mission (and any edit of the origin) does
    assert mission_path(bench.state.sessions, circling.key).is_file()
    kept = load_kept(bench.state.sessions, circling.key)
    assert kept["origin"] == ORIGIN and kept["bearing"] == 217.0
    panel.origin_in.value, panel.bearing_in.value = "", 90.0  # another run shown meanwhile ...
    panel.on_selection(None)
    panel.on_selection(circling.key)  # ... and this run's plan again: its georeference comes back
    assert panel.origin_in.value == ORIGIN and panel.bearing_in.value == 217.0


def test_a_colliding_plan_is_refused_in_one_line(bench, circling):
    colliding = [p for p in circling.plans() if p["collisions"] > 0]
    if not colliding:
        pytest.skip("no colliding circling plan on this grid")
    _show(bench, circling.key, colliding[0]["id"])
    bench.mission.origin_in.value = ORIGIN
    bench.mission.format_dd.value = FORMAT_LABELS["wpl"]
    with pytest.raises(MocppError, match="colliding"):
        bench.mission.build(bench._shown)


def test_refine_adds_a_better_plan_to_the_run_and_selects_it(bench, circling):
    source = max(circling.front_plans(), key=lambda p: p["energy"])  # the most complete sweep
    _show(bench, circling.key, source["id"])
    n_before = len(circling.plans())
    bench.refine_secs.value = 8.0
    bench._on_refine(type("E", (), {"client": None})())
    wait(lambda: bench.state.refining is not None, timeout=10)
    job = bench.state.refining
    wait(lambda: job.status != "refining", timeout=60)
    assert job.status == "done", job.error
    sel = lambda: bench.state.selection  # noqa: E731
    wait(lambda: sel().plan_id == job.plan_id and bench._shown[1] == sel().uid)
    plans = circling.plans()
    assert len(plans) == n_before + 1
    new = next(p for p in plans if p["id"] == job.plan_id)
    assert new["refined_from"] == source["id"]
    assert new["energy"] <= source["energy"] + 1e-9
    assert new["coverage_score"] <= source["coverage_score"] + 1e-6
    on_disk = bench.state.sessions.load(circling.key)  # the session file holds it, validated
    assert any(p.get("refined_from") == source["id"] for p in on_disk["plans"])
    time.sleep(0.5)
    assert "refined" in bench.refine_md.content and f"plan {job.plan_id}" in bench.refine_md.content


def test_engine_line_is_shown(bench):
    wait(lambda: bench.engine_line != "", timeout=30)
    assert "engine" in bench.engine_line and "engine" in bench.about_md.content


def test_sessions_table_and_stable_colours(bench, circling):
    """Issue 16: the sessions list says structure, planner, status, date, front size and hypervolume;
    a run's colour comes from its id, so a new server shows it in the same colour."""
    bench._refresh_sessions()
    text = bench.sessions_md.content
    row = next(line for line in text.splitlines() if circling.key[-6:] in line)
    front = sum(1 for p in bench.state.sessions.load(circling.key)["plans"] if p["nondominated"])
    assert "sphere" in row and "circling sweeps" in row and "done" in row and f"| {front} |" in row
    assert circling.key[:4] in row  # the date
    from mocpp_app.app.state import WorkbenchState

    other = WorkbenchState(bench.state.sessions, SMALL)
    try:
        assert other.reopen(circling.key).colour == circling.colour
    finally:
        other.close()


def test_progress_words():
    from mocpp_app.app.server import progress_words

    assert progress_words("cancelled", 52.5, 0.525, 10.0, 210, {"generations": 400}) == (
        "cancelled at generation 210 of 400"
    )
    assert progress_words("running", 25.0, 0.25, 10.0, 100, {"generations": 400}) == (
        "running: 25 % · about 30 s left"
    )
