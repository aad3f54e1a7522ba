"""`mocpp plan` and `mocpp export` end to end on the small sphere (64 px, raster, one worker)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import mocpp_app
from mocpp_app.cli import build_parser, main
from mocpp_app.geometry.structure import load_structure
from mocpp_app.planners import load_planners
from mocpp_app.problem import InspectionProblem
from mocpp_app.runs import PLAN_FORMAT, RUN_FORMAT
from mocpp_app.settings import ModelSettings

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--resolution", "64", "--engine", "raster", "--workers", "1", "--quiet"]


def test_plan_writes_a_run_file_whose_scores_equal_evaluate(tmp_path, capsys):
    out = tmp_path / "run.json"
    argv = ["plan", "--structure", "sphere", "--planner", "nsga2", "--generations", "4"]
    rc = main([*argv, "--pop-size", "12", "--seed", "3", "--out", str(out), *SMALL])
    assert rc == 0
    summary = capsys.readouterr().out.strip().splitlines()
    assert len(summary) == 1 and "nsga2" in summary[0] and "hypervolume" in summary[0]
    run = json.loads(out.read_text())
    assert run["format"] == RUN_FORMAT and run["planner"]["name"] == "nsga2"
    assert run["planner"]["params"]["pop_size"] == 12 and run["planner"]["seed"] == 3
    assert run["settings"]["resolution"] == 64 and run["history"][-1]["generation"] == 4
    assert run["evaluations"] == run["history"][-1]["evaluations"] > 0
    assert run["reference_point"][0] == pytest.approx(1.01) and run["hypervolume"] > 0
    assert any(p["nondominated"] for p in run["plans"])
    # the code that made it: the version, and in a git checkout the commit HEAD names
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    assert run["software"]["mocpp"] == mocpp_app.__version__
    if head.returncode == 0:
        assert run["software"]["commit"].split("+")[0] == head.stdout.strip()
    problem = InspectionProblem(load_structure("sphere"), ModelSettings(resolution=64), engine="raster")
    try:
        refined = {r["plan"] for r in run["extra"].get("refined", [])}
        trimmed = {r["plan"]: r for r in run["extra"].get("trimmed", {}).get("plans", [])}
        for p in run["plans"]:
            by_pos = problem.evaluate(p["waypoints"])  # positions written exactly: the same scores
            assert by_pos.energy == pytest.approx(p["energy"], abs=1e-6)
            assert by_pos.coverage_score == pytest.approx(p["coverage_score"], abs=1e-6)
            if p["id"] in trimmed:  # a prefix or suffix of another plan of the run
                lo, hi = trimmed[p["id"]]["waypoints"]
                src = run["plans"][trimmed[p["id"]]["trimmed_from"]]["waypoints"]
                assert p["waypoints"] == src[lo:hi] and (lo == 0 or hi == len(src))
            if p["waypoint_ids"] is None:  # a refined plan leaves the lattice: positions only
                assert (
                    p["id"] in refined
                    or run["plans"][trimmed[p["id"]]["trimmed_from"]]["waypoint_ids"] is None
                )
                continue
            by_ids = problem.evaluate(p["waypoint_ids"])
            assert by_ids.coverage_score == pytest.approx(p["coverage_score"], abs=1e-6)
            assert by_ids.energy == pytest.approx(p["energy"], abs=1e-5)
            assert len(p["yaw_deg"]) == len(p["waypoints"]) - 1
    finally:
        problem.close()

    plan_out = tmp_path / "plan.json"
    assert main(["export", str(out), "--plan-id", "0", "--out", str(plan_out)]) == 0
    plan = json.loads(plan_out.read_text())
    assert plan["format"] == PLAN_FORMAT and plan["planner"] == "nsga2"
    assert len(plan["edges"]) == len(plan["waypoints"]) - 1
    assert plan["energy"] == run["plans"][0]["energy"]
    assert main(["export", str(out), "--plan-id", "9999"]) == 2


def test_plan_moead_and_circling_and_sessions(tmp_path):
    sessions = tmp_path / "sessions"
    out = tmp_path / "m.json"
    argv = ["plan", "--structure", "sphere", "--planner", "moead", "--evaluations", "50"]
    assert (
        main(
            [*argv, "--pop-size", "12", "--no-seeded", "--out", str(out), "--sessions", str(sessions), *SMALL]
        )
        == 0
    )
    run = json.loads(out.read_text())
    assert run["evaluations"] == 50 and run["planner"]["params"]["seeded"] is False
    (session_file,) = sessions.glob("*/run.json")
    assert json.loads(session_file.read_text()) == run
    out = tmp_path / "c.json"
    assert main(["plan", "--structure", "sphere", "--planner", "circling", "--out", str(out), *SMALL]) == 0
    circ = json.loads(out.read_text())
    assert len(circ["plans"]) >= 5 and circ["plans"][0]["coverage_score"] < 0.05


def test_every_declared_param_of_every_planner_is_an_option():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["plan"]
    dests = {a.dest for a in sub._actions}
    planners = load_planners()
    assert {"nsga2", "moead", "circling"} <= set(planners)
    for cls in planners.values():
        for p in cls.params:
            assert f"param_{p.name}" in dests, (cls.name, p.name)
    args = sub.parse_args(["--structure", "sphere", "--planner", "nsga2", "--no-seeded"])
    assert args.param_seeded is False


@pytest.mark.parametrize(
    "extra",
    [
        ["--structure", "nosuch", "--planner", "nsga2"],
        ["--structure", "sphere", "--planner", "nsga2", "--pop-size", "abc"],
        ["--structure", "sphere", "--planner", "nsga2", "--pop-size", "10"],  # not a multiple of 4
        ["--structure", "sphere", "--planner", "nsga2", "--generations", "-3"],
        ["--structure", "sphere", "--planner", "nsga2", "--p-mutation", "2"],
        ["--structure", "sphere", "--planner", "moead", "--mutation", "big"],  # not a declared choice
    ],
)
def test_bad_input_is_a_one_line_error_and_exit_2(extra, tmp_path, capsys):
    try:
        rc = main(["plan", *extra, "--out", str(tmp_path / "x.json"), *SMALL])
    except SystemExit as stop:  # argparse's own checks (choices) exit from parsing
        rc = stop.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("mocpp: error:")


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_still_writes_the_run_file(tmp_path):
    out, sessions = tmp_path / "run.json", tmp_path / "sessions"
    cmd = [sys.executable, "-m", "mocpp_app", "plan", "--structure", "sphere", "--planner", "nsga2"]
    cmd += ["--out", str(out), "--sessions", str(sessions), "--quiet"]
    cmd += ["--resolution", "64", "--engine", "raster", "--workers", "2"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    deadline = time.monotonic() + 120
    while not list(sessions.glob("*/run.json")):  # the run has reported its first generation
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal does: the whole process group
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "cancelled" in stdout
    run = json.loads(out.read_text())
    assert run["cancelled"] is True and run["plans"] and run["history"]


def test_plan_on_a_proxy_writes_full_mesh_scores(tmp_path, capsys):
    """--decimate plans on a coarser copy; every score in the run file is the full mesh's."""
    out = tmp_path / "run.json"
    argv = ["plan", "--structure", "ssiv", "--planner", "circling", "--decimate", "5000"]
    assert main([*argv, "--out", str(out), *SMALL]) == 0
    run = json.loads(out.read_text())
    report = run["extra"]["proxy"]
    assert 100 <= report["proxy_triangles"] <= 5000 < run["structure"]["triangles"]
    problem = InspectionProblem(load_structure("ssiv"), ModelSettings(resolution=64), engine="raster")
    try:
        plans = [p["waypoint_ids"] or p["waypoints"] for p in run["plans"]]  # ids: the exact points
        full = [problem.evaluate(plan).coverage_score for plan in plans]
    finally:
        problem.close()
    assert [p["coverage_score"] for p in run["plans"]] == pytest.approx(full, abs=1e-6)
    diffs = report["coverage_score_full_minus_proxy"]
    assert len(diffs) == len(run["plans"]) and max(map(abs, diffs)) == pytest.approx(
        report["worst_abs_difference"], abs=1e-6
    )
