"""The report of an experiment: summary.json (machine-readable) and one self-contained HTML page.

Everything is recomputed from the run files with the experiment's single reference point, so
treatments are compared on equal terms even if a run file was written with another one:
final hypervolume per run (median and BCa 95% CI), pairwise Mann-Whitney U and A12, the energy of
each run's cheapest near-complete plan (coverage score <= 0.005) with the same tests, hypervolume over
evaluations (median and IQR band), best/median/worst attainment surfaces, the EAF difference of two
chosen treatments, and every plan of every treatment in one scatter. plotly.js is embedded once.
"""

from __future__ import annotations

import html
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mocpp_app.analysis.attainment import attainment_surfaces, eaf_difference, staircase
from mocpp_app.analysis.experiment import load_runs
from mocpp_app.analysis.hypervolume import NEAR_COMPLETE_SCORE, hypervolume, near_complete_energy
from mocpp_app.analysis.stats import median_ci, pairwise_tests
from mocpp_app.errors import MocppError
from mocpp_app.runs import now_iso, write_json_atomic, write_text_atomic

SUMMARY_FORMAT = "mocpp-summary/1"
CURVE_POINTS = 200
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#7f7f7f")

# Median hypervolume of 20 runs published for NSGA-II vs MOEA/D, reference point (1.01, 215).
PUBLISHED_HV = {"sphere": (108.4, 108.0), "ssiv": (38.2, 37.8), "manifold": (126.0, 124.8)}
PUBLISHED_REF = (1.01, 215.0)

# The paper's sample plans, (coverage score, energy) by planner, per structure (shared reference model).
PUBLISHED_SAMPLES = {
    "sphere": {
        "circling": ((0.0, 119.3), (0.04, 38.7), (0.56, 13.2)),
        "seeded MOEA": ((0.0, 47.9), (0.04, 25.0), (0.39, 9.8)),
    },
    "ssiv": {
        "circling": ((0.22, 50.1), (0.23, 29.6), (0.34, 8.3)),
        "sampling": ((0.20, 71.3), (0.31, 30.8)),
        "seeded MOEA": ((0.22, 23.6), (0.23, 14.4), (0.25, 8.6)),
    },
    "manifold": {
        "circling": ((0.20, 168.8), (0.26, 103.5), (0.59, 13.3)),
        "sampling": ((0.15, 657.0), (0.28, 106.0), (0.60, 60.2)),
        "seeded MOEA": ((0.20, 71.5), (0.27, 44.0), (0.41, 18.2)),
    },
}
# The paper prints coverage scores to two decimals: a plan is "at" level c when its score rounds to <= c.
SAMPLE_ROUNDING = 0.005


@dataclass
class RunData:
    """What the analysis needs from one run file."""

    path: Path
    index: int
    objectives: np.ndarray  # (n, 2) every plan
    nondominated: np.ndarray  # (n,) bool
    hypervolume: float
    near_complete_energy: float  # cheapest plan with coverage score <= NEAR_COMPLETE_SCORE; NaN if none
    evaluations: int
    runtime_s: float
    curve: np.ndarray  # (k, 2) evaluations, hypervolume (with the experiment's reference point)
    commit: str  # the run file's software.commit ("unknown": a file from before it was recorded)


@dataclass
class TreatmentData:
    name: str
    planner: str
    params: dict[str, Any]
    runs: list[RunData] = field(default_factory=list)

    @property
    def hv(self) -> np.ndarray:
        return np.array([r.hypervolume for r in self.runs], dtype=float)

    @property
    def near_complete(self) -> np.ndarray:
        return np.array([r.near_complete_energy for r in self.runs], dtype=float)

    def fronts(self) -> list[np.ndarray]:
        return [r.objectives[r.nondominated] for r in self.runs]


def _objectives(plans: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    import moocore

    obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], dtype=float).reshape(-1, 2)
    nd = np.asarray(moocore.is_nondominated(obj), dtype=bool) if len(obj) else np.zeros(0, bool)
    return obj, nd


