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


def _customdata(key: str, uids: list[str], obj: np.ndarray) -> list[list[Any]]:
    return [[key, u, round(float(c), 6), round(float(e), 6)] for u, (c, e) in zip(uids, obj)]


def run_traces(entry: RunEntry) -> list[go.Scatter]:
    """Front (line + markers) and population (faint markers) of one run; points carry their plan's uid."""
    label = f"{entry.planner}{' seeded' if entry.params.get('seeded') else ''} · {entry.key[-6:]}"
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


def front_figure(state: WorkbenchState) -> tuple[go.Figure, list[str]]:
    """The chart of every comparable run, and the keys of the runs drawn.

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
    fig.update_layout(
        margin={"l": 50, "r": 10, "t": 10, "b": 40},
        hovermode="closest",
        clickmode="event",
        xaxis={"title": {"text": "coverage score (0 = complete)"}, "range": [-0.03, 1.03]},
        yaxis={"title": {"text": "energy"}, "rangemode": "tozero"},
        legend={"orientation": "h", "y": -0.25, "font": {"size": 10}},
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
                    fig, keys = front_figure(self.state)
                    self.publish(fig, keys)
                    self.sent += 1
                except Exception:  # noqa: BLE001 - keep publishing later updates
                    import traceback

                    traceback.print_exc()
            self._stop.wait(max(0.05, self.interval - (time.monotonic() - t0)))
