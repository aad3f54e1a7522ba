"""`mocpp bench plan` end to end on a tiny run, and the host CPU accounting its figures carry."""

from __future__ import annotations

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
    assert lines["planner"].endswith(operators)
    assert float(lines["wall_s"]) > 0 and lines["host_cpu"].startswith(("busy", "unknown"))
    assert int(lines["real_evaluations"]) >= 40  # the first population is evaluated in full
    frames = int(lines["frames_rendered"].split()[0])
    assert frames >= int(lines["distinct_edges_computed"]) > 0
    assert float(lines["hypervolume"]) > 0 and float(lines["circling_hypervolume"]) > 0
    assert float(lines["hypervolume_ratio"].split()[0]) == pytest.approx(
        float(lines["hypervolume"]) / float(lines["circling_hypervolume"]), rel=1e-3
    )
