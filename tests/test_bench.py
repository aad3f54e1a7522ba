"""`mocpp bench plan` end to end on a tiny run, and the host CPU accounting its figures carry."""

from __future__ import annotations

import numpy as np
import pytest

from mocpp_app.bench._host import cpu_share_line, cpu_times
from mocpp_app.cli import main


def test_cpu_share_splits_busy_idle_and_steal():
    start = [100, 0, 50, 400, 0, 0, 0, 50]
    end = [400, 0, 100, 500, 0, 0, 0, 350]  # +300 user +50 system +100 idle +300 steal of 750
    assert cpu_share_line(start, end) == "host_cpu busy 47% idle 13% steal 40%"
    assert "unknown" in cpu_share_line(None, end)
    now = cpu_times()
    assert now is None or (len(now) == 8 and all(x >= 0 for x in now))


def test_tree_cpu_seconds_counts_live_child_processes():
    import subprocess
    import sys

    from mocpp_app.bench._host import tree_cpu_seconds

    before = tree_cpu_seconds()
    burn = "import time\nwhile time.process_time() < 0.4: pass\nprint('done', flush=True)\ntime.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", burn], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "done"  # it has used 0.4 s of CPU and is still alive
        after = tree_cpu_seconds()
    finally:
        child.kill()
        child.wait()
    assert before is not None and after is not None
    assert after - before >= 0.35


def _declared(name: str):
    from mocpp_app.planners.nsga2 import Nsga2Planner

    return next(p.default for p in Nsga2Planner.params if p.name == name)


@pytest.mark.parametrize(
    "extra, operators",
    [
        ([], f"mutation {_declared('mutation')} seed_spirals {_declared('seed_spirals')}"),
        (["--mutation", "reference", "--no-seed-spirals"], "mutation reference seed_spirals False"),
        (["--mutation", "local", "--seed-spirals"], "mutation local seed_spirals True"),
    ],
)
def test_bench_plan_prints_its_figures(extra, operators, capsys):
    args = ["bench", "plan", "--structure", "sphere", "--generations", "2", "--resolution", "64"]
    rc = main([*args, "--quiet", *extra])
    assert rc == 0
    lines = dict(line.split(" ", 1) for line in capsys.readouterr().out.strip().splitlines())
    assert f" {operators} refine " in lines["planner"] + " "
    assert float(lines["wall_s"]) > 0 and lines["host_cpu"].startswith(("busy", "unknown"))
    assert int(lines["real_evaluations"]) >= 40  # the first population is evaluated in full
    frames = int(lines["frames_rendered"].split()[0])
    assert frames >= int(lines["distinct_edges_computed"]) > 0
    assert float(lines["hypervolume"]) > 0 and float(lines["circling_hypervolume"]) > 0
    assert float(lines["hypervolume_ratio"].split()[0]) == pytest.approx(
        float(lines["hypervolume"]) / float(lines["circling_hypervolume"]), rel=1e-3
    )


def test_bench_plan_beside_published_times_both_and_prints_the_ratio(capsys):
    args = ["bench", "plan", "--structure", "sphere", "--generations", "2", "--resolution", "64", "--quiet"]
    assert main([*args, "--beside-published", "--repeats", "2"]) == 0
    lines = dict(line.split(" ", 1) for line in capsys.readouterr().out.strip().splitlines())
    assert lines["repeats"].startswith("2 ")
    assert "repair True" in lines["planner"]
    wall, published = float(lines["wall_s"]), float(lines["published_wall_s"].split()[0])
    assert published > 0
    assert float(lines["time_ratio"].split()[0]) == pytest.approx(wall / published, rel=0.1)  # 0.1 s printed
    cpu, cpu_published = float(lines["cpu_s"].split()[0]), float(lines["published_cpu_s"])
    assert cpu > 0 and cpu_published > 0  # Linux: this process and its coverage workers
    assert float(lines["cpu_ratio"].split()[0]) == pytest.approx(cpu / cpu_published, rel=0.02, abs=0.01)
    assert main([*args, "--operators", "published"]) == 0  # the same run alone says the same plans
    alone = dict(line.split(" ", 1) for line in capsys.readouterr().out.strip().splitlines())
    assert "refine False repair False" in alone["planner"]
    key = next(k for k in alone if k.startswith("best_energy_coverage_score_le_"))
    assert lines[f"published_{key}"] == alone[key].split()[0]


