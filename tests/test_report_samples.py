"""The report's comparison with the paper: cheapest plans at the paper's sample coverage levels, and
every treatment's median attainment surface on one figure with the paper's sample plans."""

from __future__ import annotations

import json
from pathlib import Path

from mocpp_app.analysis.report import PUBLISHED_SAMPLES, build_report
from mocpp_app.runs import write_json_atomic


def run_doc(treatment: str, index: int, plans: list[tuple[float, float]]) -> dict:
    path = {"waypoints": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], "yaw_deg": [90.0]}
    return {
        "format": "mocpp-run/1",
        "structure": {"name": "ssiv", "triangles": 1, "area": 1.0, "extents": [1, 1, 1], "sha256": "0" * 64},
        "settings": {},
        "planner": {"name": "x", "params": {}, "seed": index},
        "evaluations": 40,
        "runtime_s": 1.0,
        "plans": [
            {"id": i, "nondominated": True, "coverage_score": c, "energy": e, "collisions": 0, **path}
            for i, (c, e) in enumerate(plans)
        ],
        "experiment": {"treatment": treatment, "index": index},
    }


def test_sample_levels_and_medians_figure(tmp_path: Path) -> None:
    treatments = [{"name": n, "planner": "x", "params": {}} for n in ("a", "b")]
    meta = {"format": "mocpp-experiment/1", "structure": {"name": "ssiv"}, "reference_point": [1.01, 100.0]}
    write_json_atomic(tmp_path / "experiment.json", {**meta, "treatments": treatments})
    for i in range(3):
        # 0.2249 rounds to 0.22: counts at the 0.22 level; 0.226 does not, but counts at 0.23
        a = [(0.2249, 20.0 + i), (0.226, 12.0), (0.5, 5.0)]
        b = [(0.3, 9.0)] if i else [(0.21, 60.0)]
        write_json_atomic(tmp_path / "runs/a" / f"{i}.json", run_doc("a", i, a))
        write_json_atomic(tmp_path / "runs/b" / f"{i}.json", run_doc("b", i, b))
    summary = build_report(tmp_path, compare=["a", "b"], pngs=False, markdown_path=tmp_path / "t.md")
    rows = summary["published_samples"]
    expected = [(p, c, e) for p, pts in PUBLISHED_SAMPLES["ssiv"].items() for c, e in pts]
    assert [(r["planner"], r["coverage_score"], r["energy"]) for r in rows] == expected
    at = {(r["planner"], r["coverage_score"]): r["ours"] for r in rows}
    assert at[("seeded MOEA", 0.22)]["a"] == {"median": 21.0, "min": 20.0, "runs": 3}
    assert at[("seeded MOEA", 0.23)]["a"] == {"median": 12.0, "min": 12.0, "runs": 3}
    # b: one run of three reaches 0.22, so its median is "none" (ranked worst) and its min is that run
    assert at[("seeded MOEA", 0.22)]["b"] == {"median": None, "min": 60.0, "runs": 1}
    assert at[("sampling", 0.31)]["b"] == {"median": 9.0, "min": 9.0, "runs": 3}
    assert json.loads((tmp_path / "summary.json").read_text())["published_samples"] == rows
    page = (tmp_path / "report.html").read_text()
    assert "Cheapest plans at the paper's sample coverage levels" in page and 'id="fig-medians"' in page
    assert "paper: seeded MOEA" in page and "a median" in page
    md = (tmp_path / "t.md").read_text()
    assert "| seeded MOEA | (0.22, 23.6) | 21 (20; 3) | n/a (60; 1) |" in md
    assert "| `a` | `b` |" in md  # the pairwise row


def test_no_samples_for_an_unknown_structure(tmp_path: Path) -> None:
    meta = {"format": "mocpp-experiment/1", "structure": {"name": "valve"}, "reference_point": [1.01, 100.0]}
    treatments = [{"name": "a", "planner": "x", "params": {}}]
    write_json_atomic(tmp_path / "experiment.json", {**meta, "treatments": treatments})
    doc = run_doc("a", 0, [(0.1, 10.0)])
    doc["structure"]["name"] = "valve"
    write_json_atomic(tmp_path / "runs/a/0.json", doc)
    summary = build_report(tmp_path, pngs=False)
    assert summary["published_samples"] == []
    assert "sample coverage levels" not in (tmp_path / "report.html").read_text()
