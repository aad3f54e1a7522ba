"""The Inspect folder: choosing a plan (chart click, slider, arrow keys, step buttons), drawing it with
its coverage (or its best GSD), saying its scores, flying it with what its cameras see
(playback.py, camera_panel.py), downloading it or its run, and refining it."""

from __future__ import annotations

import json
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from mocpp_app.app.camera_panel import CameraPanel
from mocpp_app.app.colouring import COLOUR_BY, bin_colours, face_colours, gsd_legend, gsd_scale
from mocpp_app.app.playback import Playback
from mocpp_app.app.state import Selection
from mocpp_app.app.words import md_escape
from mocpp_app.coverage.snapshots import SnapshotTrack, plan_track
from mocpp_app.errors import MocppError

PROMPT = "click a point of the front (or use the slider / arrow keys)"


class InspectPanel:
    """The Inspect folder's controls and the selection jobs. `bench` is the Workbench (state, scene,
    executor, _guarded, the mission panel and the front panel's chart keys).

    `shown` is (run key, uid) of the plan drawn and described now: what Download and Refine act on."""

    def __init__(self, bench: Any, gui: viser.GuiApi) -> None:
        self.bench = bench
        self.state = bench.state
        self.shown: tuple[str, str] | None = None
        self._shown_text = ""
        self._select_lock = threading.Lock()
        self.last_selection_ms: float | None = None
        self.drawn_seq = 0  # the selection whose plan, flight and colouring are all set up (tests)
        # Counted from 1, as the text says it ("front plan k of n"); ids are the run file's own.
        self.step_slider = gui.add_slider(
            "front plan",
            min=1,
            max=2,
            step=1,
            initial_value=1,
            hint="the shown run's front, by energy from the cheapest (1); the arrow keys step too",
        )
        self.step_slider.on_update(self._on_slider)
        steps = gui.add_button_group(
            "step", ["◀ lower energy", "higher energy ▶"], hint="the next front plan by energy"
        )
        steps.on_click(
            lambda e: self.submit_select(lambda: self.state.step(-1 if "◀" in e.target.value else 1))
        )
        self.inspect_md = gui.add_markdown(PROMPT)
        self.colour_dd = gui.add_dropdown(
            "colour by",
            COLOUR_BY,
            initial_value=COLOUR_BY[0],
            hint="covered / missed triangles, or each covered triangle by the finest ground sampling "
            "distance (mm per pixel) the plan images it at",
        )
        self.colour_dd.on_update(
            lambda _e: self.bench.executor.submit(self.bench._guarded, self._apply_colouring)
        )
        self.gsd_md = gui.add_markdown("", visible=False)
        self._gsd: tuple | None = None  # (selection seq, GsdScale, engine) of the shown plan
        self._track: tuple | None = None  # (structure, SnapshotTrack) of the shown plan
        with gui.add_folder("Fly the plan · camera views"):
            self.playback = Playback(gui, bench.scene, self._on_pose)
            self.camera = CameraPanel(gui)
        self.export_plan_btn = gui.add_button("Download plan", icon=viser.Icon.DOWNLOAD, disabled=True)
        self.export_plan_btn.on_click(self._on_export_plan)
        self.export_run_btn = gui.add_button("Download run file", icon=viser.Icon.DOWNLOAD, disabled=True)
        self.export_run_btn.on_click(self._on_export_run)
        self.refine_btn = gui.add_button(
            "Refine this plan",
            icon=viser.Icon.WAND,
            disabled=True,
            hint="lower the plan's energy without losing coverage (local search, real coverage engine)",
        )
        self.refine_btn.on_click(self.on_refine)
        self.refine_secs = gui.add_number(
            "refine time limit (s)", 30.0, min=1.0, max=600.0, step=1.0, hint="wall time of the search"
        )
        self.refine_md = gui.add_markdown("", visible=False)

    def clear(self) -> None:
        """Another structure is shown: nothing is selected."""
        with self.state.lock:
            self.state.selection = None
        self.shown = None
        self.export_plan_btn.disabled = True
        self.refine_btn.disabled = True
        self.bench.mission.on_selection(None)
        self.inspect_md.content = PROMPT
        self._drop_plan_views()

    def close(self) -> None:
        self.playback.close()
        self.camera.close()

    def _drop_plan_views(self) -> None:
        """The flight, the camera images and the GSD colouring belong to one plan: drop them."""
        self.playback.clear()
        self.camera.clear()
        self._track = None
        self._gsd = None
        self.gsd_md.visible = False

    # -- choosing ----------------------------------------------------------------------------------------
    def on_chart_click(self, payload: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        data = payload.get("d")
        if not isinstance(data, list) or len(data) < 4:
            return
        key, uid, cov, energy = data[:4]
        if (
            not isinstance(key, str)
            or key not in self.bench.compare_panel.keys
            or not isinstance(uid, str)
            or len(uid) > 64
        ):
            return
        try:
            point = (float(cov), float(energy))
        except (TypeError, ValueError):
            return
        if not all(np.isfinite(point)):
            return
        if uid:
            self.submit_select(lambda: self.state.select_uid(key, uid, point), t0)
        else:
            self.submit_select(lambda: self.state.select_objectives(key, point), t0)

    def on_arrow_key(self, step: int) -> None:
        self.submit_select(lambda: self.state.step(step))

    def _on_slider(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # moved by the publisher to follow the selection
        index = int(self.step_slider.value) - 1
        self.submit_select(lambda: self.state.select_index(index))

    def submit_select(self, choose: Callable[[], Selection | None], t0: float | None = None) -> None:
        t0 = time.perf_counter() if t0 is None else t0
        self.bench.executor.submit(self._select_job, choose, t0)

    def _select_job(self, choose: Callable[[], Selection | None], t0: float) -> None:
        try:
            sel = choose()
        except MocppError as exc:
            self.inspect_md.content = f"<span style='color:#c62828'>{md_escape(str(exc))}</span>"
            return
        if sel is None:
            return
        self.inspect_md.content = f"{sel.name} of `{sel.run_key}`: evaluating…"
        try:
            self.state.evaluate_selection(sel)
        except Exception as exc:  # noqa: BLE001
            traceback.print_exc()
            self.inspect_md.content = f"<span style='color:#c62828'>{md_escape(str(exc))}</span>"
            return
        with self._select_lock:
            with self.state.lock:
                if self.state.selection is None or self.state.selection.seq != sel.seq:
                    return  # a newer selection arrived meanwhile
                entry = self.state.runs[sel.run_key]
            prob = self.state.problem_of(entry)
            points = np.asarray(sel.plan["waypoints"], float).reshape(-1, 3)
            yaw = np.asarray(sel.plan.get("yaw_deg") or [], float)
            if len(yaw) != max(len(points) - 1, 0) and prob is not None:
                yaw = prob.yaw_degrees(points)
            spacing = prob.grid.spacing if prob is not None else 2.0
            self.bench.scene.show_plan(points, yaw, sel.covered, sel.edge_collides, 0.6 * spacing, sel.seq)
            with self.state.lock:
                sel.rendered = True
                self.shown = (sel.run_key, sel.uid)
            self.last_selection_ms = 1000.0 * (time.perf_counter() - t0)
            self.refresh_text(force=True)
            self.export_plan_btn.disabled = False
            self.refine_btn.disabled = self.state.runs[sel.run_key].active
            self.bench.mission.on_selection(sel.run_key)
            self._gsd = None
            self.camera.clear()
            if prob is not None and len(points) >= 2:
                s = prob.settings
                path = prob.positions(points)[0]
                track = plan_track(path, s.cameras(), prob.structure.centre, s.snapshot_spacing, s.limits)
                self._track = (prob.structure, track)
                self.playback.load(track, 0.6 * spacing)
            else:
                self._track = None
                self.playback.clear()
            if self.colour_dd.value != COLOUR_BY[0]:
                self.bench.executor.submit(self.bench._guarded, self._apply_colouring)
            else:
                self.gsd_md.visible = False
            self.drawn_seq = sel.seq
            self.state._bump()

    # -- flying it, what the cameras see, colour by best GSD ---------------------------------------------
    def _on_pose(self, index: int) -> None:
        """The vehicle reached (or was scrubbed to) snapshot `index`: show what its cameras see."""
        shown = self._track
        if shown is not None:
            structure, track = shown
            self.camera.request(structure, track, index, self._face_colours)

    def _face_colours(self) -> np.ndarray:
        """(F, 3) the colours the 3D view gives the shown plan's triangles now."""
        with self.state.lock:
            sel = self.state.selection
            covered = sel.covered if sel is not None else None
            seq = sel.seq if sel is not None else -1
        shown = self._track
        n = shown[0].triangles if shown is not None else (0 if covered is None else len(covered))
        gsd = self._gsd
        scale = gsd[1] if gsd is not None and gsd[0] == seq and self.colour_dd.value != COLOUR_BY[0] else None
        return face_colours(n, covered, self.state.reachable_mask(), scale)

    def _apply_colouring(self) -> None:
        """Covered / missed, or the best GSD of the shown plan (measured on the inspector thread, the
        one the page's plan evaluations run on, so the websocket handlers never wait for it)."""
        if self.colour_dd.value == COLOUR_BY[0]:
            self.bench.scene.hide_gsd()
            self.gsd_md.visible = False
            self.camera.refresh()
            return
        with self.state.lock:
            sel = self.state.selection
            if sel is None or not sel.rendered or sel.covered is None or self.shown != (sel.run_key, sel.uid):
                self.gsd_md.content = "best GSD: select a plan on this structure first"
                self.gsd_md.visible = True
                return
            entry = self.state.runs[sel.run_key]
            seq, covered = sel.seq, sel.covered
            points = np.asarray(sel.plan["waypoints"], float).reshape(-1, 3)
        base = self.state.problem_of(entry)
        if base is None:
            return
        cached = self._gsd
        if cached is None or cached[0] != seq:
            self.gsd_md.content = f"measuring the best GSD of {sel.name}…"
            self.gsd_md.visible = True
            gsd, engine = self.state._inspector.submit(self._best_gsd, base, points).result()
            cached = (seq, gsd_scale(gsd, covered, base.face_areas), engine)
        with self.state.lock:
            current = self.state.selection
            if current is None or current.seq != seq:
                return  # another plan was chosen meanwhile: its own job colours it
        self._gsd = cached
        if self.colour_dd.value == COLOUR_BY[0]:
            return  # switched back meanwhile
        _, scale, engine = cached
        self.bench.scene.show_gsd(scale.masks(), bin_colours(scale))
        self.gsd_md.content = gsd_legend(scale, engine)
        self.gsd_md.visible = True
        self.camera.refresh()

    def _best_gsd(self, base: Any, points: np.ndarray) -> tuple[np.ndarray, str]:
        """On the inspector thread only (its problems' engines stay on it), as plan evaluation."""
        prob = self.state._inspect_problems.get(id(base))
        if prob is None:
            prob = self.state._inspect_problems[id(base)] = self.state.sibling_problem(base)
        return prob.best_gsd(points)

    @property
    def track(self) -> SnapshotTrack | None:
        return self._track[1] if self._track is not None else None

    # -- what is shown -----------------------------------------------------------------------------------
    def update_slider(self) -> None:
        entry, uids = self.state.front_uids()
        with self.state.lock:
            sel = self.state.selection
        n = max(len(uids), 2)
        if self.step_slider.max != n:
            self.step_slider.max = n
        if sel is not None and entry is not None and sel.run_key == entry.key and sel.uid in uids:
            pos = uids.index(sel.uid) + 1
            if self.step_slider.value != pos:
                self.step_slider.value = pos

    def refresh_text(self, force: bool = False) -> None:
        """Re-say the shown plan when its name changed (its run ended: it got its id, or is gone)."""
        with self.state.lock:
            sel = self.state.selection
            if sel is None or not sel.rendered or self.shown != (sel.run_key, sel.uid):
                return
            text = self._text(sel)
        if force or text != self._shown_text:
            self._shown_text = text
            self.inspect_md.content = text

    def _text(self, sel: Selection) -> str:
        p = sel.plan
        where = " (live front)" if sel.live else (" (on the front)" if p.get("nondominated") else "")
        entry, uids = self.state.front_uids()
        on = entry is not None and sel.run_key == entry.key and sel.uid in uids
        place = f"front plan {uids.index(sel.uid) + 1} of {len(uids)}: " if on else ""
        lines = [
            f"{place}**{sel.name}** of `{sel.run_key}`{where}",
            f"coverage score **{p['coverage_score']:.4f}** (covered {100 * (1 - p['coverage_score']):.1f} %)"
            f" · energy **{p['energy']:.2f}** · collisions {p['collisions']}"
            f" · {len(p['waypoints'])} waypoints",
        ]
        if sel.live:
            lines.append("ids are given when the run ends; this plan keeps its #tag through every update")
        if sel.evaluation is not None:
            ev = sel.evaluation
            lines.append(
                f"re-evaluated: coverage score {ev['coverage_score']:.4f}, energy {ev['energy']:.2f}, "
                f"covered {ev['covered_area']:.1f} of {ev['total_area']:.1f} m²"
            )
        if sel.message:
            lines.append(md_escape(sel.message))
        legend = "<span style='color:#48b268'>■</span> covered · <span style='color:#de6e54'>■</span> missed"
        with self.state.lock:
            r = self.state.reachable or {}
        if r.get("status") == "ready":
            frac = r["fraction"]
            covered = 1 - p["coverage_score"]
            lines.append(
                f"reachable from the grid: {100 * frac:.1f} % · this plan covers "
                f"{100 * covered / frac if frac > 0 else 0:.1f} % of that"
            )
            legend += " · <span style='color:#8060c8'>■</span> not reachable from the grid"
        lines.append(legend)
        return "  \n".join(lines)

    # -- export ------------------------------------------------------------------------------------------
    def _on_export_plan(self, event: Any) -> None:
        client = event.client
        expect = self.shown  # exactly the plan the page shows now

        def job() -> None:
            if expect is None:
                raise MocppError("select a plan first")
            name, doc = self.state.export_plan(expect=expect)
            if client is not None:
                client.send_file_download(name, json.dumps(doc, indent=1).encode(), save_immediately=True)

        self.bench.executor.submit(self.bench._guarded, job)

    def _on_export_run(self, event: Any) -> None:
        client = event.client

        def job() -> None:
            name, run = self.state.export_run()
            if client is not None:
                client.send_file_download(
                    name, json.dumps(run, separators=(",", ":")).encode(), save_immediately=True
                )

        self.bench.executor.submit(self.bench._guarded, job)

    # -- refinement --------------------------------------------------------------------------------------
    def on_refine(self, event: Any) -> None:
        if self.state.stop_refining():
            return  # the button reads "Stop refining" while a search runs
        expect = self.shown
        seconds = float(self.refine_secs.value)

        def done() -> None:
            job = self.state.refining
            if job is not None and job.plan_id is not None:
                self.submit_select(lambda: self.state.selection)

        def job() -> None:
            if expect is None:
                raise MocppError("select a plan first")
            self.state.refine_selection(expect, seconds, on_done=done)
            self.state.set_error("")

        self.bench.executor.submit(self.bench._guarded, job)

    def update_refine(self) -> None:
        with self.state.lock:
            job = self.state.refining
            if job is None:
                text, busy = "", False
            else:
                busy = job.status == "refining"
                e0 = job.start[1] if job.start else job.source.get("energy")
                if busy:
                    now = f", energy {job.energy:.2f}" if job.energy is not None else ""
                    pct = 100 * job.fraction if job.fraction is not None else 0.0
                    text = (
                        f"refining {job.name} of `{job.run_key}`: {job.moves} moves{now}, "
                        f"{job.elapsed_s:.0f} of {job.max_seconds:.0f} s ({pct:.0f} %)"
                    )
                elif job.status == "failed":
                    text = f"<span style='color:#c62828'>refining failed: {md_escape(job.error)}</span>"
                else:
                    change = 100 * (job.energy - e0) / e0 if e0 else 0.0
                    text = (
                        f"refined {job.name} into **plan {job.plan_id}** ({job.stopped}): energy "
                        f"{e0:.2f} -> {job.energy:.2f} ({change:+.1f} %), coverage score "
                        f"{job.start[0]:.4f} -> {job.coverage_score:.4f}, {job.elapsed_s:.1f} s"
                    )
        label = "Stop refining" if busy else "Refine this plan"
        if self.refine_btn.label != label:
            self.refine_btn.label = label
        shown = self.shown
        with self.state.lock:
            entry = self.state.runs.get(shown[0]) if shown else None
        disabled = not busy and (entry is None or entry.active)
        if self.refine_btn.disabled != disabled:
            self.refine_btn.disabled = disabled
        if self.refine_md.content != text:
            self.refine_md.content = text
        self.refine_md.visible = bool(text)
