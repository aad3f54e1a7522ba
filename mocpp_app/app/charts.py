"""The front chart (coverage score vs energy) and the throttle that re-sends it.

viser re-sends a plotly figure whole on every change, so the publisher sends at most once per
`interval` and only when the state's version changed; the figure holds only fronts, populations
and the selected point. Every point carries customdata [run key, plan uid or "", coverage,
energy] so the click bridge says exactly which plan of which run was hit (a uid names the same plan
through every front update and in the final run file; "" = no plan known there: pick the nearest).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import plotly.graph_objects as go

from mocpp_app.app.state import RunEntry, WorkbenchState

# Short names for the chart legend and the tables (the dropdown and status say controls.PLANNER_WORDS).
PLANNER_NAMES = {
    "nsga2": "NSGA-II",
    "moead": "MOEA/D",
    "circling": "circling sweeps",
    "sampling": "sampling + tour IP",
    "refine": "refined",
}


def _customdata(key: str, uids: list[str], obj: np.ndarray) -> list[list[Any]]:
    return [[key, u, round(float(c), 6), round(float(e), 6)] for u, (c, e) in zip(uids, obj)]


def run_traces(entry: RunEntry) -> list[go.Scatter]:
    """Front (line + markers) and population (faint markers) of one run; points carry their plan's uid."""
    label = run_label(entry)
    plans = entry.plans()
    if entry.active and entry.live:
        order = sorted(range(len(entry.live)), key=lambda i: entry.live[i].objectives)
        front = np.array([entry.live[i].objectives for i in order], float).reshape(-1, 2)
        front_uids = [entry.live_uids[i] for i in order]
        pop = np.asarray(entry.population, float).reshape(-1, 2)
        pop_uids = [""] * len(pop)  # population points without plans: a click picks the nearest plan
    elif plans and not entry.active:
        front_plans = sorted(entry.front_plans(), key=lambda p: (p["coverage_score"], p["energy"]))
        front = np.array([[p["coverage_score"], p["energy"]] for p in front_plans], float).reshape(-1, 2)
        front_uids = [entry.uid_of(p) for p in front_plans]
        rest = [p for p in plans if not p.get("nondominated")]
        pop = np.array([[p["coverage_score"], p["energy"]] for p in rest], float).reshape(-1, 2)
        pop_uids = [entry.uid_of(p) for p in rest]
    else:
        front = np.asarray(entry.front, float).reshape(-1, 2)
        order = np.lexsort((front[:, 1], front[:, 0])) if len(front) else np.zeros(0, int)
        front = front[order]
        front_uids = [""] * len(front)
        pop = np.asarray(entry.population, float).reshape(-1, 2)
        pop_uids = [""] * len(pop)
    for arr in (front, pop):
        if not np.isfinite(arr).all():
            raise ValueError("non-finite objectives")
    return [
        go.Scatter(
            x=pop[:, 0].tolist(),  # plain lists: no binary-encoded arrays in the page
            y=pop[:, 1].tolist(),
            mode="markers",
            name=f"{label} population",
            legendgroup=entry.key,
            showlegend=False,
            marker={"color": entry.colour, "size": 6, "opacity": 0.3},
            customdata=_customdata(entry.key, pop_uids, pop),
            hovertemplate="coverage %{x:.3f}<br>energy %{y:.1f}<extra></extra>",
        ),
        go.Scatter(
            x=front[:, 0].tolist(),
            y=front[:, 1].tolist(),
            mode="lines+markers",
            name=label,
            legendgroup=entry.key,
            line={"color": entry.colour, "shape": "hv", "width": 1.5},
            marker={"color": entry.colour, "size": 9},
            customdata=_customdata(entry.key, front_uids, front),
            hovertemplate="coverage %{x:.3f}<br>energy %{y:.1f}<extra>click to inspect</extra>",
        ),
    ]


NEAR_COMPLETE_SPAN = 0.1  # the near-complete zoom shows coverage scores up to the best + this


