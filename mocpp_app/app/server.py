"""The workbench server: viser GUI + scene wired to the shared WorkbenchState.

Every GUI element and scene node is server-level (shared by all browser tabs), so a reload or a
second browser sees the same structure, runs and selection. Callbacks never block: they hand work
to a small executor (grid builds, uploads, plan evaluation, session loading) or to run threads;
periodic page updates (chart, progress, tables) go through one throttled publisher.

What the server trusts (see access.py and inputs.py): only websockets from its own page (Origin and
Host checked) carrying the launch token; only values the server offered (checked before viser
applies them); uploads within the limit (refused at the start message), kept by content hash under
`<sessions>/meshes/`; session files only after validation (runs.SessionStore.load).

The panel is shared by design: every browser sees and edits the same controls, runs and selection
(SHARED_NOTE says so on the page). Start uses the values shown when it is pressed, once per press;
each run keeps and shows its own parameters; Stop stops the one run named on it.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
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
from viser import _messages

from mocpp_app.app.access import ConnectionGuard, guarded_server
from mocpp_app.app.charts import PLANNER_NAMES, ChartPublisher
from mocpp_app.app.controls import PlannerControls, SettingsControls
from mocpp_app.app.inputs import ClientMessageFilter
from mocpp_app.app.meshstore import MeshStore
from mocpp_app.app.mission_panel import MissionPanel
from mocpp_app.app.plotly_click import PlotlyClickBridge
from mocpp_app.app.scene import SceneView
from mocpp_app.app.state import START_GUARD_S, RunEntry, Selection, WorkbenchState
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import (
    MAX_UPLOAD_BYTES,
    UNITS,
    UP_AXES,
    Structure,
    bundled_names,
    load_structure,
    recorded_reading,
    structure_from_bytes,
    unit_hint,
)
from mocpp_app.runs import SessionStore
from mocpp_app.settings import ModelSettings

UPLOAD_MIME = ".stl,.obj,.ply,.off,.glb,.gltf"
SHARED_NOTE = (
    "<small>Shared panel: every browser on this server sees and edits the same controls, runs and "
    "selection. Start uses the values shown when it is pressed (once per press); each run keeps its "
    "own parameters, shown with it; Stop stops only the run named on it.</small>"
)


FRONT_WIDTH = 460  # px of the docked front panel
ZOOMS = {"whole front": "all", "near-complete corner": "near"}
SESSIONS_SHOWN = 12  # rows of the sessions table


def progress_words(
    status: str, pct: float, frac: float | None, elapsed: float, generation: int, params: dict[str, Any]
) -> str:
    """ "running: 42 % · about 1 min 10 s left", "cancelled at generation 210 of 400", "finished"."""
    total = params.get("generations")
    if status == "running":
        if frac is None or frac <= 0:
            return "running"
        left = elapsed * (1.0 - frac) / frac
        return f"running: {pct:.0f} % · about {_duration(left)} left"
    if status == "cancelled":
        if total:
            return f"cancelled at generation {generation} of {total}"
        return f"cancelled at {pct:.0f} %"
    return status


def _duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds >= 60:
        return f"{int(seconds // 60)} min {seconds % 60:.0f} s"
    return f"{seconds:.0f} s"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("<", "&lt;")


class Workbench:
    """One running workbench (what `mocpp serve` starts); tests drive it and read its `state`.

    `token`: "auto" makes a random per-launch token (in `url()`), None serves without one (the Origin
    and Host checks stay). `strict_port`: refuse (MocppError) when `port` is taken instead of letting
    viser bind the next free one.
    """

    def __init__(
        self,
        structure: str | Structure = "sphere",
        host: str = "127.0.0.1",
        port: int = 8080,
        sessions: str | Path = "sessions",
        settings: ModelSettings | None = None,
        engine: str = "auto",
        workers: int = 1,
        chart_interval: float = 0.5,
        verbose: bool = True,
        token: str | None = "auto",
        max_upload_bytes: int = MAX_UPLOAD_BYTES,
        strict_port: bool = False,
    ) -> None:
        self.state = WorkbenchState(SessionStore(sessions), settings, engine=engine, workers=workers)
        self.meshes = MeshStore(sessions, max_upload_bytes)
        self.max_upload_bytes = int(max_upload_bytes)
        # A bad --structure fails before the server starts; a Structure comes read already (units).
        initial = structure if isinstance(structure, Structure) else load_structure(structure)
        self.guard = ConnectionGuard(host, ConnectionGuard.new_token() if token == "auto" else token)
        self.server = guarded_server(host, port, self.guard, verbose=verbose)
        self.host, self.port = host, self.server.get_port()
        if strict_port and port != 0 and self.port != port:
            self.server.stop()
            self.state.close()
            raise MocppError(
                f"port {port} on {host} is already in use; choose another with --port (0 = any free port)"
            )
        self.filter = ClientMessageFilter(
            self.server, self.max_upload_bytes, self._on_refused, self._on_upload_refused
        )
        self.executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="workbench-job")
        self.scene = SceneView(self.server)
        self._uploads: dict[str, str] = {}  # structure dropdown label -> sha256 of a kept upload
        self._front_keys: list[str] = []
        self._select_lock = threading.Lock()
        self._sessions_lock = threading.Lock()
        self._session_rows: dict[tuple, str] = {}
        self._start_pending = False
        self._last_start = 0.0
        self._stop_key: str | None = None
        self._shown: tuple[str, str] | None = None  # (run key, uid) of the plan the Inspect panel shows
        self._shown_text = ""
        self.last_selection_ms: float | None = None
        self._build_gui()
        self.state.subscribe(self._on_state)
        self.publisher = ChartPublisher(self.state, self._publish, interval=chart_interval)
        self.publisher.start()
        self.server.on_client_connect(self._on_connect)
        self._load(initial)
        self.engine_line = ""
        self.executor.submit(self._guarded, self._say_engine)

    # -- GUI ------------------------------------------------------------------------------------------
    def _structure_options(self) -> list[str]:
        return [*bundled_names(), *self._uploads]

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.main_panel.dock_right()  # the 3D view lies between the front (left) and the controls
        gui.add_markdown("**mocpp workbench** — multiobjective coverage path planning")
        self.error_md = gui.add_markdown("", visible=False)
        self.engine_notice = gui.add_markdown("", visible=False)
        tabs = gui.add_tab_group()
        for sha in self.meshes.list():
            self._uploads[self._upload_label(sha)] = sha
        with tabs.add_tab("Structure"):
            self.structure_dd = gui.add_dropdown(
                "structure", self._structure_options(), initial_value=bundled_names()[0]
            )
            self.structure_dd.on_update(self._on_structure_pick)
            self.upload = gui.add_upload_button(
                "Upload mesh",
                mime_type=UPLOAD_MIME,
                hint=f"STL, OBJ, PLY, OFF, GLB/GLTF up to {self.max_upload_bytes / 2**20:.0f} MiB; "
                "kept with the sessions so runs on it can be reopened",
            )
            self.upload.on_upload(self._on_upload)
            self.units_dd = gui.add_dropdown(
                "upload units", list(UNITS), initial_value="m", hint="the file's length unit"
            )
            self.up_dd = gui.add_dropdown(
                "upload up axis", list(UP_AXES), initial_value="z", hint="the file's up direction"
            )
            self.units_dd.on_update(self._on_read_options)
            self.up_dd.on_update(self._on_read_options)
            self.structure_md = gui.add_markdown("loading…")
            frame = gui.add_button("Frame structure", icon=viser.Icon.FOCUS_CENTERED, hint="fill the view")
            frame.on_click(self._on_frame)
            self.grid_cb = gui.add_checkbox("show grid", True, hint="draw the candidate waypoints")
            self.grid_cb.on_update(lambda _e: self.scene.set_grid_visible(self.grid_cb.value))
            with gui.add_folder("Model settings", expand_by_default=False):
                self.settings_controls = SettingsControls(gui, self.state.settings, self._on_settings)
            with gui.add_folder("About this machine", expand_by_default=False):
                self.about_md = gui.add_markdown("engine: checking…")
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
            self.stop_btn.on_click(self._on_stop)
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.run_md = gui.add_markdown("no run yet")
            gui.add_markdown(SHARED_NOTE)
        with tabs.add_tab("Sessions"):
            self.sessions_dd = gui.add_dropdown("session", ["(none)"], initial_value="(none)")
            refresh = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
            refresh.on_click(lambda _e: self._refresh_sessions())
            self.open_btn = gui.add_button("Open session", icon=viser.Icon.FOLDER_OPEN)
            self.open_btn.on_click(self._on_open_session)
            self.sessions_md = gui.add_markdown(f"folder: `{self.state.sessions.root}`")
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
            self.refine_btn = gui.add_button(
                "Refine this plan",
                icon=viser.Icon.WAND,
                disabled=True,
                hint="lower the plan's energy without losing coverage (local search, real coverage engine)",
            )
            self.refine_btn.on_click(self._on_refine)
            self.refine_secs = gui.add_number(
                "refine time limit (s)", 30.0, min=1.0, max=600.0, step=1.0, hint="wall time of the search"
            )
            self.refine_md = gui.add_markdown("", visible=False)
        self.mission = MissionPanel(
            gui,
            self.state.sessions,
            lambda: self._shown,
            lambda expect: self.state.export_plan(expect=expect)[1],
            lambda: self.state.structure,
            lambda fn: self.executor.submit(self._guarded, fn),
        )
        self._build_front_panel(gui)
        self.bridge = PlotlyClickBridge(self.server, self._on_chart_click, self._on_arrow_key)
        self._refresh_sessions()

    def _build_front_panel(self, gui: viser.GuiApi) -> None:
        """The Pareto front and the comparison in their own wide panel, docked left: the chart is
        what the product is about, so it gets FRONT_WIDTH px instead of a corner of the controls."""
        self.front_panel = gui.add_panel()
        with self.front_panel.add_tab("Pareto front", viser.Icon.CHART_DOTS):
            self.zoom_bg = gui.add_button_group("zoom", list(ZOOMS))
            self.zoom_bg.on_click(self._on_zoom)
            self.chart = gui.add_plotly(go.Figure(), aspect=0.7, config={"displayModeBar": False})
            gui.add_markdown("<small>click a point to fly that plan; ← → step along the front</small>")
            self.compare_md = gui.add_markdown("no runs yet")
        self.front_panel.dock_left()
        self.front_panel.set_width(FRONT_WIDTH)

    def _on_zoom(self, event: Any) -> None:
        self.publisher.zoom = ZOOMS.get(event.target.value, "all")
        self.state._bump()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        """GUI and scene are shared and replayed by viser; only the camera is per client."""
        with self.state.lock:
            structure = self.state.structure
        if structure is not None:
            self._frame_camera(client, structure)

    def _frame_camera(self, client: viser.ClientHandle, structure: Structure) -> None:
        """Look at the structure from above one corner, at the distance where its bounding sphere
        just fits the narrower of the view's two angles (so it fills the 3D view)."""
        centre = np.asarray(structure.centre, float)
        radius = float(np.linalg.norm(structure.vertices - centre, axis=1).max()) or 1.0
        cam = client.camera
        try:
            vfov, aspect = float(cam.fov), float(cam.aspect)
        except Exception:  # noqa: BLE001 - a client that has not reported its camera yet
            vfov, aspect = np.radians(50.0), 1.0
        # The reported aspect may predate the docked panels' layout: never assume a wider view
        # than the one left between the front panel and the controls.
        aspect = min(aspect, 0.62)
        half = min(vfov / 2, np.arctan(np.tan(vfov / 2) * max(aspect, 0.1)))
        distance = 1.08 * radius / np.sin(max(half, 0.05))
        direction = np.array([0.55, -0.65, 0.5]) / np.linalg.norm([0.55, -0.65, 0.5])
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = tuple(centre + direction * distance)
        cam.look_at = tuple(centre)

    def _on_frame(self, event: Any) -> None:
        with self.state.lock:
            structure = self.state.structure
        if structure is not None and event.client is not None:
            self._frame_camera(event.client, structure)

    def _say_engine(self) -> None:
        """The engine line (issue 22) in About, and the slow-engine sentence as a notice at the top."""
        from mocpp_app.coverage.about import engine_summary, slow_engine_warning

        self.engine_line = engine_summary(self.state.engine, self.state.workers)
        self.about_md.content = "  \n".join(_md_escape(part.strip()) for part in self.engine_line.split("|"))
        warning = slow_engine_warning(self.state.engine)
        if warning:
            self.engine_notice.content = f"<span style='color:#b26a00'>⚠ {_md_escape(warning)}</span>"
        self.engine_notice.visible = bool(warning)

    def _show_error(self, message: str) -> None:
        self.error_md.content = (
            f"<span style='color:#c62828'>⚠ {_md_escape(message)}</span>" if message else ""
        )
        self.error_md.visible = bool(message)

    def _on_refused(self, client_id: int, message: str) -> None:
        """A value or upload a browser sent was not among what the server offered: say so, once."""
        self.state.set_error(message)

    def _on_upload_refused(self, client_id: int, component: str, transfer: str) -> None:
        """Give the refused browser its upload button back and replace its progress notice."""
        client = self.server.get_clients().get(client_id)
        if client is None:
            return
        conn = client._websock_connection
        conn.queue_message(
            _messages.FileTransferPartAck(
                source_component_uuid=component, transfer_uuid=transfer, transferred_bytes=0, total_bytes=0
            )
        )
        conn.queue_message(_messages.RemoveNotificationMessage(uuid=f"upload-{transfer}"))
        with self.state.lock:
            message = self.state.error
        client.add_notification("Upload refused", message, color="red", auto_close_seconds=10.0)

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

    def _structure_by_label(self, label: str) -> Structure:
        """A structure the dropdown offered: a bundled name or a kept upload (never a path)."""
        if label in bundled_names():
            return load_structure(label)
        sha = self._uploads.get(label)
        if sha is None:
            raise MocppError(f"structure: {label[:40]!r} is not one of the choices offered; ignored")
        return self.meshes.load(sha)

    def _upload_label(self, sha: str) -> str:
        return f"upload: {self.meshes.name_of(sha)} · {sha[:8]}"

    def _on_structure_pick(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set from Python after an upload or a reopened session
        label = self.structure_dd.value
        with self.state.lock:
            current = self.state.structure
        if current is not None and label in (current.name, self._label_of(current)):
            return

        def job() -> None:
            self._load(self._structure_by_label(label))

        self.executor.submit(self._guarded, job)

    def _label_of(self, structure: Structure) -> str:
        if structure.name in bundled_names() and structure.source != structure.name:
            return structure.name
        return next((lab for lab, sha in self._uploads.items() if sha == structure.sha256), structure.name)

    def _on_upload(self, event: Any) -> None:
        file = self.upload.value
        name, content = file.name, file.content
        # viser keeps the last upload as the button's value: drop it, the bytes live on in the job only.
        self.upload._impl.value = viser.UploadedFile(name="", content=b"")

        read = self._read_options()

        def job() -> None:
            structure = structure_from_bytes(
                content, name, name=Path(name).stem, source=f"upload:{name}", **read
            )
            sha = self.meshes.keep(content, name, structure.name)
            if sha != structure.sha256:
                raise MocppError(f"{name}: the kept copy does not match the upload")
            label = self._upload_label(sha)
            self._uploads[label] = sha
            self.structure_dd.options = self._structure_options()
            self.structure_dd.value = label
            self._load(structure)

        self.executor.submit(self._guarded, job)

    def _read_options(self) -> dict[str, str]:
        """How uploads are read (units, up axis)."""
        return {"units": self.units_dd.value, "up_axis": self.up_dd.value}

    def _on_read_options(self, event: Any) -> None:
        """Units or up axis changed: re-read the shown upload (kept on disk) with them."""
        if getattr(event, "client", None) is None:
            return
        with self.state.lock:
            current = self.state.structure
        if current is None or not self.meshes.has(current.sha256) or current.name in bundled_names():
            return
        read = self._read_options()
        self.executor.submit(self._guarded, lambda: self._load(self.meshes.load(current.sha256, **read)))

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
            self._shown = None
            self.export_plan_btn.disabled = True
            self.refine_btn.disabled = True
            self.mission.on_selection(None)
            self.inspect_md.content = "click a point of the front (or use the slider / arrow keys)"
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
        elif topic == "reachable":
            self.scene.set_unreachable(self.state.reachable_mask())
            self._update_structure_md()
            self._refresh_inspect_text(force=True)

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
        lines.append(self._reachable_words())
        if s.dropped_degenerate:
            lines.append(f"dropped {s.dropped_degenerate} zero-area triangles")
        if getattr(s, "units", "m") != "m" or getattr(s, "up_axis", "z") != "z":
            lines.append(f"read in {s.units}, up axis {s.up_axis}")
        hint = unit_hint(s)
        if hint:
            lines.append(f"<span style='color:#b26a00'>{_md_escape(hint)}; or pick them below</span>")
        self.structure_md.content = "  \n".join(lines)

    def _reachable_words(self) -> str:
        with self.state.lock:
            r = dict(self.state.reachable or {})
            current = r.get("token") == self.state._build_token
        if not r or not current:
            return "reachable coverage: after the grid"
        if r["status"] == "computing":
            took = time.monotonic() - r["started"]
            return f"reachable coverage: computing in the background ({took:.0f} s)…"
        if r["status"] == "failed":
            return f"reachable coverage: not computed ({_md_escape(r['error'])})"
        return (
            f"reachable coverage: **{100 * r['fraction']:.1f} %** of the area "
            "(<span style='color:#8060c8'>■</span> no candidate waypoint sees the rest)"
        )

    # -- runs ------------------------------------------------------------------------------------------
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
            self.executor, self._start_job, name, params, seed, client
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

    def _publish(self, fig: go.Figure, keys: list[str]) -> None:
        """Throttled page update: chart, run status, progress, comparison table, slider range."""
        self._front_keys = keys
        self.chart.figure = fig
        shown = self.state.shown_run()
        self._update_run_status(shown)
        self._update_compare()
        self._update_slider()
        self._refresh_inspect_text()
        self._update_refine()
        with self.state.lock:
            computing = (self.state.reachable or {}).get("status") == "computing"
        if computing:
            self._update_structure_md()
        self.export_run_btn.disabled = shown is None

    def _update_run_status(self, shown: RunEntry | None) -> None:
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
            + f"  \n{_md_escape(params)}  \n"
            f"generation {gen} · evaluations {ev} · hypervolume {hv:.3f} (at this run's own reference point)"
            f" · front {nfront} · {elapsed:.1f} s"
        )
        if others > 0:
            text += f"  \n{others} other run(s) running (select one of their plans to show and stop it)"
        if err:
            text += f"  \n<span style='color:#c62828'>{_md_escape(err)}</span>"
        self.run_md.content = text

    def _update_compare(self) -> None:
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
                f"| <span style='color:{r['colour']}'>●</span> {_md_escape(planner)}{status} "
                f"`{r['key'][-6:]}`{mark} | {r['front']} | {r['hypervolume']:.2f} | {bc} "
                f"| {'–' if cheap is None else f'{cheap:.1f}'} | {r['evaluations']} | {r['runtime_s']:.0f} |"
            )
        lines.append(
            f"\nAll hypervolumes (HV) at one reference point: coverage score {ref[0]:.3g}, energy "
            f"{ref[1]:.4g} (hypervolume reference point). cov. = coverage score (0 = complete)."
        )
        lines += [f"  \n{n}" for n in notes]
        self.compare_md.content = "\n".join(lines)

    def _update_slider(self) -> None:
        entry, uids = self.state.front_uids()
        with self.state.lock:
            sel = self.state.selection
        n = max(len(uids), 2)
        if self.step_slider.max != n - 1:
            self.step_slider.max = n - 1
        if sel is not None and entry is not None and sel.run_key == entry.key and sel.uid in uids:
            idx = uids.index(sel.uid)
            if self.step_slider.value != idx:
                self.step_slider.value = idx

    # -- selection --------------------------------------------------------------------------------------
    def _on_chart_click(self, payload: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        data = payload.get("d")
        if not isinstance(data, list) or len(data) < 4:
            return
        key, uid, cov, energy = data[:4]
        if (
            not isinstance(key, str)
            or key not in self._front_keys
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
            self._submit_select(lambda: self.state.select_uid(key, uid, point), t0)
        else:
            self._submit_select(lambda: self.state.select_objectives(key, point), t0)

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
        self.inspect_md.content = f"{sel.name} of `{sel.run_key}`: evaluating…"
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
                self._shown = (sel.run_key, sel.uid)
            self.last_selection_ms = 1000.0 * (time.perf_counter() - t0)
            self._refresh_inspect_text(force=True)
            self.export_plan_btn.disabled = False
            self.refine_btn.disabled = self.state.runs[sel.run_key].active
            self.mission.on_selection(sel.run_key)
            self.state._bump()

    def _refresh_inspect_text(self, force: bool = False) -> None:
        """Re-say the shown plan when its name changed (its run ended: it got its id, or is gone)."""
        with self.state.lock:
            sel = self.state.selection
            if sel is None or not sel.rendered or self._shown != (sel.run_key, sel.uid):
                return
            text = self._inspect_text(sel)
        if force or text != self._shown_text:
            self._shown_text = text
            self.inspect_md.content = text

    def _inspect_text(self, sel: Selection) -> str:
        p = sel.plan
        where = " (live front)" if sel.live else (" (on the front)" if p.get("nondominated") else "")
        lines = [
            f"**{sel.name}** of `{sel.run_key}`{where}",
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
            lines.append(_md_escape(sel.message))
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

    # -- export -------------------------------------------------------------------------------------------
    def _on_export_plan(self, event: Any) -> None:
        client = event.client
        expect = self._shown  # exactly the plan the page shows now

        def job() -> None:
            if expect is None:
                raise MocppError("select a plan first")
            name, doc = self.state.export_plan(expect=expect)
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

    # -- refinement ------------------------------------------------------------------------------------------
    def _on_refine(self, event: Any) -> None:
        if self.state.stop_refining():
            return  # the button reads "Stop refining" while a search runs
        expect = self._shown
        seconds = float(self.refine_secs.value)

        def done() -> None:
            job = self.state.refining
            if job is not None and job.plan_id is not None:
                self._submit_select(lambda: self.state.selection)

        def job() -> None:
            if expect is None:
                raise MocppError("select a plan first")
            self.state.refine_selection(expect, seconds, on_done=done)
            self.state.set_error("")

        self.executor.submit(self._guarded, job)

    def _update_refine(self) -> None:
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
                    text = f"<span style='color:#c62828'>refining failed: {_md_escape(job.error)}</span>"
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
        shown = self._shown
        with self.state.lock:
            entry = self.state.runs.get(shown[0]) if shown else None
        disabled = not busy and (entry is None or entry.active)
        if self.refine_btn.disabled != disabled:
            self.refine_btn.disabled = disabled
        if self.refine_md.content != text:
            self.refine_md.content = text
        self.refine_md.visible = bool(text)

    # -- sessions -------------------------------------------------------------------------------------------
    def _refresh_sessions(self) -> None:
        with self._sessions_lock:  # one listing at a time: an older one never lands after a newer one
            self._refresh_sessions_locked()

    def _refresh_sessions_locked(self) -> None:
        checked = self.state.sessions.list_checked()
        ids = [sid for sid, error in checked if error is None]
        bad = [(sid, error) for sid, error in checked if error is not None]
        opts = ids or ["(none)"]
        if tuple(self.sessions_dd.options) != tuple(opts):
            self.sessions_dd.options = opts
        self.open_btn.disabled = not ids
        text = f"{len(ids)} session(s) in `{_md_escape(str(self.state.sessions.root))}`"
        if bad:
            text += f"  \n{len(bad)} unreadable, not listed; first: {_md_escape(str(bad[0][1])[:160])}"
        rows = [self._session_row(sid) for sid in ids[:SESSIONS_SHOWN]]
        rows = [r for r in rows if r]
        if rows:
            text += (
                "\n\n| session | structure | planner | status | front | HV |\n|---|---|---|---|---|---|\n"
                + "\n".join(rows)
            )
            if len(ids) > SESSIONS_SHOWN:
                text += f"\n\n(newest {SESSIONS_SHOWN} shown; all are in the list above)"
        self.sessions_md.content = text

    def _session_row(self, sid: str) -> str:
        """One line of the sessions table (cached by the run file's mtime and size)."""
        try:
            st = self.state.sessions.path(sid).stat()
        except (MocppError, OSError):
            return ""
        key = (sid, st.st_mtime_ns, st.st_size)
        row = self._session_rows.get(key)
        if row is None:
            try:
                run = self.state.sessions.load(sid)
            except MocppError:
                return ""
            planner = run["planner"].get("name", "?")
            running = sid in self._running_keys()
            status = "cancelled" if run.get("cancelled") else ("running" if running else "done")
            front = sum(1 for p in run["plans"] if p.get("nondominated"))
            hv = run.get("hypervolume")
            when = f"{sid[:4]}-{sid[4:6]}-{sid[6:8]} {sid[9:11]}:{sid[11:13]}" if sid[:8].isdigit() else "?"
            row = (
                f"| {when} `{sid[-6:]}` | {_md_escape(str(run['structure'].get('name', '?'))[:24])} "
                f"| {_md_escape(PLANNER_NAMES.get(planner, planner))} | {status} | {front} "
                f"| {'–' if hv is None else f'{hv:.2f}'} |"
            )
            if status != "running":
                self._session_rows[key] = row
        return row

    def _running_keys(self) -> set[str]:
        return {e.key for e in self.state.running()}

    def _on_open_session(self, event: Any) -> None:
        sid = self.sessions_dd.value
        if sid == "(none)":
            return

        def job() -> None:
            entry = self.state.reopen(sid)
            self.state.set_error("")  # an earlier failure is no longer the news
            self._adopt_session_structure(entry)
            self.run_md.content = (
                f"reopened `{sid}` ({_md_escape(entry.describe())}, {len(entry.plans())} plans)"
            )

        self.executor.submit(self._guarded, job)

    def _adopt_session_structure(self, entry: RunEntry) -> None:
        """Show a reopened run's structure and settings: bundled, a kept upload, or the one shown now."""
        run = entry.run or {}
        info = run.get("structure") or {}
        with self.state.lock:
            current = self.state.structure
        try:
            settings = ModelSettings.from_dict(run.get("settings") or {})
        except (MocppError, TypeError, ValueError) as exc:
            self.state.set_error(f"session {entry.key}: {exc}")
            return
        structure = None
        if current is not None and current.geometry_key == entry.structure_key:
            structure = current
        elif info.get("name") in bundled_names():
            candidate = load_structure(info["name"], **recorded_reading(info))
            if candidate.geometry_key == entry.structure_key:
                structure = candidate
        if structure is None and self.meshes.has(entry.structure_sha):
            read = recorded_reading(info)
            structure = self.meshes.load(entry.structure_sha, **read)
            label = self._upload_label(entry.structure_sha)
            if label not in self._uploads:
                self._uploads[label] = entry.structure_sha
                self.structure_dd.options = self._structure_options()
        if structure is None:
            name = _md_escape(str(info.get("name", "?"))[:60])
            self.state.set_error(
                f"session {entry.key} is on structure {name!r}, which is not bundled or kept here; "
                "upload that mesh to inspect it"
            )
            return
        if structure is not current or settings != self.state.settings:
            if structure is not current:
                self.structure_dd.value = self._label_of(structure)
            self.settings_controls.show(settings)
            self._load(structure, settings)

    # -- lifecycle -------------------------------------------------------------------------------------------
    def url(self) -> str:
        """The address to open (with the token, when there is one)."""
        host = "localhost" if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        base = f"http://{host}:{self.port}/"
        return f"{base}?token={self.guard.token}" if self.guard.token else base

    def stop(self) -> None:
        self.publisher.stop()
        self.state.close()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.server.stop()


def serve(
    structure: str | Structure = "sphere",
    host: str = "127.0.0.1",
    port: int = 8080,
    sessions: str | Path = "sessions",
    settings: ModelSettings | None = None,
    engine: str = "auto",
    workers: int = 1,
    token: str | None = "auto",
    announce: Callable[[str], None] | None = None,
) -> int:
    """Run the workbench until SIGINT (exit code 130), SIGTERM or SIGHUP (0): runs are stopped and
    their files written, worker pools closed. `announce(url)` is told the address actually bound."""
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        received.append(signum)
        stop.set()

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            previous[sig] = signal.signal(sig, on_signal)
    try:
        bench = Workbench(
            structure,
            host,
            port,
            sessions,
            settings,
            engine,
            workers,
            verbose=False,
            token=token,
            strict_port=True,
        )
        try:
            (announce or (lambda u: print(u, file=sys.stderr)))(bench.url())
            while not stop.wait(1.0):
                pass
        finally:
            bench.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 130 if received and received[0] == signal.SIGINT else 0