def test_record_keeps_one_stamped_section_per_command_line(tmp_path, capsys):
    from mocpp_app.bench._record import HEADER

    md = tmp_path / "benchmarks.md"
    base = [
        "bench",
        "coverage",
        "--structure",
        "sphere",
        "--resolution",
        "64",
        "--quiet",
        "--record",
        str(md),
    ]
    assert main([*base, "--edges", "2"]) == 0
    assert main([*base, "--edges", "3"]) == 0
    assert main([*base, "--edges", "2", "--seed", "1"]) == 0  # replaces nothing: another command line
    assert main([*base, "--edges", "2"]) == 0  # replaces the first section
    printed = capsys.readouterr().out
    text = md.read_text()
    assert text.startswith(HEADER.splitlines()[0])
    titles = [line for line in text.splitlines() if line.startswith("## ")]
    assert titles == sorted(titles) and len(titles) == 3
    assert "## `mocpp bench coverage --structure sphere --edges 2 --resolution 64`" in titles
    assert "## `mocpp bench coverage --structure sphere --edges 3 --resolution 64`" in titles
    assert text.count("commit `") == 3 and "cores" in text
    # Each section opens with what measured it: the main engine, in this process.
    assert text.count("| engine raster: ") == 3 and text.count("| workers 1 (given)") == 3
    # The section holds exactly what the last run of that command printed.
    assert "edges: 3, frames:" in text and printed.count("edges: 2, frames:") == 3


def test_suite_lists_and_runs_benchmarks_each_recording_its_section(tmp_path, capsys):
    from mocpp_app.bench.suite import QUICK, commands

    assert main(["bench", "suite", "--list", "--full"]) == 0
    listed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("mocpp bench ")]
    assert listed == ["mocpp bench " + " ".join(c) for c in commands(full=True)]
    assert len(commands()) == len(QUICK) < len(listed)
    assert main(["bench", "suite", "--only", "nothing-like-this"]) == 2
    md = tmp_path / "benchmarks.md"
    quick = ["--only", "structure sphere", "--extra=--edges 1 --resolution 32", "--record", str(md)]
    assert main(["bench", "suite", *quick, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ok " in out and "mocpp bench coverage --structure sphere --edges 1 --resolution 32" in out
    titles = [line for line in md.read_text().splitlines() if line.startswith("## ")]
    assert titles == [
        "## `mocpp bench coverage --structure sphere --edges 1 --resolution 32`",
        "## `mocpp bench suite --only structure sphere --extra --edges 1 --resolution 32`",
    ]


def test_bench_sampling_sets_our_plans_beside_the_papers_sample_plans():
    """Per published sampling plan (manifold: scores 0.15, 0.28, 0.60), the cheapest plan of ours at
    that score as the paper rounds it (<= score + 0.005), colliding plans left out; none when ours
    never get there (with our best score); structures without published sampling plans: nothing."""
    from mocpp_app.bench.sampling import _beside_the_paper
    from mocpp_app.planners.base import PlannerResult, PlanRecord

    def plan(score: float, energy: float, collisions: int = 0) -> PlanRecord:
        return PlanRecord(np.zeros((2, 3)), None, score, energy, collisions)

    plans = [plan(0.2849, 120.0), plan(0.27, 300.0), plan(0.1, 5.0, collisions=1), plan(0.59, 61.0)]
    result = PlannerResult("sampling", {}, 0, plans, [], 0, 0.0)
    lines = _beside_the_paper("manifold", result)
    assert len(lines) == 3
    assert lines[0].endswith("none (our best coverage score 0.270)")  # the colliding 0.1 does not count
    assert lines[1].endswith("energy 120.00") and "(0.28, 106)" in lines[1]
    assert lines[2].endswith("energy 61.00")
    assert _beside_the_paper("sphere", result) == []


def test_bench_coverage_limits_ratio_is_the_median_over_fresh_engines(capsys):
    import re

    args = ["bench", "coverage", "--structure", "sphere", "--edges", "2", "--resolution", "64"]
    assert main([*args, "--no-embree", "--quiet", "--limits-engines", "3"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "quality limits" in x)
    without, with_, ratio = (
        float(v) for v in re.search(r"without ([\d.]+), with ([\d.]+), ratio ([\d.]+)", line).groups()
    )
    each = [float(v) for v in re.search(r"median of 3 engines: ([\d. ]+)\)", line).group(1).split()]
    assert len(each) == 3 and each == sorted(each) and ratio == each[1]
    # the median engine's own times, as printed (rounded to 0.01 ms)
    assert (with_ - 0.005) / (without + 0.005) - 5e-4 <= ratio <= (with_ + 0.005) / (without - 0.005) + 5e-4
