"""The workbench server: viser GUI + scene wired to the shared WorkbenchState.

Every GUI element and scene node is server-level (shared by all browser tabs), so a reload or a
second browser sees the same structure, runs and selection. Callbacks never block: they hand work
to a small executor (grid builds, uploads, plan evaluation, session loading) or to run threads;
periodic page updates (chart, progress, tables) go through one throttled publisher.
"""

from __future__ import annotations

import json
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
import viser

from mocpp_app.app.charts import ChartPublisher
from mocpp_app.app.controls import PlannerControls, SettingsControls
from mocpp_app.app.plotly_click import PlotlyClickBridge
from mocpp_app.app.scene import SceneView
from mocpp_app.app.state import Selection, WorkbenchState
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import (
    MAX_UPLOAD_BYTES,
    Structure,
    bundled_names,
    load_structure,
    structure_from_bytes,
)
from mocpp_app.runs import SessionStore
from mocpp_app.settings import ModelSettings

UPLOAD_MIME = ".stl,.obj,.ply,.off,.glb,.gltf"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("<", "&lt;")


class Workbench:
    """One running workbench (what `mocpp serve` starts); tests drive it and read its `state`."""

    def __init__(
        self,
        structure: str = "sphere",
        host: str = "127.0.0.1",
        port: int = 8080,
        sessions: str | Path = "sessions",
        settings: ModelSettings | None = None,
        engine: str = "auto",
        workers: int = 1,
        chart_interval: float = 0.5,
        verbose: bool = True,
    ) -> None:
        self.state = WorkbenchState(SessionStore(sessions), settings, engine=engine, workers=workers)
        initial = load_structure(structure)  # a bad --structure fails before the server starts
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.host, self.port = host, self.server.get_port()
        self.executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="workbench-job")
        self.scene = SceneView(self.server)
        self._uploaded: dict[str, Structure] = {}
        self._front_keys: list[str] = []
        self._select_lock = threading.Lock()
        self.last_selection_ms: float | None = None
        self._build_gui()
        self.state.subscribe(self._on_state)
        self.publisher = ChartPublisher(self.state, self._publish, interval=chart_interval)
        self.publisher.start()
        self.server.on_client_connect(self._on_connect)
        self._load(initial)

    # -- GUI ------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.add_markdown("**mocpp workbench** — multiobjective coverage path planning")
        self.error_md = gui.add_markdown("", visible=False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Structure"):
            self.structure_dd = gui.add_dropdown(
                "structure", bundled_names(), initial_value=bundled_names()[0]
            )
            self.structure_dd.on_update(self._on_structure_pick)
            self.upload = gui.add_upload_button(
                "Upload mesh",
                mime_type=UPLOAD_MIME,
                hint=f"STL, OBJ, PLY, OFF, GLB/GLTF up to {MAX_UPLOAD_BYTES} bytes",
            )
            self.upload.on_upload(self._on_upload)
            self.structure_md = gui.add_markdown("loading…")
            self.grid_cb = gui.add_checkbox("show grid", True, hint="draw the candidate waypoints")
            self.grid_cb.on_update(lambda _e: self.scene.set_grid_visible(self.grid_cb.value))
            with gui.add_folder("Model settings", expand_by_default=False):
                self.settings_controls = SettingsControls(gui, self.state.settings, self._on_settings)
        with tabs.add_tab("Run"):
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
            self.stop_btn.on_click(lambda _e: self.state.stop_runs())
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.run_md = gui.add_markdown("no run yet")
        with tabs.add_tab("Sessions"):
            self.sessions_dd = gui.add_dropdown("session", ["(none)"], initial_value="(none)")
            refresh = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
            refresh.on_click(lambda _e: self._refresh_sessions())
            self.open_btn = gui.add_button("Open session", icon=viser.Icon.FOLDER_OPEN)
            self.open_btn.on_click(self._on_open_session)
            self.sessions_md = gui.add_markdown(f"folder: `{self.state.sessions.root}`")
        self.chart = gui.add_plotly(go.Figure(), aspect=0.75, config={"displayModeBar": False})
        with gui.add_folder("Inspect"):
            self.step_slider = gui.add_slider("front plan", min=0, max=1, step=1, initial_value=0)
            self.step_slider.on_update(self._on_slider)
            steps = gui.add_button_group("step", ["◀ lower energy", "higher energy ▶"])
            steps.on_click(
                lambda e: self._submit_select(lambda: self.state.step(-1 if "◀" in e.target.value else 1))
            )
            self.inspect_md = gui.add_markdown("click a point of the front (or use the slider / arrow keys)")
            self.export_plan_btn = gui.add_button("Download plan", icon=viser.Icon.DOWNLOAD, disabled=True)
            self.export_plan_btn.on_click(self._on_export_plan)
            self.export_run_btn = gui.add_button("Download run file", icon=viser.Icon.DOWNLOAD, disabled=True)
            self.export_run_btn.on_click(self._on_export_run)
        with gui.add_folder("Compare runs"):
            self.compare_md = gui.add_markdown("no runs yet")
        self.bridge = PlotlyClickBridge(self.server, self._on_chart_click, self._on_arrow_key)
        self._refresh_sessions()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        """GUI and scene are shared and replayed by viser; only the camera is per client."""
        with self.state.lock:
            structure = self.state.structure
        if structure is not None:
            self._frame_camera(client, structure)

    def _frame_camera(self, client: viser.ClientHandle, structure: Structure) -> None:
        centre = structure.centre
        r = 0.5 * float(np.linalg.norm(structure.extents)) + 4.0
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = tuple(centre + np.array([0.55, -0.65, 0.5]) * 2.6 * r)
        client.camera.look_at = tuple(centre)

    def _show_error(self, message: str) -> None:
        self.error_md.content = (
            f"<span style='color:#c62828'>⚠ {_md_escape(message)}</span>" if message else ""
        )
        self.error_md.visible = bool(message)

    # -- structure / settings ------------------------------------------------------------------------
    def _load(self, structure: Structure, settings: ModelSettings | None = None) -> None:
        token = self.state.set_structure(structure, settings)
        self.executor.submit(self._guarded, self.state.build_grid, token)

    def _guarded(self, fn: Callable, *args: Any) -> Any:
        try:
            return fn(*args)
        except MocppError as exc:
            self.state.set_error(str(exc))
        except Exception as exc:  # noqa: BLE001 - the server keeps serving
            traceback.print_exc()
            self.state.set_error(f"{type(exc).__name__}: {exc}".splitlines()[0])
        return None

    def _on_structure_pick(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set from Python after an upload or a reopened session
        name = self.structure_dd.value
        with self.state.lock:
            current = self.state.structure.name if self.state.structure else None
        if name == current:
            return

        def job() -> None:
            structure = self._uploaded.get(name) or load_structure(name)
            self._load(structure)

        self.executor.submit(self._guarded, job)

    def _on_upload(self, event: Any) -> None:
        file = self.upload.value
        name, content = file.name, file.content

        def job() -> None:
            try:
                structure = structure_from_bytes(content, name, name=Path(name).stem, source=f"upload:{name}")
            except MocppError as exc:
                self.state.set_error(str(exc))
                return
            label = f"upload: {structure.name}"
            self._uploaded[label] = structure
            self.structure_dd.options = [*bundled_names(), *self._uploaded]
            self._load(structure)
            self.structure_dd.value = label

        self.executor.submit(self._guarded, job)

    def _on_settings(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set from Python (a reopened session), already applied
        try:
            settings = ModelSettings(**self.settings_controls.values())
        except (MocppError, TypeError, ValueError) as exc:
            self.state.set_error(str(exc))
            return
        self.state.set_error("")
        token = self.state.set_settings(settings)
        self.executor.submit(self._guarded, self.state.build_grid, token)

    # -- state changes -------------------------------------------------------------------------------
    def _on_state(self, topic: str) -> None:
        if topic == "structure":
            with self.state.lock:
                structure = self.state.structure
            if structure is None:
                return
            self.scene.set_structure(structure)
            for client in self.server.get_clients().values():
                self._frame_camera(client, structure)
            with self.state.lock:
                self.state.selection = None
            self._show_error("")
            self._update_structure_md()
        elif topic in ("grid", "settings"):
            self._update_structure_md()
            with self.state.lock:
                prob = self.state.problem
            if topic == "grid" and prob is not None:
                self.scene.set_grid(prob.grid.points, prob.grid.spacing, self.grid_cb.value)
        elif topic == "error":
            with self.state.lock:
                msg = self.state.error
            self._show_error(msg)
            self._update_structure_md()
        elif topic == "runs":
            self._refresh_sessions()

    def _update_structure_md(self) -> None:
        with self.state.lock:
            s, prob, status = self.state.structure, self.state.problem, self.state.grid_status
        if s is None:
            return
        ext = " × ".join(f"{x:.2f}" for x in s.extents)
        lines = [
            f"**{_md_escape(s.name)}**: {s.triangles} triangles, {ext} m, area {s.area:.1f} m²",
        ]
        if prob is not None:
            lines.append(f"grid: **{prob.grid.count} waypoints**, spacing {prob.grid.spacing:.3f} m")
        else:
            lines.append(f"grid: {status}…" if status == "building grid" else f"grid: {status}")
        if s.dropped_degenerate:
            lines.append(f"dropped {s.dropped_degenerate} zero-area triangles")
        self.structure_md.content = "  \n".join(lines)

    # -- runs ------------------------------------------------------------------------------------------
    def _on_start(self, event: Any) -> None:
        name = self.planner_dd.value
        try:
            params = self.planner_controls.values(name)
            entry = self.state.start_run(name, params, int(self.seed_in.value))
        except MocppError as exc:
            self._show_error(str(exc))
            return
        self._show_error("")
        self.run_md.content = f"started **{entry.planner}** run `{entry.key}`"

    def _publish(self, fig: go.Figure, keys: list[str]) -> None:
        """Throttled page update: chart, run status, progress, comparison table, slider range."""
        self._front_keys = keys
        self.chart.figure = fig
        running = self.state.running()
        latest = running[-1] if running else self.state.latest_run()
        self.stop_btn.disabled = not running
        if latest is not None:
            with self.state.lock:
                hv, gen, ev = latest.hypervolume, latest.generation, latest.evaluations
                frac, status, err, elapsed = latest.fraction, latest.status, latest.error, latest.elapsed_s
                nfront = len(latest.front)
            self.progress.value = float(100.0 * (frac if frac is not None else (1.0 if not running else 0.0)))
            self.progress.animated = bool(running)
            text = (
                f"**{latest.planner}** `{latest.key}` — {status}  \n"
                f"generation {gen} · evaluations {ev} · hypervolume {hv:.3f} · front {nfront}"
                f" · {elapsed:.1f} s"
            )
            if err:
                text += f"  \n<span style='color:#c62828'>{_md_escape(err)}</span>"
            self.run_md.content = text
        self._update_compare()
        self._update_slider()
        self.export_run_btn.disabled = latest is None

    def _update_compare(self) -> None:
        rows, ref = self.state.comparison_rows()
        if not rows:
            self.compare_md.content = "no runs on this structure yet"
            return
        lines = [
            "| run | planner | status | hypervolume | evaluations | runtime (s) | front |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            seeded = " seeded" if r["seeded"] else ""
            lines.append(
                f"| <span style='color:{r['colour']}'>●</span> `{r['key'][-6:]}` | {r['planner']}{seeded} "
                f"| {r['status']} | {r['hypervolume']:.3f} | {r['evaluations']} | {r['runtime_s']:.1f} "
                f"| {r['front']} |"
            )
        lines.append(f"\nhypervolume reference point ({ref[0]:.3g}, {ref[1]:.4g})")
        self.compare_md.content = "\n".join(lines)

    def _update_slider(self) -> None:
        with self.state.lock:
            sel = self.state.selection
            entry = self.state.runs.get(sel.run_key) if sel else self.state.latest_run()
            live = entry.live if entry is not None and entry.active else ()
            if live:
                ids = sorted(range(len(live)), key=lambda i: live[i].objectives[::-1])
            else:
                ids = [int(p["id"]) for p in (entry.front_plans() if entry else [])]
            if sel is not None and sel.live != bool(live):
                ids = []  # the selection is from the other list (run just finished / still running)
        n = max(len(ids), 2)
        if self.step_slider.max != n - 1:
            self.step_slider.max = n - 1
        if sel is not None and sel.plan_id in ids and entry is not None and sel.run_key == entry.key:
            idx = ids.index(sel.plan_id)
            if self.step_slider.value != idx:
                self.step_slider.value = idx

    # -- selection --------------------------------------------------------------------------------------
    def _on_chart_click(self, payload: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        data = payload.get("d")
        if not isinstance(data, list) or len(data) < 4:
            return
        run_index, plan_id, cov, energy = int(data[0]), int(data[1]), float(data[2]), float(data[3])
        keys = self._front_keys
        if not 0 <= run_index < len(keys):
            return
        key = keys[run_index]
        if plan_id >= 0:
            self._submit_select(lambda: self.state.select(key, plan_id), t0)
        else:
            self._submit_select(lambda: self.state.select_objectives(key, (cov, energy)), t0)

    def _on_arrow_key(self, step: int) -> None:
        self._submit_select(lambda: self.state.step(step))

    def _on_slider(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # moved by the publisher to follow the selection
        index = int(self.step_slider.value)
        self._submit_select(lambda: self.state.select_index(index))

    def _submit_select(self, choose: Callable[[], Selection | None], t0: float | None = None) -> None:
        t0 = time.perf_counter() if t0 is None else t0
        self.executor.submit(self._select_job, choose, t0)

    def _select_job(self, choose: Callable[[], Selection | None], t0: float) -> None:
        try:
            sel = choose()
        except MocppError as exc:
            self.inspect_md.content = f"<span style='color:#c62828'>{_md_escape(str(exc))}</span>"
            return
        if sel is None:
            return
        self.inspect_md.content = f"plan {sel.plan_id} of `{sel.run_key}`: evaluating…"
        try:
            self.state.evaluate_selection(sel)
        except Exception as exc:  # noqa: BLE001
            traceback.print_exc()
            self.inspect_md.content = f"<span style='color:#c62828'>{_md_escape(str(exc))}</span>"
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
            self.scene.show_plan(points, yaw, sel.covered, sel.edge_collides, 0.6 * spacing, sel.seq)
            with self.state.lock:
                sel.rendered = True
            self.last_selection_ms = 1000.0 * (time.perf_counter() - t0)
            self.inspect_md.content = self._inspect_text(sel)
            self.export_plan_btn.disabled = False
            self.state._bump()

    def _inspect_text(self, sel: Selection) -> str:
        p = sel.plan
        lines = [
            f"**plan {sel.plan_id}** of `{sel.run_key}`{' (on the front)' if p.get('nondominated') else ''}",
            f"coverage score **{p['coverage_score']:.4f}** (covered {100 * (1 - p['coverage_score']):.1f} %)"
            f" · energy **{p['energy']:.2f}** · collisions {p['collisions']}"
            f" · {len(p['waypoints'])} waypoints",
        ]
        if sel.evaluation is not None:
            ev = sel.evaluation
            lines.append(
                f"re-evaluated: coverage score {ev['coverage_score']:.4f}, energy {ev['energy']:.2f}, "
                f"covered {ev['covered_area']:.1f} of {ev['total_area']:.1f} m²"
            )
        if sel.message:
            lines.append(sel.message)
        lines.append(
            "<span style='color:#48b268'>■</span> covered · <span style='color:#de6e54'>■</span> uncovered"
        )
        return "  \n".join(lines)

    # -- export -------------------------------------------------------------------------------------------
    def _on_export_plan(self, event: Any) -> None:
        client = event.client

        def job() -> None:
            name, doc = self.state.export_plan()
            if client is not None:
                client.send_file_download(name, json.dumps(doc, indent=1).encode(), save_immediately=True)

        self.executor.submit(self._guarded, job)

    def _on_export_run(self, event: Any) -> None:
        client = event.client

        def job() -> None:
            name, run = self.state.export_run()
            if client is not None:
                client.send_file_download(
                    name, json.dumps(run, separators=(",", ":")).encode(), save_immediately=True
                )

        self.executor.submit(self._guarded, job)

    # -- sessions -------------------------------------------------------------------------------------------
    def _refresh_sessions(self) -> None:
        ids = self.state.sessions.list()
        opts = ids or ["(none)"]
        if tuple(self.sessions_dd.options) != tuple(opts):
            self.sessions_dd.options = opts
        self.open_btn.disabled = not ids
        self.sessions_md.content = f"{len(ids)} session(s) in `{self.state.sessions.root}`"

    def _on_open_session(self, event: Any) -> None:
        sid = self.sessions_dd.value
        if sid == "(none)":
            return

        def job() -> None:
            entry = self.state.reopen(sid)
            self._adopt_session_structure(entry)
            self.run_md.content = f"reopened `{sid}` ({entry.planner}, {len(entry.plans())} plans)"

        self.executor.submit(self._guarded, job)

    def _adopt_session_structure(self, entry) -> None:
        """Show a reopened run's structure and settings when it is bundled or the one shown now."""
        run = entry.run or {}
        info = run.get("structure") or {}
        with self.state.lock:
            current = self.state.structure
        try:
            settings = ModelSettings.from_dict(run.get("settings") or {})
        except (MocppError, TypeError) as exc:
            self.state.set_error(f"session {entry.key}: {exc}")
            return
        structure = None
        if current is not None and current.sha256 == entry.structure_sha:
            structure = current
        elif info.get("name") in bundled_names():
            candidate = load_structure(info["name"])
            if candidate.sha256 == entry.structure_sha:
                structure = candidate
        if structure is None:
            self.state.set_error(f"session {entry.key} is on a structure not loaded here; load it to inspect")
            return
        if structure is not current or settings != self.state.settings:
            if structure is not current:
                self.structure_dd.value = structure.name
            self.settings_controls.show(settings)
            self._load(structure, settings)

    # -- lifecycle -------------------------------------------------------------------------------------------
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def stop(self) -> None:
        self.publisher.stop()
        self.state.close()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.server.stop()


def serve(
    structure: str = "sphere",
    host: str = "127.0.0.1",
    port: int = 8080,
    sessions: str | Path = "sessions",
    settings: ModelSettings | None = None,
    engine: str = "auto",
    workers: int = 1,
) -> None:
    """Run the workbench until interrupted."""
    bench = Workbench(structure, host, port, sessions, settings, engine, workers)
    try:
        while True:
            time.sleep(3600)
    finally:
        bench.stop()