def _run_data(path: Path, run: dict[str, Any], ref: np.ndarray) -> RunData:
    obj, nd = _objectives(run.get("plans") or [])
    hv = hypervolume(obj, ref)
    curve = []
    for h in run.get("history") or []:
        front = np.asarray(h.get("front") or [], dtype=float).reshape(-1, 2)
        curve.append((float(h.get("evaluations", 0)), hypervolume(front, ref)))
    evals = int(run.get("evaluations") or 0)
    if not curve or curve[-1][0] < evals or abs(curve[-1][1] - hv) > 1e-9 * max(1.0, hv):
        curve.append((float(evals), hv))
    index = (run.get("experiment") or {}).get("index")
    return RunData(
        path=path,
        index=int(index) if index is not None else -1,
        objectives=obj,
        nondominated=nd,
        hypervolume=hv,
        near_complete_energy=near_complete_energy(obj),
        evaluations=evals,
        runtime_s=float(run.get("runtime_s") or 0.0),
        curve=np.asarray(curve, dtype=float).reshape(-1, 2),
        commit=str((run.get("software") or {}).get("commit") or "unknown"),
    )


def _load_one(
    out: str | Path, reference: Sequence[float] | None = None
) -> tuple[dict[str, Any], np.ndarray, list[TreatmentData]]:
    meta, by_name = load_runs(out)
    ref = reference if reference is not None else meta.get("reference_point")
    if ref is None:  # runs made outside `mocpp experiment`: they must agree on one reference point
        refs = {tuple(r.get("reference_point") or ()) for runs in by_name.values() for _, r in runs}
        refs.discard(())
        if len(refs) != 1:
            raise MocppError(f"{out}: no experiment.json and the runs do not share one reference point")
        ref = refs.pop()
    ref = np.asarray(ref, dtype=float)
    declared = {t["name"]: t for t in meta.get("treatments", [])}
    treatments = []
    for name, runs in by_name.items():
        first = runs[0][1].get("planner") or {}
        info = declared.get(name, {"planner": first.get("name", "?"), "params": first.get("params", {})})
        t = TreatmentData(name, info["planner"], info["params"])
        t.runs = [_run_data(p, r, ref) for p, r in runs]
        treatments.append(t)
    return meta, ref, treatments


def settings_changes(first: dict[str, Any], other: dict[str, Any]) -> dict[str, Any]:
    """The model settings `other` records with another value than `first` (keys both record)."""
    return {k: other[k] for k in sorted(set(first) & set(other)) if first[k] != other[k]}


def _label(changes: dict[str, Any]) -> str:
    """A treatment name's suffix for runs made with other model settings: {volume_scaling=2000}."""
    parts = (f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in changes.items())
    return "{" + ",".join(parts) + "}"


def load(
    out: str | Path, more: Sequence[str | Path] = (), reference: Sequence[float] | None = None
) -> tuple[dict[str, Any], np.ndarray, list[TreatmentData]]:
    """Experiment metadata, the shared reference point and every treatment's runs. `more` folders are
    reported with out's: later phases of the same experiment (other treatments run into their own
    folder, e.g. after a change of the planners' parameters), each treatment in one folder only, or,
    with one `reference` point (coverage score, energy) for every run, the same treatments under
    other model settings (e.g. a denser grid), named with the settings they changed:
    nsga2-seeded{volume_scaling=2000}. A folder on another structure is refused, and so are other
    settings or another reference point without `reference` (their hypervolumes would not compare)."""
    meta, ref, treatments = _load_one(out, reference)
    meta = {**meta, "treatments": list(meta.get("treatments", [])), "folders": [str(out)]}
    if reference is not None:
        meta["reference_point"] = [float(v) for v in ref]
    first = meta.get("structure") or {}
    for extra in more:
        m, r, ts = _load_one(extra, reference)
        other = m.get("structure") or {}
        if first.get("sha256") != other.get("sha256") or first.get("name") != other.get("name"):
            names = f"{other.get('name')} vs {first.get('name')}"
            raise MocppError(f"{extra}: another structure than {out} ({names})")
        changes = settings_changes(meta.get("settings") or {}, m.get("settings") or {})
        if reference is None and changes:
            key = next(iter(changes))
            raise MocppError(
                f"{extra}: model setting {key} is {changes[key]!r}, in {out} {meta['settings'][key]!r};"
                " give --reference-point to compare other settings at one reference point"
            )
        if reference is None and (r.shape != ref.shape or not np.allclose(r, ref, rtol=1e-9, atol=0.0)):
            raise MocppError(
                f"{extra}: reference point {tuple(r.tolist())} differs from {out}'s {tuple(ref.tolist())};"
                " give --reference-point to report both at one"
            )
        declared = {t.get("name"): t for t in m.get("treatments", [])}
        entries = [dict(declared.get(t.name, {"planner": t.planner, "params": t.params})) for t in ts]
        if changes:
            for t in ts:
                t.name += _label(changes)
        clash = sorted({t.name for t in treatments} & {t.name for t in ts})
        if clash:
            raise MocppError(f"{extra}: treatment {clash[0]} is also in an earlier folder; report it once")
        treatments += ts
        meta["treatments"] += [
            {**e, "name": t.name, **({"settings": changes} if changes else {})} for e, t in zip(entries, ts)
        ]
        meta["folders"].append(str(extra))
    return meta, ref, treatments


