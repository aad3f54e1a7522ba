"""Experiments and reports: treatments and sweeps, scheduling, resume, process pool, Dask, report files.

The scheduling tests use a tiny planner defined here (random plans really evaluated on the sphere at
32x32 px), so they are fast yet go through the real runner, run files and problem; the end-to-end test
runs the real circling and NSGA-II planners through the `mocpp` command line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait

from mocpp_app.analysis.experiment import (
    Experiment,
    Treatment,
    expand_sweeps,
    load_runs,
    parse_treatment,
    prepare,
    run_experiment,
    split_list,
)
from mocpp_app.analysis.report import build_report
from mocpp_app.errors import MocppError
from mocpp_app.planners.base import Param, Planner, PlannerResult, PlanRecord, Progress
from mocpp_app.runs import read_run_file, write_json_atomic
from mocpp_app.settings import ModelSettings

SETTINGS = ModelSettings(resolution=32)


def needs_runner() -> None:
    pytest.importorskip("mocpp_app.planners.runner", reason="the runner has not landed")


REF = (1.01, 300.0)


class TinyRandomPlanner(Planner):
    """Random waypoint sequences, really evaluated; `quality` biases toward longer plans (more coverage)."""

    name = "tinyrandom"
    label = "tiny random (tests)"
    params = (
        Param("plans", 4, "plans per run", 1, 50),
        Param("length", 3, "waypoints per plan", 2, 20),
    )

    def solve(self, problem, params, seed, termination, callback=None) -> PlannerResult:
        t0 = time.monotonic()
        rng = np.random.default_rng(seed)
        ids = [rng.integers(0, problem.grid.count, params["length"]) for _ in range(params["plans"])]
        evs = problem.evaluate_many(ids)
        plans = [
            PlanRecord(
                problem.grid.points[i], tuple(int(x) for x in i), e.coverage_score, e.energy, e.collisions
            )
            for i, e in zip(ids, evs)
        ]
        obj = np.array([p.objectives for p in plans])
        hist = [Progress(0, len(plans), time.monotonic() - t0, obj, obj, 0.0)]
        if callback:
            callback(hist[0])
        return PlannerResult(self.name, params, seed, plans, hist, len(plans), time.monotonic() - t0)


def tiny_experiment(out: Path, treatments=None, runs: int = 2) -> Experiment:
    if treatments is None:
        treatments = [
            parse_treatment("tinyrandom[length=2]"),
            parse_treatment("tinyrandom[length=6]"),
        ]
    exp = Experiment(
        out=out,
        structure="sphere",
        settings=SETTINGS.to_dict(),
        treatments=treatments,
        runs=runs,
        engine="raster",
        reference_point=REF,
        structure_info={"name": "sphere"},
    )
    return prepare(exp)


# -- treatments ----------------------------------------------------------------------------------------
def test_treatment_names_map_to_planner_and_params() -> None:
    seeded = parse_treatment("nsga2-seeded")
    plain = parse_treatment("nsga2")
    assert (seeded.planner, seeded.params["seeded"]) == ("nsga2", True)
    assert (plain.planner, plain.params["seeded"]) == ("nsga2", False)
    small = parse_treatment(
        "nsga2[pop_size=8,generations=2]", overrides={"generations": "5", "p_seeded": "0.5"}
    )
    assert small.name == "nsga2[pop_size=8,generations=2]"
    assert small.params["pop_size"] == 8 and small.params["generations"] == 2  # the name wins
    assert small.params["p_seeded"] == 0.5  # an override applies where the name is silent
    assert parse_treatment("circling").params == parse_treatment("circling", {"pop_size": "8"}).params
    sampling = parse_treatment("sampling")
    assert sampling.params["starts"] == 1 and parse_treatment("sampling[starts=3]").params["starts"] == 3
    assert split_list("a[x=1,y=2],b, c") == ["a[x=1,y=2]", "b", "c"]
    for bad in ("nope", "circling-seeded", "nsga2[pop_size=abc]", "nsga2[pop_size]", "nsga2[x=1]", "a/b"):
        with pytest.raises(MocppError):
            parse_treatment(bad)


def test_sweeps_multiply_treatments() -> None:
    base = [parse_treatment("nsga2-seeded"), parse_treatment("circling")]
    out = expand_sweeps(base, ["nsga2.p_mutation=0.1,0.2", "nsga2.pop_size=8,12"])
    names = [t.name for t in out]
    assert names == [
        "nsga2-seeded[p_mutation=0.1,pop_size=8]",
        "nsga2-seeded[p_mutation=0.1,pop_size=12]",
        "nsga2-seeded[p_mutation=0.2,pop_size=8]",
        "nsga2-seeded[p_mutation=0.2,pop_size=12]",
        "circling",
    ]
    assert out[3].params["p_mutation"] == 0.2 and out[3].params["pop_size"] == 12 and out[3].params["seeded"]
    for bad in ("nsga2.nope=1", "nsga2.pop_size=2", "nsga2=1", "moead2.x=1", "circling"):
        with pytest.raises(MocppError):
            expand_sweeps(base, [bad])


# -- scheduling and resume -----------------------------------------------------------------------------
def test_resume_skips_finished_runs_of_a_preset_treatment(tmp_path: Path) -> None:
    """operators=published turns refinement off in the run (and its file), although the treatment's
    resolved parameters hold the default refine=True: the finished run must still count as done."""
    needs_runner()
    treatment = parse_treatment("nsga2[operators=published,pop_size=4,generations=1]")
    assert treatment.params["refine"] is True
    first = run_experiment(tiny_experiment(tmp_path, [treatment], runs=1), processes=1)
    assert not first[0].skipped and first[0].error is None
    assert read_run_file(first[0].path)["planner"]["params"]["refine"] is False
    mtime = first[0].path.stat().st_mtime_ns
    again = run_experiment(tiny_experiment(tmp_path, [treatment], runs=1), processes=1)
    assert again[0].skipped
    assert first[0].path.stat().st_mtime_ns == mtime


def test_runs_are_written_and_resume_skips_finished(tmp_path: Path) -> None:
    needs_runner()
    exp = tiny_experiment(tmp_path)
    out = run_experiment(exp, processes=1)
    assert len(out) == 4 and not any(o.skipped or o.error for o in out)
    files = sorted(tmp_path.glob("runs/*/*.json"))
    assert [f.relative_to(tmp_path).as_posix() for f in files] == [
        "runs/tinyrandom[length=2]/0.json",
        "runs/tinyrandom[length=2]/1.json",
        "runs/tinyrandom[length=6]/0.json",
        "runs/tinyrandom[length=6]/1.json",
    ]
    runs = [json.loads(f.read_text()) for f in files]
    assert [r["planner"]["seed"] for r in runs] == [0, 1, 0, 1]  # distinct per run, common across treatments
    assert runs[0]["plans"] != runs[1]["plans"]
    assert runs[0]["experiment"] == {"treatment": "tinyrandom[length=2]", "index": 0}
    mtimes = {f: f.stat().st_mtime_ns for f in files}

    again = run_experiment(tiny_experiment(tmp_path), processes=1)
    assert all(o.skipped for o in again)
    assert {f: f.stat().st_mtime_ns for f in files} == mtimes

    files[1].unlink()  # lost
    files[2].write_text('{"format": "mocpp-run/1", "plans": [')  # torn write
    third = run_experiment(tiny_experiment(tmp_path), processes=1)
    ran = sorted((o.job.treatment, o.job.index) for o in third if not o.skipped)
    assert ran == [("tinyrandom[length=2]", 1), ("tinyrandom[length=6]", 0)]
    assert files[0].stat().st_mtime_ns == mtimes[files[0]]
    assert json.loads(files[1].read_text())["plans"] == runs[1]["plans"]  # same seed, same run

    # more runs extend the experiment; other parameters under the same name are refused
    more = run_experiment(tiny_experiment(tmp_path, runs=3), processes=1)
    assert sum(not o.skipped for o in more) == 2
    with pytest.raises(MocppError, match="other parameters"):
        tiny_experiment(
            tmp_path, [Treatment("tinyrandom[length=2]", "tinyrandom", {"plans": 9, "length": 2})]
        )
    with pytest.raises(MocppError, match="other model settings"):
        prepare(Experiment(tmp_path, "sphere", ModelSettings(resolution=64).to_dict(), exp.treatments, 2))
    meta = json.loads((tmp_path / "experiment.json").read_text())
    assert meta["reference_point"] == list(REF) and meta["runs"] == 3


def test_process_pool(tmp_path: Path) -> None:
    needs_runner()
    exp = tiny_experiment(tmp_path)
    out = run_experiment(exp, processes=2)
    assert len(out) == 4 and not any(o.error for o in out), [o.error for o in out]
    _, runs = load_runs(tmp_path)
    assert {k: len(v) for k, v in runs.items()} == {"tinyrandom[length=2]": 2, "tinyrandom[length=6]": 2}
    # the pool gives the same runs as one process
    serial = tmp_path / "serial"
    run_experiment(tiny_experiment(serial), processes=1)
    for name, rs in runs.items():
        for p, r in rs:
            other = json.loads((serial / "runs" / name / p.name).read_text())
            assert other["plans"] == r["plans"]


def test_dask_local_cluster(tmp_path: Path) -> None:
    needs_runner()
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        out = run_experiment(tiny_experiment(tmp_path), dask_address=cluster.scheduler_address)
    assert len(out) == 4 and not any(o.error for o in out), [o.error for o in out]
    assert len(list(tmp_path.glob("runs/*/*.json"))) == 4


def test_dask_bad_address_is_a_one_line_error(tmp_path: Path, monkeypatch) -> None:
    pytest.importorskip("dask.distributed")
    monkeypatch.setenv("MOCPP_DASK_TIMEOUT", "1s")
    with pytest.raises(MocppError, match="cannot connect"):
        run_experiment(tiny_experiment(tmp_path), dask_address="tcp://127.0.0.1:1")


# -- report --------------------------------------------------------------------------------------------
def fake_run(treatment: str, index: int, shift: float, rng) -> dict:
    """A run file whose front is a noisy line; larger shift = worse energies = smaller hypervolume."""
    c = np.sort(rng.uniform(0, 1, 8))
    e = (1 - c) * 80 + shift + rng.uniform(0, 5, 8)
    plans = [
        {
            "id": i,
            "nondominated": True,
            "coverage_score": float(c[i]),
            "energy": float(e[i]),
            "collisions": 0,
            "waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]],
            "yaw_deg": [90.0],
        }
        for i in range(8)
    ]
    history = [
        {
            "generation": g,
            "evaluations": 10 * (g + 1),
            "front": [[float(a), float(b + 10 * (3 - g))] for a, b in zip(c, e)],
        }
        for g in range(4)
    ]
    return {
        "format": "mocpp-run/1",
        "structure": {"name": "fake", "triangles": 1, "area": 1.0, "extents": [1, 1, 1], "sha256": "0" * 64},
        "settings": {},
        "planner": {"name": "x", "params": {}, "seed": index},
        "evaluations": 40,
        "runtime_s": 1.0 + index,
        "plans": plans,
        "history": history,
        "experiment": {"treatment": treatment, "index": index},
    }


def test_report_on_synthetic_runs(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    treatments = [{"name": n, "planner": "x", "params": {}} for n in ("good", "bad")]
    meta = {"format": "mocpp-experiment/1", "structure": {"name": "fake"}, "reference_point": [1.01, 100.0]}
    write_json_atomic(tmp_path / "experiment.json", {**meta, "treatments": treatments})
    for i in range(6):
        write_json_atomic(tmp_path / "runs/good" / f"{i}.json", fake_run("good", i, 0.0, rng))
        write_json_atomic(tmp_path / "runs/bad" / f"{i}.json", fake_run("bad", i, 15.0, rng))
    summary = build_report(tmp_path, compare=["good", "bad"])
    good_files = sorted((tmp_path / "runs/good").glob("*.json"))
    disk = json.loads((tmp_path / "summary.json").read_text())
    assert disk["treatments"] == json.loads(json.dumps(summary["treatments"]))
    good, bad = summary["treatments"]["good"], summary["treatments"]["bad"]
    for t in (good, bad):
        assert t["n_runs"] == 6 and t["evaluations_median"] == 40 and t["runtime_median"] == 3.5
        assert t["hv_ci"][0] <= t["hv_median"] <= t["hv_ci"][1]
        assert t["hv_median"] == pytest.approx(np.median(t["hv"]))
    lowest = [min(p["coverage_score"] for p in json.loads(f.read_text())["plans"]) for f in good_files]
    assert good["best_coverage_score_min"] == pytest.approx(min(lowest), abs=1e-6)
    assert good["best_coverage_score_median"] == pytest.approx(float(np.median(lowest)), abs=1e-6)
    # energy shifted by 15 over coverage 0..1: about 15 less hypervolume
    assert good["hv_median"] - bad["hv_median"] == pytest.approx(15, abs=3)
    (pair,) = summary["pairwise"]
    assert (pair["a"], pair["b"], pair["a12"]) == ("good", "bad", 1.0) and pair["p_value"] < 0.05
    page = (tmp_path / "report.html").read_text()
    assert page.count("window.PlotlyConfig") == 1  # plotly.js embedded once
    for fid in ("fig-hv", "fig-hv-evals", "fig-eaf", "fig-eafdiff", "fig-plans"):
        assert f'id="{fid}"' in page
    with pytest.raises(MocppError, match="no finished runs of"):
        build_report(tmp_path, compare=["good", "nope"])


def test_report_reads_later_phases_from_their_own_folders(tmp_path: Path, capsys) -> None:
    """`mocpp report A B`: B's treatments are reported with A's (one table, one summary in A); a
    folder of another reference point or structure, or one repeating a treatment, is refused."""
    from mocpp_app.cli import main

    rng = np.random.default_rng(1)
    meta = {"format": "mocpp-experiment/1", "structure": {"name": "fake"}, "reference_point": [1.01, 100.0]}

    def phase(folder: Path, shifts: dict[str, float], **changes) -> Path:
        treatments = [{"name": n, "planner": "x", "params": {}} for n in shifts]
        write_json_atomic(folder / "experiment.json", {**meta, **changes, "treatments": treatments})
        for name, shift in shifts.items():
            for i in range(5):
                write_json_atomic(folder / "runs" / name / f"{i}.json", fake_run(name, i, shift, rng))
        return folder

    a = phase(tmp_path / "a", {"good": 0.0})
    b = phase(tmp_path / "b", {"bad": 15.0})
    for i in range(3):  # phase b's runs name the code that made them (a's, as older files, do not)
        run = b / "runs" / "bad" / f"{i}.json"
        doc = json.loads(run.read_text())
        commit = "ad0f919" if i else "1234567"
        write_json_atomic(run, {**doc, "software": {"mocpp": "0.1.0", "commit": commit}})
    assert main(["report", str(a), str(b), "--no-png", "--quiet"]) == 0
    summary = json.loads((a / "summary.json").read_text())
    assert list(summary["treatments"]) == ["good", "bad"] and summary["folders"] == [str(a), str(b)]
    assert summary["treatments"]["good"]["commits"] == {"unknown": 5}
    assert summary["treatments"]["bad"]["commits"] == {"1234567": 1, "ad0f919": 2, "unknown": 2}
    assert summary["treatments"]["bad"]["runs"][0] == os.path.join("..", "b", "runs", "bad", "0.json")
    (pair,) = summary["pairwise"]
    assert (pair["a"], pair["b"], pair["a12"]) == ("good", "bad", 1.0)
    capsys.readouterr()
    refused = {
        "other-ref": phase(tmp_path / "c", {"bad": 15.0}, reference_point=[1.01, 90.0]),
        "another structure": phase(tmp_path / "d", {"bad": 15.0}, structure={"name": "other"}),
        "is also in": phase(tmp_path / "e", {"good": 5.0}),
    }
    for why, folder in refused.items():
        assert main(["report", str(a), str(folder), "--no-png", "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(folder) in err, err
        if why != "other-ref":
            assert why in err, err
        else:
            assert "(1.01, 90.0)" in err and "np.float64" not in err, err
    # The same treatment on a denser grid: refused without one reference point, named by the setting
    # it changes with one, every run's hypervolume taken at that point.
    dense = phase(tmp_path / "f", {"good": 15.0}, settings={"volume_scaling": 2000.0, "pad": 4.0})
    meta_a = json.loads((a / "experiment.json").read_text())
    write_json_atomic(a / "experiment.json", {**meta_a, "settings": {"volume_scaling": 1000.0, "pad": 4.0}})
    assert main(["report", str(a), str(dense), "--no-png", "--quiet"]) == 2
    assert "--reference-point" in capsys.readouterr().err
    args = ["report", str(a), str(dense), "--reference-point", "1.01,150", "--no-png", "--quiet"]
    assert main(args) == 0
    summary = json.loads((a / "summary.json").read_text())
    assert list(summary["treatments"]) == ["good", "good{volume_scaling=2000}"]
    assert summary["reference_point"] == [1.01, 150.0]
    good, denser = summary["treatments"]["good"], summary["treatments"]["good{volume_scaling=2000}"]
    assert good["hv_median"] - denser["hv_median"] == pytest.approx(15, abs=3)  # the same shift at 150
    assert main(["report", str(a), "--reference-point", "1.01,nan", "--quiet"]) == 2
    assert "--reference-point" in capsys.readouterr().err


# -- end to end through the command line ----------------------------------------------------------------
def mocpp(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", *args], capture_output=True, text=True, timeout=600
    )


def test_report_near_complete_energy(tmp_path: Path) -> None:
    """Each run's cheapest plan with coverage score <= 0.005 (a NaN-free list only where every run
    has one), its median/min and tests; a run without one ranks worst."""

    def run(treatment: str, index: int, plans: list[tuple[float, float]]) -> dict:
        doc = fake_run(treatment, index, 0.0, np.random.default_rng(index))
        path = {"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "yaw_deg": [90.0]}
        doc["plans"] = [
            {"id": i, "nondominated": True, "coverage_score": c, "energy": e, "collisions": 0, **path}
            for i, (c, e) in enumerate(plans)
        ]
        return doc

    treatments = [{"name": n, "planner": "x", "params": {}} for n in ("cheap", "dear", "partial")]
    meta = {"format": "mocpp-experiment/1", "structure": {"name": "fake"}, "reference_point": [1.01, 100.0]}
    write_json_atomic(tmp_path / "experiment.json", {**meta, "treatments": treatments})
    for i in range(5):
        # 0.006 is just outside the bound: never counted even though it is cheaper
        cheap = [(0.0, 40.0 + i), (0.005, 35.0 + i), (0.006, 20.0), (0.5, 10.0)]
        dear = [(0.001, 50.0 + i), (0.3, 30.0)]
        partial = [(0.002, 45.0)] if i < 2 else [(0.01, 30.0)]
        write_json_atomic(tmp_path / "runs/cheap" / f"{i}.json", run("cheap", i, cheap))
        write_json_atomic(tmp_path / "runs/dear" / f"{i}.json", run("dear", i, dear))
        write_json_atomic(tmp_path / "runs/partial" / f"{i}.json", run("partial", i, partial))
    summary = build_report(tmp_path, compare=["cheap", "dear"])
    cheap, dear, partial = (summary["treatments"][n] for n in ("cheap", "dear", "partial"))
    assert summary["near_complete_score"] == 0.005
    assert cheap["near_complete_energy"] == [35.0, 36.0, 37.0, 38.0, 39.0]
    assert (cheap["near_complete_energy_median"], cheap["near_complete_energy_min"]) == (37.0, 35.0)
    assert dear["near_complete_energy_median"] == 52.0 and dear["near_complete_runs"] == 5
    assert partial["near_complete_energy"] == [45.0, 45.0, None, None, None]
    assert partial["near_complete_runs"] == 2
    assert partial["near_complete_energy_median"] is None  # 3 of 5 runs have none: median is "none"
    assert partial["near_complete_energy_min"] == 45.0
    (pair,) = summary["near_complete_pairwise"]  # partial is left out
    assert (pair["a"], pair["b"], pair["a12"], pair["median_diff"]) == ("cheap", "dear", 0.0, -15.0)
    assert pair["p_value"] < 0.05
    page = (tmp_path / "report.html").read_text()
    assert "Pairwise tests (near-complete energy)" in page and "2/5" in page


@pytest.mark.slow
def test_cli_experiment_and_report_with_real_planners(tmp_path: Path) -> None:
    needs_runner()
    out = tmp_path / "exp"
    cmd = (
        "experiment", "--structure", "sphere", "--resolution", "32", "--engine", "raster",
        "--treatments", "circling,nsga2", "--runs", "2", "--pop-size", "8", "--generations", "2",
        "--out", str(out),
    )  # fmt: skip
    first = mocpp(*cmd)
    assert first.returncode == 0, first.stderr
    assert "4/4 runs" in first.stderr and "2 run(s) made" not in first.stdout
    rep = mocpp("report", str(out))
    assert rep.returncode == 0, rep.stderr
    assert rep.stdout.count("near-complete energy median") == 2  # one line per treatment
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["treatments"]) == {"circling", "nsga2"}
    keys = {"n_runs", "hv_median", "hv_ci", "evaluations_median", "runtime_median"}
    for t in summary["treatments"].values():
        assert keys <= set(t) and t["n_runs"] == 2
        assert t["hv_ci"][0] <= t["hv_median"] <= t["hv_ci"][1] and t["hv_median"] > 0
    assert summary["treatments"]["circling"]["hv"][0] == summary["treatments"]["circling"]["hv"][1]
    assert summary["treatments"]["nsga2"]["evaluations_median"] <= 8 * 3
    assert summary["reference_point"] == pytest.approx(
        json.loads((out / "experiment.json").read_text())["reference_point"]
    )
    assert (out / "report.html").stat().st_size > 1_000_000
    again = mocpp(*cmd, "--quiet")
    assert again.returncode == 0 and "0 run(s) made, 4 already there" in again.stdout and not again.stderr


def test_cli_bad_input_exits_2(tmp_path: Path, capsys) -> None:
    from mocpp_app.cli import main

    cases = [
        ("report", str(tmp_path / "missing")),
        ("experiment", "--structure", "sphere", "--treatments", "nope", "--out", str(tmp_path / "x")),
        ("experiment", "--structure", "sphere", "--runs", "0", "--out", str(tmp_path / "x")),
        (
            "experiment",
            "--structure",
            "sphere",
            "--treatments",
            "nsga2",
            "--set",
            "nsga2.zzz=1",
            "--out",
            "x",
        ),
        ("report", str(tmp_path), "--compare", "a,b,c"),
    ]
    (tmp_path / "runs").mkdir()
    for case in cases:
        code = main(list(case))
        err = capsys.readouterr().err
        assert code == 2, (case, err)
        assert err.strip().startswith("mocpp: error:") and len(err.strip().splitlines()) == 1, err


def test_report_leaves_out_a_corrupt_run_file_and_says_so(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    write_json_atomic(
        tmp_path / "experiment.json",
        {"format": "mocpp-experiment/1", "treatments": [{"name": "t", "planner": "x", "params": {}}]},
    )
    for i in range(3):
        write_json_atomic(tmp_path / "runs/t" / f"{i}.json", fake_run("t", i, 0.0, rng))
    bad = fake_run("t", 3, 0.0, rng)
    bad["plans"][0]["id"] = "x"
    write_json_atomic(tmp_path / "runs/t/3.json", bad)
    _, runs = load_runs(tmp_path)
    assert [p.name for p, _ in runs["t"]] == ["0.json", "1.json", "2.json"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mocpp: warning: left out 1 unreadable run file")
    assert "3.json" in err[0] and "plans[0].id" in err[0]


@pytest.mark.slow
def test_sigterm_during_a_parallel_experiment_keeps_the_runs_in_progress(tmp_path: Path) -> None:
    """The queued runs are dropped, the ones in progress are finished and written, exit 128 + 15."""
    import signal

    out = tmp_path / "exp"
    cmd = [sys.executable, "-m", "mocpp_app", "experiment", "--structure", "sphere", "--resolution", "64"]
    cmd += ["--treatments", "nsga2", "--runs", "8", "--generations", "40", "--pop-size", "12"]
    cmd += ["--workers", "2", "--out", str(out), "--quiet"]
    runs = out / "runs" / "nsga2"
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        wait(lambda: len(list(runs.glob("*.json"))) >= 1 or proc.poll() is not None, timeout=240)
        before = len(list(runs.glob("*.json")))
        assert proc.poll() is None and before < 4, "the runs were too fast to interrupt"
        proc.send_signal(signal.SIGTERM)  # both pool processes are inside a run now
        _, err = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "finishing the" in err and "Traceback" not in err
    written = sorted(runs.glob("*.json"))
    assert before + 1 <= len(written) <= before + 2 < 8  # the runs in progress, none of the queued
    for p in written:
        run = read_run_file(p)
        assert not run["cancelled"] and run["plans"]


def test_an_experiment_on_a_millimetre_mesh_reads_it_in_millimetres(tmp_path: Path) -> None:
    """Runs (here in this process) load the mesh with the experiment's --units, and a resumed
    experiment refuses another reading of the same file."""
    import trimesh

    box = trimesh.creation.box(extents=(4000.0, 4000.0, 4000.0))
    box.apply_translation((0.0, 0.0, 2000.0))
    mesh = tmp_path / "box.stl"
    box.export(mesh)
    out = tmp_path / "exp"
    base = [sys.executable, "-m", "mocpp_app", "experiment", "--structure", str(mesh), "--resolution", "32"]
    base += ["--treatments", "circling", "--runs", "1", "--out", str(out), "--quiet"]
    done = subprocess.run([*base, "--units", "mm"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    run = read_run_file(out / "runs" / "circling" / "0.json")
    assert run["structure"]["units"] == "mm" and run["plans"]
    assert max(run["structure"]["extents"]) == pytest.approx(4.0)
    again = subprocess.run(
        [*base, "--units", "cm", "--runs", "2"], capture_output=True, text=True, timeout=300
    )
    assert again.returncode == 2 and "--units mm" in again.stderr


def test_experiment_decimate_reaches_every_run_in_a_pool(tmp_path: Path) -> None:
    """`--decimate N`: each run (here in a 2-process pool, so through the Job) plans on an N-triangle
    proxy and its run file holds full-mesh scores with the proxy's report; the experiment file
    records N, and resuming with another choice is refused."""
    out = tmp_path / "exp"
    base = ["experiment", "--structure", "sphere", "--resolution", "32", "--treatments", "circling"]
    base += ["--out", str(out), "--quiet"]
    done = mocpp(*base, "--runs", "2", "--workers", "2", "--decimate", "300")
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "experiment.json").read_text())["decimate"] == 300
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem

    with InspectionProblem(load_structure("sphere"), ModelSettings(resolution=32)) as full:
        for i in (0, 1):
            run = read_run_file(out / "runs" / "circling" / f"{i}.json")
            proxy = run["extra"]["proxy"]
            assert proxy["full_triangles"] == 960 and 200 <= proxy["proxy_triangles"] <= 300
            assert len(proxy["coverage_score_full_minus_proxy"]) == len(run["plans"]) > 0
            for plan in run["plans"]:  # the scores written are the full mesh's
                score = full.evaluate(plan["waypoint_ids"]).coverage_score
                assert plan["coverage_score"] == pytest.approx(score, abs=1e-6)
    again = mocpp(*base, "--runs", "3", "--no-decimate")
    assert again.returncode == 2 and "--decimate 300" in again.stderr
