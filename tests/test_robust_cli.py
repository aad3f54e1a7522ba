"""Robustness of the command line and its files (issue 14): hostile files and parameters give exit 2
and one `mocpp: error:` line; signals, closed pipes, failed writes and a second run on the same
--out never lose or interleave a run. Real subprocesses, real signals, the real sphere at 64 px."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocpp_app.cli import main
from mocpp_app.errors import MocppError
from mocpp_app.runs import (
    SessionStore,
    dumps_finite,
    read_json,
    read_run_file,
    validate_run,
    waypoints_from_json,
    write_json_atomic,
)

SMALL = ["--resolution", "64", "--engine", "raster", "--workers", "1"]
FAST_NSGA2 = ["--planner", "nsga2", "--generations", "2", "--pop-size", "8"]
LONG_NSGA2 = ["--planner", "nsga2", "--generations", "100000", "--pop-size", "8", "--max-seconds", "60"]


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("mocpp: error: "), err
    return lines[0]


def run_cli(capsys, argv: list[str]) -> tuple[int, str, str]:
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # usage errors (argparse) exit 2 the same way
        rc = exc.code
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def mocpp(*argv: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "mocpp_app", *argv], env=env, **kw)


@pytest.fixture(scope="module")
def run_file(tmp_path_factory) -> Path:
    """A real small nsga2 run file of the sphere."""
    out = tmp_path_factory.mktemp("run") / "run.json"
    assert main(["plan", "--structure", "sphere", *FAST_NSGA2, *SMALL, "--quiet", "--out", str(out)]) == 0
    return out


# -- hostile JSON files ------------------------------------------------------------------------------

HOSTILE = {
    "deep_list": "[" * 100_000,
    "deep_object": '{"waypoints": ' + "[" * 100_000,
    "huge_int": '{"waypoints": [[' + "9" * 5000 + ", 0, 0], [1, 1, 1]]}",
    "huge_float": '{"waypoints": [[1e400, 0, 0], [1, 1, 1]]}',
    "nan_literal": '{"waypoints": [[NaN, 0, 0], [1, 1, 1]]}',
    "infinity_literal": '{"waypoints": [[Infinity, 0, 0], [1, 1, 1]]}',
    "far_waypoint": '{"waypoints": [[1e300, 0, 0], [0, 0, 30]]}',
    "string_coordinate": '{"waypoints": [["1", 0, 0], [1, 1, 1]]}',
    "bool_coordinate": '{"waypoints": [[true, 0, 0], [1, 1, 1]]}',
    "one_waypoint": '{"waypoints": [[0, 0, 30]]}',
    "two_coordinates": '{"waypoints": [[0, 0], [1, 1]]}',
    "not_object": "[1, 2, 3]",
    "empty": "",
    "truncated": '{"waypoints": [[0, 0, 30], [1',
    "null": "null",
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_evaluate_refuses_hostile_json_in_one_line(tmp_path, capsys, name):
    f = tmp_path / f"{name}.json"
    f.write_text(HOSTILE[name])
    rc, out, err = run_cli(capsys, ["evaluate", "--structure", "sphere", f, *SMALL])
    assert rc == 2 and out == ""
    assert str(f) in one_error_line(err)


@pytest.mark.parametrize("kind", ["directory", "non_utf8", "missing", "device", "too_big"])
def test_read_json_refuses_bad_files(tmp_path, kind):
    f = tmp_path / "x.json"
    max_bytes = 1 << 20
    if kind == "directory":
        f.mkdir()
    elif kind == "non_utf8":
        f.write_bytes(b'{"a": "\xff\xfe"}')
    elif kind == "device":
        f = Path("/dev/zero")
    elif kind == "too_big":
        f.write_text('{"a": "' + "x" * (max_bytes + 10) + '"}')
    with pytest.raises(MocppError) as exc:
        read_json(f, "run file", max_bytes=max_bytes)
    assert str(f) in str(exc.value) and "\n" not in str(exc.value)


def _mutations():
    def set_plan(key, value):
        return lambda d: d["plans"][0].__setitem__(key, value)

    return {
        "id_string": (set_plan("id", "x"), "plans[0].id"),
        "id_null": (set_plan("id", None), "plans[0].id"),
        "id_duplicate": (lambda d: d["plans"].append(copy.deepcopy(d["plans"][0])), ".id"),
        "yaw_short": (lambda d: d["plans"][0]["yaw_deg"].pop(), "plans[0].yaw_deg"),
        "yaw_nan_string": (set_plan("yaw_deg", "nan"), "plans[0].yaw_deg"),
        "energy_string": (set_plan("energy", "12"), "plans[0].energy"),
        "coverage_above_one": (set_plan("coverage_score", 3.0), "plans[0].coverage_score"),
        "collisions_float": (set_plan("collisions", 1.5), "plans[0].collisions"),
        "waypoints_missing": (lambda d: d["plans"][0].pop("waypoints"), "plans[0].waypoints"),
        "waypoint_bad": (lambda d: d["plans"][0]["waypoints"].__setitem__(0, [0, "a", 0]), "waypoints[0]"),
        "plans_not_list": (lambda d: d.__setitem__("plans", {"0": {}}), '"plans"'),
        "plan_not_object": (lambda d: d["plans"].__setitem__(0, 7), "plans[0]"),
        "format": (lambda d: d.__setitem__("format", "mocpp-run/9"), '"format"'),
        "no_sha": (lambda d: d["structure"].pop("sha256"), "structure.sha256"),
        "structure_string": (lambda d: d.__setitem__("structure", "sphere"), '"structure"'),
        "settings_list": (lambda d: d.__setitem__("settings", []), '"settings"'),
        "planner_number": (lambda d: d.__setitem__("planner", 3), '"planner"'),
        "history_front": (lambda d: d["history"][0].__setitem__("front", [[1]]), "history[0].front"),
        "cancelled_string": (lambda d: d.__setitem__("cancelled", "no"), '"cancelled"'),
    }


@pytest.mark.parametrize("name", sorted(_mutations()))
def test_validate_run_names_the_file_and_the_field(run_file, name):
    doc = json.loads(run_file.read_text())
    mutate, field = _mutations()[name]
    mutate(doc)
    with pytest.raises(MocppError) as exc:
        validate_run(doc, "bad.json")
    msg = str(exc.value)
    assert msg.startswith("bad.json: ") and field in msg and "\n" not in msg


def test_validate_run_normalises_a_plain_planner_string_and_recomputes_yaw(run_file):
    doc = json.loads(run_file.read_text())
    good = validate_run(doc, run_file)
    assert good["planner"]["name"] == "nsga2" and all(isinstance(p["id"], int) for p in good["plans"])
    doc["planner"] = "nsga2"
    assert validate_run(doc, "x")["planner"] == {"name": "nsga2", "params": {}, "seed": None}
    doc["plans"][0]["yaw_deg"] = []
    fixed = validate_run(doc, "x", yaw_of=lambda pts: [0.0] * (len(pts) - 1))
    assert fixed["plans"][0]["yaw_deg"] == [0.0] * (len(doc["plans"][0]["waypoints"]) - 1)
    assert read_run_file(run_file)["plans"] == good["plans"]


def test_writes_refuse_non_finite_numbers(tmp_path, capsys):
    with pytest.raises(MocppError, match=r"plans\[0\]\.energy"):
        write_json_atomic(tmp_path / "x.json", {"plans": [{"energy": float("nan")}]})
    assert not (tmp_path / "x.json").exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(MocppError, match="non-finite"):
        dumps_finite({"a": float("inf")})
    with pytest.raises(MocppError):
        waypoints_from_json({"waypoints": [[0, 0, float("nan")], [1, 1, 1]]})


# -- bad parameters ----------------------------------------------------------------------------------

BAD_PLAN_OPTIONS = [
    ["--planner", "nsga2", "--p-mutation", "nan"],
    ["--planner", "nsga2", "--p-seeded", "nan"],
    ["--planner", "nsga2", "--p-crossover", "inf"],
    ["--planner", "moead", "--delta", "nan"],
    ["--planner", "sampling", "--f", "nan"],
    ["--planner", "sampling", "--f", "0.5,inf"],
    ["--planner", "sampling", "--ip-time-limit", "nan"],
    ["--planner", "sampling", "--start", "nan,0,0"],
    ["--planner", "circling", "--max-seconds", "nan"],
    ["--planner", "circling", "--max-seconds", "-1"],
    ["--planner", "circling", "--max-seconds", "inf"],
    ["--planner", "nsga2", "--generations", "inf"],
    ["--planner", "nsga2", "--generations", "-1"],
    ["--planner", "nsga2", "--pop-size", "4.5"],
    ["--planner", "nsga2", "--pop-size", "nan"],
    ["--planner", "moead", "--evaluations", "1e3"],
    ["--planner", "circling", "--workers", "0"],
    ["--planner", "circling", "--workers", "-3"],
    ["--planner", "circling", "--seed", "-1"],
    ["--planner", "circling", "--pad", "nan"],
    ["--planner", "circling", "--far", "inf"],
    ["--planner", "circling", "--resolution", "64.5"],
]


@pytest.mark.parametrize("options", BAD_PLAN_OPTIONS, ids=lambda o: " ".join(o))
def test_plan_refuses_bad_parameters_before_work(tmp_path, capsys, options):
    out = tmp_path / "run.json"
    t0 = time.monotonic()
    rc, stdout, err = run_cli(capsys, ["plan", "--structure", "sphere", *options, "--out", out, "--quiet"])
    assert rc == 2 and stdout == "" and not out.exists()
    one_error_line(err)
    assert time.monotonic() - t0 < 3.0


@pytest.mark.parametrize("planner", ["circling", "nsga2", "moead"])
def test_empty_grid_is_refused_for_every_grid_planner(tmp_path, capsys, planner):
    out = tmp_path / "run.json"
    argv = ["plan", "--structure", "sphere", "--planner", planner, "--buffer", "20", *SMALL, "--out", out]
    rc, stdout, err = run_cli(capsys, [*argv, "--quiet"])
    assert rc == 2 and not out.exists()
    assert "candidate grid is empty" in one_error_line(err) and "--buffer" in err


@pytest.mark.parametrize("command", ["experiment-runs", "experiment-workers"])
def test_experiment_refuses_bad_counts(tmp_path, capsys, command):
    bad = ["--runs", "0"] if command == "experiment-runs" else ["--workers", "-2"]
    rc, _, err = run_cli(capsys, ["experiment", "--structure", "sphere", "--out", tmp_path / "e", *bad])
    assert rc == 2
    one_error_line(err)


# -- output locations ----------------------------------------------------------------------------------


def _bad_outputs(tmp_path: Path) -> dict[str, str]:
    afile = tmp_path / "file.json"
    afile.write_text("{}")
    return {
        "directory": str(tmp_path),
        "proc": "/proc/r.json",
        "under_a_file": str(afile / "x.json"),
        "device": "/dev/full",
        "empty": "",
    }


@pytest.mark.parametrize("where", ["directory", "proc", "under_a_file", "device", "empty"])
@pytest.mark.parametrize(
    "command",
    [
        ["plan", "--structure", "sphere", *FAST_NSGA2],
        ["grid", "--structure", "sphere"],
        ["evaluate", "--structure", "sphere", "PLAN"],
    ],
    ids=["plan", "grid", "evaluate"],
)
def test_unwritable_out_is_refused_before_any_work(tmp_path, capsys, run_file, where, command):
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"waypoints": [[0, 0, 30], [5, 5, 30]]}))
    argv = [str(plan) if a == "PLAN" else a for a in command]
    t0 = time.monotonic()
    rc, stdout, err = run_cli(capsys, [*argv, *SMALL, "--quiet", "--out", _bad_outputs(tmp_path)[where]])
    assert rc == 2 and stdout == ""
    assert "--out" in one_error_line(err)
    assert time.monotonic() - t0 < 1.0  # refused before the structure is even loaded


@pytest.mark.parametrize("command", ["plan", "experiment"])
def test_sessions_or_experiment_folder_that_is_a_file_is_refused(tmp_path, capsys, command):
    afile = tmp_path / "some_file.json"
    afile.write_text("{}")
    if command == "plan":
        argv = ["plan", "--structure", "sphere", *FAST_NSGA2, "--sessions", afile]
        argv += ["--out", tmp_path / "r.json"]
    else:
        argv = ["experiment", "--structure", "sphere", "--out", afile]
    rc, _, err = run_cli(capsys, [*argv, "--quiet"])
    assert rc == 2 and "is a file, not a folder" in one_error_line(err)
    assert not (tmp_path / "r.json").exists()


def test_report_refuses_a_missing_folder(tmp_path, capsys):
    rc, _, err = run_cli(capsys, ["report", tmp_path / "nothing"])
    assert rc == 2 and "no such experiment folder" in one_error_line(err)


# -- signals, pipes, failed writes, a second run -----------------------------------------------------


def _start_long_plan(tmp_path: Path, out: Path, *extra: str, quiet: bool = False) -> subprocess.Popen:
    argv = ["plan", "--structure", "sphere", *LONG_NSGA2, *SMALL, "--out", str(out), *extra]
    proc = mocpp(*argv, *(["--quiet"] if quiet else []), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return proc


def _wait_for_file(path: Path, pattern: str | None = None, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if list(path.glob(pattern)) if pattern else path.exists():
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} {pattern or ''} never appeared")


def _wait_for_line(proc: subprocess.Popen, text: str, timeout: float = 30.0) -> str:
    """Read stderr until a line contains `text` (the run has started)."""
    end = time.monotonic() + timeout
    seen = ""
    while time.monotonic() < end:
        line = proc.stderr.readline().decode(errors="replace")
        seen += line
        if text in line:
            return seen
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"never saw {text!r}: {seen}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_signal_finishes_the_generation_and_writes_a_cancelled_run(tmp_path, sig):
    out = tmp_path / "run.json"
    proc = _start_long_plan(tmp_path, out)
    _wait_for_line(proc, "grid:")
    time.sleep(0.5)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, stderr
    assert b"Traceback" not in stderr
    run = read_run_file(out)
    assert run["cancelled"] is True and run["plans"]
    assert b"(cancelled)" in stdout


def test_second_signal_interrupts_for_real(tmp_path):
    out = tmp_path / "run.json"
    proc = _start_long_plan(tmp_path, out)
    _wait_for_line(proc, "grid:")
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143 and b"Traceback" not in stderr
    assert b"interrupted (SIGTERM)" in stderr or read_run_file(out)["cancelled"] is True


def test_closed_pipe_on_stdout_and_stderr_keeps_the_run(tmp_path):
    out = tmp_path / "run.json"
    argv = ["plan", "--structure", "sphere", "--planner", "nsga2", "--generations", "6", "--pop-size", "8"]
    proc = mocpp(*argv, *SMALL, "--out", str(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout.read(1)  # `| head -c1`
    proc.stdout.close()
    assert proc.wait(timeout=60) == 0
    run = read_run_file(out)
    assert run["cancelled"] is False and run["history"][-1]["generation"] == 6


def test_a_session_write_failure_does_not_abort_the_run(tmp_path):
    out, sessions = tmp_path / "run.json", tmp_path / "sessions"
    proc = _start_long_plan(tmp_path, out, "--sessions", str(sessions), "--max-seconds", "4", quiet=True)
    _wait_for_file(sessions, "*/run.json")
    shutil.rmtree(sessions)
    sessions.write_text("now a file")  # every later session write fails
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert stderr.decode().count("mocpp: warning: session") == 1
    run = read_run_file(out)
    assert "cannot write" in run["extra"]["session_error"] and run["plans"]


def test_a_failed_final_write_keeps_the_run_and_says_where(tmp_path):
    folder = tmp_path / "out"
    out, sessions = folder / "run.json", tmp_path / "sessions"
    proc = _start_long_plan(tmp_path, out, "--sessions", str(sessions), "--max-seconds", "4", quiet=True)
    _wait_for_file(Path(f"{out}.lock"))  # the output was checked and locked: the run is starting
    shutil.rmtree(folder)
    folder.write_text("the folder is gone")
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    line = one_error_line(stderr.decode())
    kept = Path(line.rsplit("the run is kept in ", 1)[1])
    assert kept.is_file() and kept.name == "run.json.partial" and kept.parent.parent == sessions
    assert read_run_file(kept)["plans"]


def test_a_second_run_on_the_same_out_is_refused_naming_the_first(tmp_path, capsys):
    out = tmp_path / "run.json"
    first = _start_long_plan(tmp_path, out, "--max-seconds", "8")
    try:
        _wait_for_line(first, "grid:")
        rc, _, err = run_cli(capsys, ["plan", "--structure", "sphere", "--planner", "circling", "--out", out])
        assert rc == 2
        assert f"pid {first.pid}" in one_error_line(err)
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert read_run_file(out)["planner"]["name"] == "nsga2"
    assert not Path(f"{out}.lock").exists()
    rc, _, _ = run_cli(
        capsys, ["plan", "--structure", "sphere", "--planner", "circling", *SMALL, "--quiet", "--out", out]
    )
    assert rc == 0 and read_run_file(out)["planner"]["name"] == "circling"


# -- evaluate and the plan's own structure and settings ----------------------------------------------


@pytest.fixture(scope="module")
def plan_far5(tmp_path_factory) -> tuple[Path, dict]:
    """A plan file of a sphere run made with far = 5 m and its run-file scores."""
    d = tmp_path_factory.mktemp("far5")
    run = d / "run.json"
    argv = ["plan", "--structure", "sphere", "--planner", "circling", *SMALL, "--far", "5", "--quiet"]
    assert main([*argv, "--out", str(run)]) == 0
    doc = read_run_file(run)
    best = min(doc["plans"], key=lambda p: p["coverage_score"])
    plan = d / "plan.json"
    assert main(["export", str(run), "--plan-id", str(best["id"]), "--out", str(plan)]) == 0
    return plan, best


def test_evaluate_uses_the_recorded_structure_and_settings(capsys, plan_far5):
    plan, best = plan_far5
    rc, out, err = run_cli(capsys, ["evaluate", plan, "--engine", "raster", "--workers", "1"])
    assert rc == 0, err
    scores = json.loads(out)
    assert scores["coverage_score"] == pytest.approx(best["coverage_score"], abs=1e-6)
    assert scores["energy"] == pytest.approx(best["energy"], abs=1e-3)  # plan files round to 0.1 mm
    rc, out, _ = run_cli(capsys, ["evaluate", plan, "--engine", "raster", "--workers", "1", "--far", "20"])
    assert rc == 0 and json.loads(out)["coverage_score"] < best["coverage_score"]


def test_evaluate_refuses_a_plan_of_another_mesh(capsys, plan_far5):
    plan, _ = plan_far5
    rc, out, err = run_cli(capsys, ["evaluate", "--structure", "ssiv", plan, *SMALL])
    assert rc == 2 and out == "" and "sha256" in one_error_line(err)


# -- sessions ---------------------------------------------------------------------------------------


def test_session_listing_skips_unsafe_links_and_flags_corrupt_files(tmp_path, run_file):
    root = tmp_path / "sessions"
    good = root / "20260101-000000-nsga2-aaaaaa"
    good.mkdir(parents=True)
    (good / "run.json").write_text(run_file.read_text())
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "run.json").write_text(run_file.read_text())
    (root / "linked").symlink_to(outside)
    for name in ("has space", ".hidden", "a..b"):
        (root / name).mkdir()
        (root / name / "run.json").write_text(run_file.read_text())
    escape = root / "escape"
    escape.mkdir()
    (escape / "run.json").symlink_to(outside / "run.json")
    corrupt = root / "corrupt"
    corrupt.mkdir()
    bad = json.loads(run_file.read_text())
    bad["plans"][0]["id"] = "x"
    (corrupt / "run.json").write_text(json.dumps(bad))
    store = SessionStore(root)
    assert store.list() == sorted([good.name, "corrupt"], reverse=True)
    checked = dict(store.list_checked())
    assert checked[good.name] is None and "plans[0].id" in checked["corrupt"]
    assert store.list_valid() == [good.name]
    for sid in ("linked", "escape", "../outside", "has space"):
        with pytest.raises(MocppError):
            store.load(sid)
    with pytest.raises(MocppError, match="plans"):
        store.load("corrupt")


def test_a_signal_during_the_exit_path_does_not_override_the_result(tmp_path):
    """Once the command's work is done (its file written), a late SIGTERM no longer kills the
    process with the default disposition: the exit code is the command's own."""
    import textwrap

    script = tmp_path / "late.py"
    script.write_text(
        textwrap.dedent(
            """
            import atexit, os, signal, sys, time
            from mocpp_app import cli
            atexit.register(lambda: (os.kill(os.getpid(), signal.SIGTERM), time.sleep(0.3)))
            sys.argv = ["mocpp", "structures", "--quiet"]
            raise SystemExit(cli.entry())
            """
        )
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, (done.returncode, done.stderr)
    assert "sphere" in done.stdout