def hv_curves(t: TreatmentData, points: int = CURVE_POINTS) -> dict[str, np.ndarray]:
    """Median and quartiles of hypervolume over evaluations (each run a step function; 0 before its
    first generation, its final value after its last)."""
    last = max((r.curve[-1, 0] for r in t.runs if len(r.curve)), default=0.0)
    grid = np.linspace(0.0, last, points) if last > 0 else np.zeros(1)
    rows = []
    for r in t.runs:
        e, h = r.curve[:, 0], r.curve[:, 1]
        i = np.searchsorted(e, grid, side="right") - 1
        rows.append(np.where(i >= 0, h[np.clip(i, 0, None)], 0.0))
    m = np.vstack(rows)
    q1, med, q3 = np.percentile(m, [25, 50, 75], axis=0)
    return {"evaluations": grid, "median": med, "q1": q1, "q3": q3}


def choose_compare(names: list[str], compare: list[str] | None) -> tuple[str, str] | None:
    """The two treatments whose EAFs are differenced: given, else seeded vs unseeded NSGA-II, else
    the first two."""
    if compare:
        if len(compare) != 2:
            raise MocppError(f"--compare takes two treatments, got {len(compare)}")
        missing = [c for c in compare if c not in names]
        if missing:
            raise MocppError(f"--compare: no finished runs of {', '.join(missing)}; have {', '.join(names)}")
        return compare[0], compare[1]
    if "nsga2-seeded" in names and "nsga2" in names:
        return "nsga2-seeded", "nsga2"
    return (names[0], names[1]) if len(names) >= 2 else None


def _r(x: float, nd: int = 6) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def summarize(
    out: str | Path, meta: dict[str, Any], ref: np.ndarray, treatments: list[TreatmentData], compare
) -> dict[str, Any]:
    """summary.json: per treatment runs, hypervolume median and CI, near-complete energies,
    evaluations and runtime; pairwise tests of both indicators."""
    out = Path(out)
    per = {}
    for t in treatments:
        ci = median_ci(t.hv)
        # A run without a near-complete plan ranks below every run with one.
        nc = np.where(np.isnan(t.near_complete), np.inf, t.near_complete)
        best = np.array([r.objectives[:, 0].min() for r in t.runs if len(r.objectives)], dtype=float)
        per[t.name] = {
            "planner": t.planner,
            "params": t.params,
            "n_runs": len(t.runs),
            "hv": [_r(v) for v in t.hv],
            "hv_median": _r(ci.median),
            "hv_ci": [_r(ci.low), _r(ci.high)],
            "hv_ci_method": ci.method,
            "near_complete_energy": [_r(v) for v in t.near_complete],
            "near_complete_energy_median": _r(float(np.median(nc))),
            "near_complete_energy_min": _r(float(np.min(nc))),
            "near_complete_runs": int(np.isfinite(nc).sum()),
            "evaluations_median": _r(float(np.median([r.evaluations for r in t.runs])), 1),
            "runtime_median": _r(float(np.median([r.runtime_s for r in t.runs])), 3),
            "front_size_median": _r(float(np.median([int(r.nondominated.sum()) for r in t.runs])), 1),
            # Where the front's complete end stops: each run's lowest coverage score (the grid and the
            # hidden parts of a structure bound it; near-complete energies exist only where it is low).
            "best_coverage_score_median": _r(float(np.median(best))) if len(best) else None,
            "best_coverage_score_min": _r(float(np.min(best))) if len(best) else None,
            "runs": [os.path.relpath(r.path, out) for r in t.runs],
            # Which code made the runs, and how many each: a claim that a row is reproduced by some
            # commit can be checked against it.
            "commits": dict(sorted(Counter(r.commit for r in t.runs).items())),
        }
    pairs = _rounded(pairwise_tests({t.name: t.hv for t in treatments}))
    # Energies are compared only between treatments where every run has a near-complete plan.
    complete = {t.name: t.near_complete for t in treatments if np.isfinite(t.near_complete).all()}
    nc_pairs = _rounded(pairwise_tests(complete))
    structure = meta.get("structure") or {}
    return {
        "format": SUMMARY_FORMAT,
        "created": now_iso(),
        "experiment": str(out),
        "folders": meta.get("folders", [str(out)]),
        "structure": structure,
        "settings": meta.get("settings"),
        "reference_point": [_r(v) for v in ref],
        "confidence": 0.95,
        "treatments": per,
        "pairwise": pairs,
        "near_complete_score": NEAR_COMPLETE_SCORE,
        "near_complete_pairwise": nc_pairs,
        "compare": None if compare is None else {"a": compare[0], "b": compare[1]},
        "published": _published(structure.get("name"), ref, treatments),
        "published_samples": sample_levels(structure.get("name"), treatments),
    }


