"""The Run tab: planner, its parameters and seed, Start (once per press) and Stop (the run named on it),
and the shown run's progress."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import viser

from mocpp_app.app.charts import PLANNER_NAMES
from mocpp_app.app.controls import PlannerControls, planner_label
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
        # The dropdown shows the operator's names; what reaches the planner is the registered name.
        # Ordered by registered name, so the page does not depend on which module was imported first.
        self.planner_names = {planner_label(n, cls): n for n, cls in sorted(planners.items())}
        labels = list(self.planner_names) or ["(none)"]
        self.planner_dd = gui.add_dropdown(
            "planner",
            labels,
            initial_value=labels[0],
            hint="how plans are searched: evolutionary (NSGA-II, MOEA/D) trade coverage against energy "
            "over generations; circling sweeps fly rings around the structure; sampling + tour IP "
            "builds one plan per coverage target",
        )
        self.planner_dd.on_update(lambda _e: self.planner_controls.show(self.planner_name()))
        self.planner_controls = PlannerControls(gui, planners)
        self.planner_controls.show(self.planner_name())
        self.seed_in = gui.add_number(
            "random seed",
            0,
            min=0,
            step=1,
            hint="the same seed with the same settings gives the same run. CLI: --seed",
        )
        self.start_btn = gui.add_button(
            "Start",
            color="green",
            icon=viser.Icon.PLAYER_PLAY,
            hint="start a run with the planner and values shown now (one run per press)",
        )
        self.start_btn.on_click(self._on_start)
        self.stop_btn = gui.add_button(
            "Stop",
            color="red",
            icon=viser.Icon.PLAYER_STOP,
            disabled=True,
            hint="stop the run named on the button; it keeps the plans found so far",
        )
        self.stop_btn.on_click(self._on_stop)
        self.progress = gui.add_progress_bar(0.0, animated=False)
        self.run_md = gui.add_markdown("no run yet")
        gui.add_markdown(SHARED_NOTE)

    def planner_name(self) -> str:
        """The registered name of the planner the dropdown shows (a script may also set the name)."""
        value = self.planner_dd.value
        return self.planner_names.get(value, value)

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
        name = self.planner_name()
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
            self.run_md.content = f"started **{planner_label(entry.planner)}** run `{entry.key}`"
        finally:
            # The guard runs from when the start is done, not from the press: on a loaded host the
            # start job can take longer than the guard, and a double click's second press (sent
            # before the page learnt Start is disabled) may only be handled after it.
            self._last_start = time.monotonic()
            self._start_pending = False
            timer = threading.Timer(START_GUARD_S, self._enable_start)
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
            restarts, proxy = list(shown.restarts), shown.proxy
            extra = dict((shown.run or {}).get("extra") or {})
        pct = run_percent(status, frac)
        self.progress.value = pct
        self.progress.animated = bool(shown.active)
        others = len(running) - (1 if shown.active else 0)
        text = (
            f"**{PLANNER_NAMES.get(shown.planner, shown.planner)}** `{shown.key}` — "
            + progress_words(status, pct, frac, elapsed, gen, shown.params, ev)
            + (f" (started by browser {who})" if who is not None else "")
            + f"  \n{md_escape(params)}  \n"
            f"generation {gen} · evaluations {ev} · hypervolume {hv:.3f} (at this run's own reference point)"
            f" · front {nfront} · {elapsed:.1f} s"
        )
        if proxy:
            text += f"  \n{md_escape(proxy)}" + proxy_outcome(extra)
        if restarts:
            text += f"  \n<span style='color:#b26a00'>{restart_words(restarts)}</span>"
        stopped_by = extra.get("stopped_by")
        if stopped_by:
            text += f"  \n<span style='color:#c62828'>stopped: {md_escape(str(stopped_by)[:200])}</span>"
        if others > 0:
            text += f"  \n{others} other run(s) running (select one of their plans to show and stop it)"
        if err:
            text += f"  \n<span style='color:#c62828'>{md_escape(err)}</span>"
        self.run_md.content = text


def run_percent(status: str, frac: float | None) -> float:
    """The progress bar's percent: a finished run is 100, a stopped one never is (it shows where it
    stopped, below 100), a running one what its budget says so far."""
    if status in ("finished", "reopened"):
        return 100.0 if frac is None else max(0.0, min(100.0, 100.0 * frac))
    if frac is None:
        return 0.0
    return max(0.0, min(99.0, 100.0 * frac))


def restart_words(reasons: list[str]) -> str:
    """ "coverage workers restarted 2 times; last: worker 1234 exited with code -9 ..."."""
    last = md_escape(reasons[-1].split("; restarted")[0][:200])
    times = "once" if len(reasons) == 1 else f"{len(reasons)} times"
    return f"⚠ coverage workers restarted {times} (lost pieces redone); last: {last}"


def proxy_outcome(extra: dict[str, Any]) -> str:
    """What re-scoring the front on the full mesh found (run file's extra.proxy), or ""."""
    report = extra.get("proxy")
    if not isinstance(report, dict) or "worst_abs_difference" not in report:
        return ""
    try:
        worst = float(report["worst_abs_difference"])
    except (TypeError, ValueError):
        return ""
    return f"; re-scored: worst coverage-score difference proxy vs full {worst:.4f}"
