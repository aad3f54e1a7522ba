"""`mocpp show`: the plans of a run file as a table or JSON lines, front filter and sorting."""

from __future__ import annotations

import json

import pytest

from mocpp_app.cli import main


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("show") / "run.json"
    args = ["plan", "--structure", "sphere", "--planner", "circling", "--resolution", "64", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    return out


def test_show_lists_every_plan_id_first(run_file, capsys):
    doc = json.loads(run_file.read_text())
    assert main(["show", str(run_file)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("# circling on sphere:") and lines[1].split()[0] == "id"
    rows = [line.split() for line in lines[2:]]
    assert [int(r[0]) for r in rows] == [p["id"] for p in doc["plans"]]
    for r, p in zip(rows, doc["plans"]):
        assert r[1] == ("yes" if p["nondominated"] else "no")
        assert float(r[2]) == pytest.approx(p["coverage_score"], abs=5e-5)
        assert float(r[3]) == pytest.approx(100 * (1 - p["coverage_score"]), abs=5e-3)
        assert float(r[4]) == pytest.approx(p["energy"], abs=5e-3)
        assert int(r[5]) == len(p["waypoints"]) and int(r[6]) == p["collisions"]


def test_show_front_sorted_by_energy_as_json(run_file, capsys):
    doc = json.loads(run_file.read_text())
    assert main(["show", str(run_file), "--front", "--sort", "energy", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    front = [p for p in doc["plans"] if p["nondominated"]]
    assert len(rows) == len(front) > 1 and all(r["front"] for r in rows)
    energies = [r["energy"] for r in rows]
    assert energies == sorted(energies)
    # On a front, lower energy means a higher (worse) coverage score.
    scores = [r["coverage_score"] for r in rows]
    assert scores == sorted(scores, reverse=True)


def test_show_of_a_bad_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "mocpp-run/1", "plans": [{"id": "x"}]}')
    assert main(["show", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mocpp: error:") and "bad.json" in err[0]