def sample_levels(name: str | None, treatments: list[TreatmentData]) -> list[dict[str, Any]]:
    """For each of the paper's sample plans on this structure, each treatment's cheapest plan at that
    coverage level (score rounding to at most the sample's): median over runs (a run without such a
    plan ranks worst, as for the near-complete energy), min, and how many runs have one."""
    rows = []
    for planner, samples in PUBLISHED_SAMPLES.get(name or "", {}).items():
        for score, energy in samples:
            ours = {}
            for t in treatments:
                e = np.array(
                    [near_complete_energy(r.objectives, score + SAMPLE_ROUNDING - 1e-9) for r in t.runs]
                )
                ranked = np.where(np.isnan(e), np.inf, e)
                ours[t.name] = {
                    "median": _r(float(np.median(ranked)), 3) if len(e) else None,
                    "min": _r(float(np.min(ranked)), 3) if len(e) else None,
                    "runs": int(np.isfinite(e).sum()),
                }
            rows.append({"planner": planner, "coverage_score": score, "energy": energy, "ours": ours})
    return rows


def _rounded(pairs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    for p in pairs:
        for k in ("u", "p_value", "a12", "median_diff"):
            p[k] = _r(p[k], 8)
        p["median_diff_ci"] = [_r(v, 8) for v in p["median_diff_ci"]]
    return pairs


def _published(name: str | None, ref: np.ndarray, treatments: list[TreatmentData]) -> dict[str, Any] | None:
    """The paper's medians for this structure, and ours recomputed at the paper's reference point
    (the only way the numbers can be set side by side)."""
    if name not in PUBLISHED_HV:
        return None
    nsga2, moead = PUBLISHED_HV[name]
    ours = {}
    for t in treatments:
        hv = [hypervolume(r.objectives, PUBLISHED_REF) for r in t.runs]
        ours[t.name] = _r(float(np.median(hv)))
    return {
        "hv_median_nsga2": nsga2,
        "hv_median_moead": moead,
        "reference_point": list(PUBLISHED_REF),
        "same_reference_point": bool(np.allclose(ref, PUBLISHED_REF)),
        "hv_median_at_published_reference": ours,
    }


# -- figures -----------------------------------------------------------------------------------------
def _color(i: int) -> str:
    return COLORS[i % len(COLORS)]


def _rgba(hex_color: str, alpha: float) -> str:
    h = hex_color.lstrip("#")
    return f"rgba({int(h[0:2], 16)},{int(h[2:4], 16)},{int(h[4:6], 16)},{alpha})"


def _axes(fig, ref: np.ndarray, **kw) -> None:
    fig.update_xaxes(title_text="coverage score (1 - covered fraction)", range=[0, ref[0]], **kw)
    fig.update_yaxes(title_text="energy", range=[0, ref[1]], **kw)


def figures(
    ref: np.ndarray, treatments: list[TreatmentData], compare, structure: str | None = None
) -> list[tuple[str, str, Any]]:
    """(id, title, plotly figure) for the report; `structure` names the paper's sample plans to draw."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    figs = []
    # final hypervolume: every run, median with CI
    fig = go.Figure()
    for i, t in enumerate(treatments):
        ci = median_ci(t.hv)
        fig.add_trace(
            go.Box(y=t.hv, name=t.name, boxpoints="all", jitter=0.4, marker_color=_color(i), showlegend=False)
        )
        fig.add_trace(
            go.Scatter(
                x=[t.name],
                y=[ci.median],
                mode="markers",
                marker={"color": "black", "symbol": "diamond", "size": 9},
                error_y={
                    "type": "data",
                    "symmetric": False,
                    "array": [ci.high - ci.median],
                    "arrayminus": [ci.median - ci.low],
                },
                name="median, 95% CI",
                showlegend=i == 0,
            )
        )
    fig.update_layout(yaxis_title="final hypervolume", height=420, margin={"t": 30})
    figs.append(("hv", "Final hypervolume per run (median with bootstrapped 95% CI)", fig))

    # hypervolume over evaluations
    fig = go.Figure()
    for i, t in enumerate(treatments):
        c = hv_curves(t)
        col = _color(i)
        fig.add_trace(
            go.Scatter(
                x=c["evaluations"],
                y=c["q3"],
                mode="lines",
                line={"width": 0},
                legendgroup=t.name,
                showlegend=False,
                hoverinfo="skip",
            )
        )
        fig.add_trace(
            go.Scatter(
                x=c["evaluations"],
                y=c["q1"],
                mode="lines",
                line={"width": 0},
                fill="tonexty",
                fillcolor=_rgba(col, 0.2),
                legendgroup=t.name,
                showlegend=False,
                hoverinfo="skip",
            )
        )
        fig.add_trace(
            go.Scatter(
                x=c["evaluations"],
                y=c["median"],
                mode="lines",
                line={"color": col},
                name=t.name,
                legendgroup=t.name,
            )
        )
    fig.update_layout(xaxis_title="real evaluations", yaxis_title="hypervolume", height=420, margin={"t": 30})
    figs.append(("hv-evals", "Hypervolume over evaluations (median, IQR band)", fig))

    # attainment surfaces
    cols = 2 if len(treatments) > 1 else 1
    rows = -(-len(treatments) // cols)
    fig = make_subplots(
        rows=rows,
        cols=cols,
        subplot_titles=[t.name for t in treatments],
        shared_xaxes=True,
        shared_yaxes=True,
    )
    dash = {"best": "dot", "median": "solid", "worst": "dash"}
    for i, t in enumerate(treatments):
        surf = attainment_surfaces(t.fronts())
        for name, s in surf.items():
            x, y = staircase(s, ref)
            fig.add_trace(
                go.Scatter(
                    x=x,
                    y=y,
                    mode="lines",
                    line={"color": _color(i), "dash": dash[name]},
                    name=f"{name}",
                    legendgroup=name,
                    showlegend=i == 0,
                ),
                row=i // cols + 1,
                col=i % cols + 1,
            )
    _axes(fig, ref)
    fig.update_layout(height=320 * rows + 60, margin={"t": 40})
    figs.append(("eaf", "Best / median / worst attainment surfaces", fig))

    # every treatment's median attainment surface on one plot, with the paper's sample plans
    fig = go.Figure()
    for i, t in enumerate(treatments):
        x, y = staircase(attainment_surfaces(t.fronts(), {"median": 50.0})["median"], ref)
        fig.add_trace(go.Scatter(x=x, y=y, mode="lines", line={"color": _color(i)}, name=f"{t.name} median"))
    symbols = ("diamond", "square", "star", "triangle-up")
    for k, (planner, samples) in enumerate(PUBLISHED_SAMPLES.get(structure or "", {}).items()):
        pts = np.array(samples, dtype=float)
        fig.add_trace(
            go.Scatter(
                x=pts[:, 0],
                y=pts[:, 1],
                mode="markers",
                marker={"symbol": symbols[k % len(symbols)], "size": 10, "color": "#000"},
                name=f"paper: {planner}",
            )
        )
    _axes(fig, ref)
    fig.update_layout(height=520, margin={"t": 30})
    title = "Median attainment surfaces of every treatment, and the paper's sample plans"
    figs.append(("medians", title, fig))

    # EAF difference
    if compare is not None:
        by = {t.name: t for t in treatments}
        a, b = by[compare[0]], by[compare[1]]
        rect, n = eaf_difference(a.fronts(), b.fronts())
        fig = make_subplots(
            rows=1, cols=2, shared_yaxes=True, subplot_titles=[f"{a.name} better", f"{b.name} better"]
        )
        bins = np.linspace(0, 1, 6)
        for side, sign, scale in ((1, 1.0, "Blues"), (2, -1.0, "Reds")):
            vals = rect[:, 4] * sign
            sel = rect[vals > 0]
            v = vals[vals > 0]
            for k in range(len(bins) - 1):
                m = (v > bins[k]) & (v <= bins[k + 1] + 1e-12)
                if not m.any():
                    continue
                xs, ys = [], []
                for x0, y0, x1, y1, _ in sel[m]:
                    x1, y1 = min(x1, ref[0]), min(y1, ref[1])
                    xs += [x0, x1, x1, x0, x0, None]
                    ys += [y0, y0, y1, y1, y0, None]
                import plotly.colors as pc

                color = pc.sample_colorscale(scale, [0.25 + 0.75 * (k + 1) / (len(bins) - 1)])[0]
                fig.add_trace(
                    go.Scatter(
                        x=xs,
                        y=ys,
                        mode="lines",
                        fill="toself",
                        fillcolor=color,
                        line={"width": 0},
                        hoverinfo="skip",
                        name=f"{(a if side == 1 else b).name} by {bins[k]:.1f}-{bins[k + 1]:.1f}",
                        legendgroup=f"d{side}{k}",
                        showlegend=True,
                    ),
                    row=1,
                    col=side,
                )
            for t, lc in ((a, "#08306b"), (b, "#67000d")):
                sx, sy = staircase(attainment_surfaces(t.fronts(), {"median": 50.0})["median"], ref)
                fig.add_trace(
                    go.Scatter(
                        x=sx,
                        y=sy,
                        mode="lines",
                        line={"color": lc, "width": 1},
                        name=f"{t.name} median",
                        showlegend=side == 1,
                    ),
                    row=1,
                    col=side,
                )
        _axes(fig, ref)
        fig.update_layout(height=460, margin={"t": 40})
        title = (
            f"EAF difference, {a.name} vs {b.name} ({n} runs each; shade = difference in fraction of runs)"
        )
        figs.append(("eafdiff", title, fig))

    # all plans
    fig = go.Figure()
    for i, t in enumerate(treatments):
        for nd, size, opacity in ((False, 4, 0.35), (True, 7, 0.9)):
            pts, text = [], []
            for r in t.runs:
                sel = r.nondominated == nd
                pts.append(r.objectives[sel])
                text += [f"{t.name} run {r.index} plan {j}" for j in np.nonzero(sel)[0]]
            p = np.vstack(pts) if pts else np.zeros((0, 2))
            fig.add_trace(
                go.Scatter(
                    x=p[:, 0],
                    y=p[:, 1],
                    mode="markers",
                    text=text,
                    hoverinfo="text+x+y",
                    marker={
                        "color": _color(i),
                        "size": size,
                        "opacity": opacity,
                        "symbol": "circle" if nd else "circle-open",
                    },
                    name=f"{t.name}{' (front)' if nd else ''}",
                    legendgroup=t.name,
                )
            )
    _axes(fig, ref)
    fig.update_layout(height=520, margin={"t": 30})
    figs.append(("plans", "Every plan of every run (filled: on its run's front)", fig))
    return figs


# -- HTML --------------------------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1150px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}td,th{border:1px solid #ccc;padding:3px 8px}
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}.sig{font-weight:bold}
.note{color:#666;font-size:13px}h2{margin-top:1.6em}
"""


def _table(header: list[str], rows: list[list[Any]], classes: list[list[str]] | None = None) -> str:
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    for i, row in enumerate(rows):
        cells = []
        for j, v in enumerate(row):
            cls = "num" if isinstance(v, int | float) else ""
            if classes:
                cls += " " + classes[i][j]
            text = f"{v:.4g}" if isinstance(v, float) else str(v)
            cells.append(f'<td class="{cls.strip()}">{html.escape(text)}</td>')
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(out) + "</table>"


def _pairwise_table(pairs: list[dict[str, Any]], a12_label: str, note: str) -> str:
    """Mann-Whitney p, A12 and the median difference with its CI, one row per pair."""
    rows, classes = [], []
    for p in pairs:
        pv = p["p_value"]
        rows.append(
            [
                p["a"],
                p["b"],
                _or_na(pv),
                _or_na(p["a12"]),
                p["magnitude"],
                _or_na(p["median_diff"]),
                _interval(p["median_diff_ci"]),
            ]
        )
        classes.append(["", "", "sig" if pv is not None and pv < 0.05 else "", "", "", "", ""])
    header = ["A", "B", "Mann-Whitney p (two-sided)", a12_label, "effect", "median A - B", "95% CI"]
    return _table(header, rows, classes) + (
        f"<p class='note'>Bold: p &lt; 0.05, uncorrected for multiple comparisons. {html.escape(note)}</p>"
    )


def _or_na(v: Any) -> Any:
    return "n/a" if v is None else v


def _interval(ci) -> str:
    lo, hi = ci
    return "n/a" if lo is None or hi is None else f"[{lo:.4g}, {hi:.4g}]"


def render_html(summary: dict[str, Any], figs: list[tuple[str, str, Any]]) -> str:
    """The report page; the first figure carries plotly.js, the others reuse it."""
    s = summary
    st = s.get("structure") or {}
    name = html.escape(str(st.get("name", "?")))
    rp = s["reference_point"]
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>mocpp report: {name}</title><style>{CSS}</style></head><body>",
        f"<h1>Experiment on {name}</h1>",
        f"<p class='note'>{html.escape(s['experiment'])} &middot; {st.get('triangles', '?')} triangles "
        f"&middot; reference point ({rp[0]}, {rp[1]}) shared by every treatment "
        f"&middot; created {s['created']}</p>",
        "<h2>Final hypervolume</h2>",
    ]
    rows = []
    for name, t in s["treatments"].items():
        lo, hi = t["hv_ci"]
        rows.append(
            [
                name,
                t["n_runs"],
                t["hv_median"],
                _interval((lo, hi)),
                _or_na(t["near_complete_energy_median"]),
                _or_na(t["near_complete_energy_min"]),
                f"{t['near_complete_runs']}/{t['n_runs']}",
                t["evaluations_median"],
                t["runtime_median"],
                t["front_size_median"],
                f"{_or_na(t['best_coverage_score_min'])}, {_or_na(t['best_coverage_score_median'])}",
            ]
        )
    parts.append(
        _table(
            [
                "treatment",
                "runs",
                "HV median",
                "95% CI (bootstrap)",
                f"near-complete energy (median; score <= {s['near_complete_score']})",
                "near-complete energy (min)",
                "runs with one",
                "evaluations (median)",
                "runtime s (median)",
                "front size (median)",
                "lowest coverage score (min, median)",
            ],
            rows,
        )
    )
    if s["pairwise"]:
        parts.append("<h2>Pairwise tests (final hypervolume)</h2>")
        parts.append(_pairwise_table(s["pairwise"], "A12 = P(HV_A > HV_B)", "A12 above 0.5 favours A."))
    if s["near_complete_pairwise"]:
        parts.append("<h2>Pairwise tests (near-complete energy)</h2>")
        parts.append(
            _pairwise_table(
                s["near_complete_pairwise"],
                "A12 = P(E_A > E_B)",
                "A12 below 0.5 favours A (lower energy). Only treatments where every run has a "
                "near-complete plan.",
            )
        )
    pub = s.get("published")
    if pub:
        same = "same" if pub["same_reference_point"] else "a different"
        parts.append(
            f"<p class='note'>Published median hypervolume (20 runs, reference point "
            f"({pub['reference_point'][0]}, {pub['reference_point'][1]})): NSGA-II {pub['hv_median_nsga2']}, "
            f"MOEA/D {pub['hv_median_moead']}. This experiment uses {same} reference point; "
            "its medians at the published point: "
            + html.escape(
                ", ".join(f"{k} {v:.4g}" for k, v in pub["hv_median_at_published_reference"].items())
            )
            + ".</p>"
        )
    if s.get("published_samples"):
        parts.append("<h2>Cheapest plans at the paper's sample coverage levels</h2>")
        names = list(s["treatments"])
        rows = []
        for row in s["published_samples"]:
            cells = [row["planner"], row["coverage_score"], row["energy"]]
            for n in names:
                o = row["ours"][n]
                said = f"{_or_na(o['median'])} (min {o['min']}; {o['runs']})"
                cells.append("none" if o["runs"] == 0 else said)
            rows.append(cells)
        parts.append(_table(["paper's plan", "coverage score", "energy", *names], rows))
        parts.append(
            "<p class='note'>Per treatment: the energy of each run's cheapest plan whose coverage score "
            "rounds to at most the paper's (median over runs, a run without one ranked worst; min; runs "
            "with one).</p>"
        )
    for k, (fid, title, fig) in enumerate(figs):
        parts.append(f"<h2 id='{fid}'>{html.escape(title)}</h2>")
        parts.append(fig.to_html(full_html=False, include_plotlyjs=(k == 0), div_id=f"fig-{fid}"))
    parts.append("</body></html>")
    return "\n".join(parts)


