"""The core commands as users run them: JSON out, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np


def mocpp(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", *args], capture_output=True, text=True, timeout=300
    )


def test_structures_lists_name_triangles_extents_area():
    out = mocpp("structures")
    assert out.returncode == 0
    rows = {line.split()[0]: line.split() for line in out.stdout.splitlines()}
    assert set(rows) == {"sphere", "ssiv", "manifold"}
    assert rows["sphere"][1] == "960" and float(rows["sphere"][2]) == 20.0
    assert len(rows["ssiv"]) == 6 and "," not in out.stdout
    assert out.stderr.split() == ["name", "triangles", "extent_x_m", "extent_y_m", "extent_z_m", "area_m2"]
    assert mocpp("structures", "--quiet").stderr == ""


def test_grid_prints_count_and_spacing():
    out = mocpp("grid", "--structure", "sphere", "--pad", "4", "--buffer", "2", "--volume-scaling", "1000")
    data = json.loads(out.stdout)
    assert data["count"] > 500 and np.isclose(data["wp_interval"], np.cbrt(28 * 28 * 24 / 1000), atol=1e-5)
    assert data["spacing"] == data["wp_interval"]
    coarser = json.loads(mocpp("grid", "--structure", "sphere", "--volume-scaling", "200").stdout)
    assert coarser["count"] < data["count"]


def test_evaluate_a_hand_written_ring(tmp_path):
    t = np.linspace(0, 2 * np.pi, 13)
    ring = [[14 * np.cos(a), 14 * np.sin(a), 10.0] for a in t]
    plan = tmp_path / "ring.json"
    plan.write_text(json.dumps({"waypoints": ring}))
    out = mocpp("evaluate", "--structure", "sphere", str(plan), "--resolution", "128")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    chord = 2 * 14 * np.sin(np.pi / 12)
    assert np.isclose(data["energy"], 0.1 * 12 * chord + 11 * (1 - np.cos(np.pi / 6)), atol=1e-5)
    assert data["collisions"] == 0 and 0 < data["coverage_score"] < 1
    assert np.isclose(data["total_area"], 1246.57, atol=0.01)
    promised = {"coverage_score", "energy", "collisions", "covered_area", "total_area"}  # interfaces.md
    assert promised <= set(data) and "gsd_median_mm" in data  # quality statistics beside them
    assert all(isinstance(v, int | float | str | type(None)) for v in data.values())


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"waypoints": [[0, 0, 0]]}))
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"\x00junk")
    cases = [
        ("evaluate", "--structure", "nope", str(short)),
        ("evaluate", "--structure", "sphere", str(bad_json)),
        ("evaluate", "--structure", "sphere", str(short)),
        ("evaluate", "--structure", str(junk), str(short)),
        ("grid", "--structure", "sphere", "--pad", "-1"),
        ("grid", "--structure", "sphere", "--near", "20"),
    ]
    for case in cases:
        out = mocpp(*case)
        assert out.returncode == 2, (case, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("mocpp: error:"), (case, out.stderr)
        assert "Traceback" not in out.stderr


def test_usage_mistakes_are_one_line_too(capsys):
    from mocpp_app.cli import main

    for case in (["grid", "--structure", "sphere", "--pad", "abc"], ["plan", "--planner", "nope"], ["nope"]):
        try:
            code = main(case)
        except SystemExit as exc:
            code = exc.code
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and err.startswith("mocpp: error:"), (case, err)


def test_every_command_prints_its_help(capsys):
    """--help of each command renders (argparse %-formats help text: a declared "15 %" broke it)."""
    from mocpp_app.cli import build_parser, main

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    bench = next(a for a in sub.choices["bench"]._actions if a.dest == "bench")
    cases = [[name, "--help"] for name in sub.choices] + [["bench", b, "--help"] for b in bench.choices]
    for case in cases:
        code = main(case)
        out = capsys.readouterr().out
        assert code == 0 and out.startswith("usage: mocpp"), case


def test_written_files_get_the_users_normal_permissions(tmp_path):
    """Atomic writes go through a 0600 temporary file; the result is 0666 & ~umask, as open() gives."""
    import os
    import stat

    out = tmp_path / "grid.json"
    old = os.umask(0o022)
    try:
        done = mocpp("grid", "--structure", "sphere", "--out", str(out), "--quiet")
    finally:
        os.umask(old)
    assert done.returncode == 0, done.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind


def test_evaluate_reads_the_mesh_in_the_units_the_plan_records(tmp_path):
    """A plan made on a millimetre CAD mesh read with --units mm scores the same without --units."""
    import trimesh

    cube = trimesh.creation.box(extents=(4000.0, 4000.0, 4000.0))
    cube.apply_translation((0.0, 0.0, 2000.0))
    mesh = tmp_path / "cube.stl"
    cube.export(mesh)
    run, plan = tmp_path / "run.json", tmp_path / "plan.json"
    small = ["--resolution", "64", "--quiet"]
    made = mocpp(
        "plan", "--structure", str(mesh), "--units", "mm", "--planner", "circling", "--out", str(run), *small
    )
    assert made.returncode == 0, made.stderr
    assert json.loads(run.read_text())["structure"]["units"] == "mm"
    assert mocpp("export", str(run), "--plan-id", "0", "--out", str(plan)).returncode == 0
    scored = mocpp("evaluate", "--structure", str(mesh), str(plan), "--quiet")
    assert scored.returncode == 0, scored.stderr
    doc = json.loads(plan.read_text())
    result = json.loads(scored.stdout)
    assert np.isclose(result["energy"], doc["energy"], atol=1e-3)
    assert np.isclose(result["coverage_score"], doc["coverage_score"], atol=1e-3)
    assert np.isclose(result["total_area"], 6 * 16.0, rtol=1e-6)  # square metres, not mm²
