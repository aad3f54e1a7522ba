"""The front panel, docked left: the Pareto front chart (zoom, click to fly a plan) and the comparison
table of every run on the structure shown, all at one reference point."""

from __future__ import annotations

from typing import Any

import numpy as np
import plotly.graph_objects as go
import viser

from mocpp_app.app.charts import PLANNER_NAMES
from mocpp_app.app.words import md_escape

FRONT_WIDTH = 460  # px of the docked front panel
ZOOMS = {"whole front": "all", "near-complete corner": "near"}


class ComparePanel:
    """The chart and the comparison table. `bench` is the Workbench (its state and chart publisher).

    The chart is what the product is about, so it gets FRONT_WIDTH px instead of a corner of the
    controls. `keys` are the runs drawn on the chart now (a click naming another run is ignored)."""

    def __init__(self, bench: Any, gui: viser.GuiApi) -> None:
        self.bench = bench
        self.state = bench.state
        self.keys: list[str] = []
        self.front_panel = gui.add_panel()
        with self.front_panel.add_tab("Pareto front", viser.Icon.CHART_DOTS):
            self.zoom_bg = gui.add_button_group(
                "zoom",
                list(ZOOMS),
                hint="whole front, or the near-complete corner (coverage score near 0) where the plans "
                "worth flying are",
            )
            self.zoom_bg.on_click(self._on_zoom)
            self.chart = gui.add_plotly(go.Figure(), aspect=0.7, config={"displayModeBar": False})
            gui.add_markdown("<small>click a point to fly that plan; ← → step along the front</small>")
            self.compare_md = gui.add_markdown("no runs yet")
        self.front_panel.dock_left()
        self.front_panel.set_width(FRONT_WIDTH)

    def _on_zoom(self, event: Any) -> None:
        self.bench.publisher.zoom = ZOOMS.get(event.target.value, "all")
        self.state._bump()

    def show_chart(self, fig: go.Figure, keys: list[str]) -> None:
        self.keys = keys
        self.chart.figure = fig

    def update_compare(self) -> None:
        """One row per run of this structure, all at one reference point (said under the table);
        runs made with other model settings are marked †, with the settings that differ."""
        rows, ref = self.state.comparison_rows()
        if not rows:
            self.compare_md.content = "no runs on this structure yet"
            return
        best = min((r["best_coverage"] for r in rows if r["best_coverage"] is not None), default=None)
        near = None if best is None else round(best + 0.01, 4)
        lines = [
            f"| run | front | HV | best cov. | cheapest ≤ {near if near is not None else '–'} | evals | s |",
            "|---|---|---|---|---|---|---|",
        ]
        notes = []
        for r in rows:
            pts = np.asarray(r["front_points"], float).reshape(-1, 2)
            ok = pts[:, 0] <= near if near is not None else np.zeros(len(pts), bool)
            cheap = pts[ok, 1].min() if ok.any() else None
            mark = ""
            if r["settings_differ"]:
                mark = " †"
                notes.append(f"† `{r['key'][-6:]}`: other model settings ({', '.join(r['settings_differ'])})")
            planner = PLANNER_NAMES.get(r["planner"], r["planner"]) + (" seeded" if r["seeded"] else "")
            status = "" if r["status"] in ("finished", "reopened") else f" ({r['status']})"
            bc = "–" if r["best_coverage"] is None else f"{r['best_coverage']:.3f}"
            lines.append(
                f"| <span style='color:{r['colour']}'>●</span> {md_escape(planner)}{status} "
                f"`{r['key'][-6:]}`{mark} | {r['front']} | {r['hypervolume']:.2f} | {bc} "
                f"| {'–' if cheap is None else f'{cheap:.1f}'} | {r['evaluations']} | {r['runtime_s']:.0f} |"
            )
        lines.append(
            f"\nAll hypervolumes (HV) at one reference point: coverage score {ref[0]:.3g}, energy "
            f"{ref[1]:.4g} (hypervolume reference point). cov. = coverage score (0 = complete)."
        )
        lines += [f"  \n{n}" for n in notes]
        self.compare_md.content = "\n".join(lines)