def _md_table(header: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out + [""]


def _g(x: Any, fmt: str = ".4g") -> str:
    return "n/a" if x is None else format(x, fmt)


def render_markdown(summary: dict[str, Any]) -> str:
    """The report's tables as Markdown, for a docs page that sets them beside the paper's numbers
    (pasted or included as generated, so no figure there is typed by hand)."""
    s = summary
    st = s.get("structure") or {}
    rp = s["reference_point"]
    pub = s.get("published") or {}
    at_pub = pub.get("hv_median_at_published_reference") or {}
    lines = [
        f"Structure {st.get('name', '?')} ({st.get('triangles', '?')} triangles); reference point "
        f"({rp[0]}, {rp[1]}) for every treatment; medians with {int(100 * s['confidence'])} % bootstrap "
        f"(BCa) CIs; near-complete = cheapest plan with coverage score <= {s['near_complete_score']}.",
        "",
    ]
    rows = []
    for name, t in s["treatments"].items():
        lo, hi = t["hv_ci"]
        nc = t["near_complete_energy_median"]
        nc_min = t["near_complete_energy_min"]
        rows.append(
            [
                f"`{name}`",
                t["n_runs"],
                f"{_g(t['hv_median'])} [{_g(lo)}, {_g(hi)}]",
                _g(at_pub.get(name)),
                f"{'none' if nc is None else _g(nc)} ({'-' if nc_min is None else _g(nc_min)}; "
                f"{t['near_complete_runs']}/{t['n_runs']})",
                _g(t["front_size_median"], "g"),
                f"{_g(t.get('best_coverage_score_min'))}, {_g(t.get('best_coverage_score_median'))}",
                _g(t["runtime_median"], ".1f"),
            ]
        )
    header = ["treatment", "runs", "HV median [95 % CI]"]
    header += [f"HV median at the paper's ({PUBLISHED_REF[0]}, {PUBLISHED_REF[1]:g})"]
    header += ["near-complete energy median (min; runs with one)", "front size"]
    header += ["lowest coverage score (min, median)", "runtime s"]
    lines += _md_table(header, rows)
    if pub:
        lines += [
            f"Paper (20 runs, at ({PUBLISHED_REF[0]}, {PUBLISHED_REF[1]:g})): "
            f"NSGA-II {pub['hv_median_nsga2']}, MOEA/D {pub['hv_median_moead']}.",
            "",
        ]
    pairs = [
        [
            f"`{p['a']}`",
            f"`{p['b']}`",
            _g(p["p_value"], ".2g"),
            _g(p["a12"], ".2f"),
            p["magnitude"],
            f"{_g(p['median_diff'])} [{_g(p['median_diff_ci'][0])}, {_g(p['median_diff_ci'][1])}]",
        ]
        for p in s["pairwise"]
    ]
    if pairs:
        lines += ["Final hypervolume, pairwise (Mann-Whitney U, two-sided; A12 = P(HV_A > HV_B)):", ""]
        lines += _md_table(["A", "B", "p", "A12", "effect", "median difference [95 % CI]"], pairs)
    if s.get("published_samples"):
        names = list(s["treatments"])
        rows = []
        for row in s["published_samples"]:
            cells = [row["planner"], f"({row['coverage_score']}, {row['energy']})"]
            for n in names:
                o = row["ours"][n]
                cells.append("none" if o["runs"] == 0 else f"{_g(o['median'])} ({_g(o['min'])}; {o['runs']})")
            rows.append(cells)
        lines += [
            "Cheapest plan at each of the paper's sample coverage levels (score rounding to at most the "
            "paper's): median energy over runs (min; runs with one); 'n/a' when fewer than half the runs "
            "reach it:",
            "",
        ]
        lines += _md_table(["paper's plan", "(coverage score, energy)", *[f"`{n}`" for n in names]], rows)
    return "\n".join(lines)


def _write_pngs(out: Path, figs) -> list[Path]:
    """PNGs beside the report when plotly's image export works here (kaleido), else none."""
    try:
        import kaleido  # noqa: F401
    except ImportError:
        return []
    written = []
    for fid, _, fig in figs:
        path = out / "figures" / f"{fid}.png"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.write_image(str(path), width=1100, height=fig.layout.height or 500)
        except Exception:  # no browser for kaleido, etc.: the HTML still has every figure
            return written
        written.append(path)
    return written


def build_report(
    out: str | Path,
    html_path: str | Path | None = None,
    compare: list[str] | None = None,
    pngs: bool = True,
    markdown_path: str | Path | None = None,
    more: Sequence[str | Path] = (),
    reference: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Write DIR/summary.json and the HTML report (default DIR/report.html), and the tables as
    Markdown when `markdown_path` is given; returns the summary. `more`: later phases' folders,
    reported with DIR's runs, at `reference` when given (`load`)."""
    out = Path(out)
    meta, ref, treatments = load(out, more, reference)
    pair = choose_compare([t.name for t in treatments], compare)
    summary = summarize(out, meta, ref, treatments, pair)
    figs = figures(ref, treatments, pair, (meta.get("structure") or {}).get("name"))
    html_path = Path(html_path) if html_path else out / "report.html"
    summary["report"] = str(html_path)
    summary["figures"] = [str(p) for p in (_write_pngs(out, figs) if pngs else [])]
    write_text_atomic(html_path, render_html(summary, figs))
    write_json_atomic(out / "summary.json", summary)
    if markdown_path is not None:
        write_text_atomic(markdown_path, render_markdown(summary))
    return summary
