"""The Run tab: planner, its parameters and seed, Start (once per press) and Stop (the run named on it),
and the shown run's progress."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import viser

from mocpp_app.app.charts import PLANNER_NAMES
from mocpp_app.app.controls import PlannerControls
from mocpp_app.app.state import START_GUARD_S, RunEntry
from mocpp_app.app.words import md_escape, progress_words
from mocpp_app.errors import MocppError

SHARED_NOTE = (
    "<small>Shared panel: every browser on this server sees and edits the same controls, runs and "
    "selection. Start uses the values shown when it is pressed (once per press); each run keeps its "
    "own parameters, shown with it; Stop stops only the run named on it.</small>"
)


class RunPanel:
    """The Run tab's controls and callbacks. `bench` is the Workbench (its state and executor)."""

    def __init__(self, bench: Any, gui: viser.GuiApi) -> None:
        self.bench = bench
        self.state = bench.state
        self._start_pending = False
        self._last_start = 0.0
        self._stop_key: str | None = None
        planners = self.state.planners()
        names = list(planners) or ["(none)"]
        self.planner_dd = gui.add_dropdown("planner", names, initial_value=names[0])
        self.planner_dd.on_update(lambda _e: self.planner_controls.show(self.planner_dd.value))
        self.planner_controls = PlannerControls(gui, planners)
        self.planner_controls.show(names[0])
        self.seed_in = gui.add_number("random seed", 0, min=0, step=1, hint="same seed, same run")
        self.start_btn = gui.add_button("Start", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.start_btn.on_click(self._on_start)
        self.stop_btn = gui.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP, disabled=True)
        self.stop_btn.on_click(self._on_stop)
        self.progress = gui.add_progress_bar(0.0, animated=False)
        self.run_md = gui.add_markdown("no run yet")
        gui.add_markdown(SHARED_NOTE)

    async def _on_start(self, event: Any) -> None:
        """Runs in viser's event loop, so two presses are handled one after the other: the first
        disables Start and snapshots the controls; one arriving while a start is pending or within
        START_GUARD_S of the last accepted one (a double click) is ignored."""
        now = time.monotonic()
        if self._start_pending or now - self._last_start < START_GUARD_S:
            return
        self._start_pending = True
        self._last_start = now
        self.start_btn.disabled = True
        name = self.planner_dd.value
        client = getattr(event, "client_id", None)
        try:
            params = self.planner_controls.values(name)
            seed = self.seed_in.value
        except Exception as exc:  # noqa: BLE001 - a planner the controls do not know
            self._start_pending = False
            self.start_btn.disabled = False
            self.state.set_error(f"cannot start: {exc}".splitlines()[0])
            return
        await asyncio.get_running_loop().run_in_executor(
            self.bench.executor, self._start_job, name, params, seed, client
        )

    def _start_job(self, name: str, params: dict[str, Any], seed: Any, client: int | None) -> None:
        try:
            entry = self.state.start_run(name, params, seed, client=client)
        except MocppError as exc:
            self.state.set_error(str(exc))
        else:
            self.state.set_error("")
            self.run_md.content = f"started **{entry.planner}** run `{entry.key}`"
        finally:
            self._start_pending = False
            rest = max(0.0, START_GUARD_S - (time.monotonic() - self._last_start))
            timer = threading.Timer(rest, self._enable_start)
            timer.daemon = True
            timer.start()

    def _enable_start(self) -> None:
        if not self._start_pending:
            self.start_btn.disabled = False

    def _on_stop(self, event: Any) -> None:
        """Stop the run named on the button (the run the Run tab shows), no other."""
        key = self._stop_key
        if key is not None and self.state.stop_run(key):
            self.run_md.content = f"stopping `{key}`…"

    def update(self, shown: RunEntry | None) -> None:
        """The shown run's progress and the Stop button's name (the publisher's tick)."""
        running = self.state.running()
        if shown is not None and shown.active:
            self._stop_key = shown.key
            label = f"Stop {shown.key[-6:]}"
        else:
            self._stop_key, label = None, "Stop"
        if self.stop_btn.label != label:
            self.stop_btn.label = label
        self.stop_btn.disabled = self._stop_key is None
        if shown is None:
            return
        with self.state.lock:
            hv, gen, ev = shown.hypervolume, shown.generation, shown.evaluations
            frac, status, err, elapsed = shown.fraction, shown.status, shown.error, shown.elapsed_s
            nfront, who, params = len(shown.front), shown.started_by, shown.describe()
        pct = 100.0 * (frac if frac is not None else (0.0 if shown.active else 1.0))
        self.progress.value = float(pct)
        self.progress.animated = bool(shown.active)
        others = len(running) - (1 if shown.active else 0)
        text = (
            f"**{PLANNER_NAMES.get(shown.planner, shown.planner)}** `{shown.key}` — "
            + progress_words(status, pct, frac, elapsed, gen, shown.params)
            + (f" (started by browser {who})" if who is not None else "")
            + f"  \n{md_escape(params)}  \n"
            f"generation {gen} · evaluations {ev} · hypervolume {hv:.3f} (at this run's own reference point)"
            f" · front {nfront} · {elapsed:.1f} s"
        )
        if others > 0:
            text += f"  \n{others} other run(s) running (select one of their plans to show and stop it)"
        if err:
            text += f"  \n<span style='color:#c62828'>{md_escape(err)}</span>"
        self.run_md.content = text