def near_complete_ranges(traces: list[go.Scatter]) -> tuple[list[float], list[float]] | None:
    """Axis ranges of the near-complete corner: coverage scores from the best shown to the best +
    NEAR_COMPLETE_SPAN, energies up to the dearest front plan there (None when nothing is drawn)."""
    xs, ys = [], []
    for t in traces:
        if t.mode == "lines+markers" and t.x:
            xs.extend(t.x)
            ys.extend(t.y)
    if not xs:
        return None
    x, y = np.asarray(xs, float), np.asarray(ys, float)
    lo = float(x.min())
    hi = lo + NEAR_COMPLETE_SPAN
    inside = y[x <= hi]
    top = float(inside.max()) if len(inside) else float(y.max())
    pad_x = 0.04 * NEAR_COMPLETE_SPAN
    return [lo - pad_x, hi + pad_x], [max(0.0, float(inside.min()) * 0.9) if len(inside) else 0.0, top * 1.06]


def run_label(entry: RunEntry) -> str:
    """What the legend and the tables call a run: planner (plain words) and the tail of its id."""
    seeded = " seeded" if entry.params.get("seeded") else ""
    return f"{PLANNER_NAMES.get(entry.planner, entry.planner)}{seeded} · {entry.key[-6:]}"


def front_figure(state: WorkbenchState, zoom: str = "all") -> tuple[go.Figure, list[str]]:
    """The chart of every comparable run, and the keys of the runs drawn; `zoom` "near" shows the
    near-complete corner (where the plans worth flying are), "all" the whole front.

    A run whose data cannot be drawn is left out (its error says why), never the whole chart."""
    runs = state.comparable()
    traces: list[go.Scatter] = []
    keys: list[str] = []
    with state.lock:
        for entry in runs:
            try:
                traces.extend(run_traces(entry))
                keys.append(entry.key)
            except Exception as exc:  # noqa: BLE001 - one bad entry must not freeze the chart
                entry.error = entry.error or f"not drawn: {type(exc).__name__}: {exc}".splitlines()[0][:200]
        sel = state.selection
        if sel is not None and sel.run_key in keys:
            traces.append(
                go.Scatter(
                    x=[sel.plan["coverage_score"]],
                    y=[sel.plan["energy"]],
                    mode="markers",
                    name="selected",
                    showlegend=False,
                    hoverinfo="skip",
                    marker={
                        "symbol": "star",
                        "size": 18,
                        "color": "#ffd400",
                        "line": {"color": "#000", "width": 1},
                    },
                )
            )
    fig = go.Figure(traces)
    xrange, yaxis = [-0.03, 1.03], {"rangemode": "tozero", "autorange": True}
    ranges = near_complete_ranges(traces) if zoom == "near" else None
    if ranges is not None:
        xrange, yaxis = ranges[0], {"range": ranges[1], "autorange": False}
    fig.update_layout(
        # The legend sits above the plot area (never over an axis or its title).
        margin={"l": 56, "r": 12, "t": 34 + 18 * max(0, (len(keys) - 1) // 2), "b": 44},
        hovermode="closest",
        clickmode="event",
        xaxis={"title": {"text": "coverage score (0 = complete)"}, "range": xrange},
        yaxis={"title": {"text": "energy"}, **yaxis},
        legend={"orientation": "h", "x": 0, "y": 1.0, "yanchor": "bottom", "font": {"size": 11}},
        showlegend=bool(keys),
        paper_bgcolor="white",
        plot_bgcolor="#f4f5f7",
    )
    return fig, keys


class ChartPublisher:
    """Re-sends the figure at most every `interval` seconds, only when the state changed."""

    def __init__(
        self,
        state: WorkbenchState,
        publish: Callable[[go.Figure, list[str]], None],
        interval: float = 0.5,
    ) -> None:
        self.state = state
        self.publish = publish
        self.interval = interval
        self.sent = 0  # figures sent (tests check streaming)
        self.zoom = "all"  # "all" | "near" (the near-complete corner)
        self._seen = -1
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="chart-publisher", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            version = self.state.version
            if version != self._seen:
                self._seen = version
                try:
                    fig, keys = front_figure(self.state, self.zoom)
                    self.publish(fig, keys)
                    self.sent += 1
                except Exception:  # noqa: BLE001 - keep publishing later updates
                    import traceback

                    traceback.print_exc()
            self._stop.wait(max(0.05, self.interval - (time.monotonic() - t0)))
