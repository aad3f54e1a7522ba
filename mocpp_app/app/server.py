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

import signal
import sys
import threading
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import plotly.graph_objects as go
import viser
from viser import _messages

from mocpp_app.app.access import ConnectionGuard, guarded_server
from mocpp_app.app.charts import ChartPublisher
from mocpp_app.app.compare_panel import ComparePanel
from mocpp_app.app.inputs import ClientMessageFilter
from mocpp_app.app.inspect_panel import InspectPanel
from mocpp_app.app.meshstore import MeshStore
from mocpp_app.app.mission_panel import MissionPanel
from mocpp_app.app.plotly_click import PlotlyClickBridge
from mocpp_app.app.run_panel import RunPanel
from mocpp_app.app.scene import SceneView, frame_camera
from mocpp_app.app.sessions_panel import SessionsPanel
from mocpp_app.app.state import RunEntry, Selection, WorkbenchState
from mocpp_app.app.structure_panel import StructurePanel
from mocpp_app.app.words import md_escape, progress_words
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import MAX_UPLOAD_BYTES, Structure, load_structure
from mocpp_app.runs import SessionStore
from mocpp_app.settings import ModelSettings

__all__ = ["Workbench", "progress_words", "serve"]


class Workbench:
    """One running workbench (what `mocpp serve` starts); tests drive it and read its `state`.

    The page's parts are panels (structure_panel, run_panel, sessions_panel, inspect_panel,
    compare_panel, mission); this class builds them, routes state changes and the publisher's ticks
    to them, and owns the server, executor and lifecycle.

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
        decimate: int | None = None,
        no_decimate: bool = False,
    ) -> None:
        self.state = WorkbenchState(
            SessionStore(sessions),
            settings,
            engine=engine,
            workers=workers,
            decimate=decimate,
            no_decimate=no_decimate,
        )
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
        self._build_gui()
        self.state.subscribe(self._on_state)
        self.publisher = ChartPublisher(self.state, self._publish, interval=chart_interval)
        self.publisher.start()
        self.server.on_client_connect(self._on_connect)
        self._load(initial)
        self.engine_line = ""
        self.executor.submit(self._guarded, self._say_engine)

    # -- GUI ------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.main_panel.dock_right()  # the 3D view lies between the front (left) and the controls
        gui.add_markdown("**mocpp workbench** — multiobjective coverage path planning")
        self.error_md = gui.add_markdown("", visible=False)
        self.engine_notice = gui.add_markdown("", visible=False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Structure"):
            self.structure_panel = StructurePanel(self, gui)
        with tabs.add_tab("Run"):
            self.run_panel = RunPanel(self, gui)
        with tabs.add_tab("Sessions"):
            self.sessions_panel = SessionsPanel(self, gui)
        with gui.add_folder("Inspect"):
            self.inspect_panel = InspectPanel(self, gui)
        self.mission = MissionPanel(
            gui,
            self.state.sessions,
            lambda: self._shown,
            lambda expect: self.state.export_plan(expect=expect)[1],
            lambda: self.state.structure,
            lambda fn: self.executor.submit(self._guarded, fn),
        )
        self.compare_panel = ComparePanel(self, gui)
        self.bridge = PlotlyClickBridge(
            self.server, self.inspect_panel.on_chart_click, self.inspect_panel.on_arrow_key
        )
        # The controls by the names tests and scripts reach them (each lives in its panel).
        sp, rp, ip = self.structure_panel, self.run_panel, self.inspect_panel
        self.structure_dd, self.upload, self.units_dd, self.up_dd = (
            sp.structure_dd,
            sp.upload,
            sp.units_dd,
            sp.up_dd,
        )
        self.structure_md, self.grid_cb, self.about_md = sp.structure_md, sp.grid_cb, sp.about_md
        self.settings_controls = sp.settings_controls
        self.planner_dd, self.planner_controls, self.seed_in = rp.planner_dd, rp.planner_controls, rp.seed_in
        self.start_btn, self.stop_btn, self.run_md = rp.start_btn, rp.stop_btn, rp.run_md
        self.sessions_dd, self.sessions_md = self.sessions_panel.sessions_dd, self.sessions_panel.sessions_md
        self.inspect_md, self.refine_secs, self.refine_md = ip.inspect_md, ip.refine_secs, ip.refine_md
        self._refresh_sessions()

    @property
    def _shown(self) -> tuple[str, str] | None:
        """(run key, uid) of the plan the Inspect panel shows."""
        return self.inspect_panel.shown

    @property
    def last_selection_ms(self) -> float | None:
        return self.inspect_panel.last_selection_ms

    def _on_connect(self, client: viser.ClientHandle) -> None:
        """GUI and scene are shared and replayed by viser; only the camera is per client."""
        with self.state.lock:
            structure = self.state.structure
        if structure is not None:
            frame_camera(client, structure)

    def _say_engine(self) -> None:
        """The engine line (issue 22) in About, and the slow-engine sentence as a notice at the top."""
        from mocpp_app.coverage.about import engine_summary, slow_engine_warning

        self.engine_line = engine_summary(self.state.engine, self.state.workers)
        self.about_md.content = "  \n".join(md_escape(part.strip()) for part in self.engine_line.split("|"))
        warning = slow_engine_warning(self.state.engine)
        if warning:
            self.engine_notice.content = f"<span style='color:#b26a00'>⚠ {md_escape(warning)}</span>"
        self.engine_notice.visible = bool(warning)

    def _show_error(self, message: str) -> None:
        self.error_md.content = (
            f"<span style='color:#c62828'>⚠ {md_escape(message)}</span>" if message else ""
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
        return self.structure_panel.by_label(label)

    # -- state changes and the publisher's ticks -----------------------------------------------------
    def _on_state(self, topic: str) -> None:
        if topic == "structure":
            with self.state.lock:
                structure = self.state.structure
            if structure is None:
                return
            self.scene.set_structure(structure)
            for client in self.server.get_clients().values():
                frame_camera(client, structure)
            self.inspect_panel.clear()
            self._show_error("")
            self.structure_panel.update()
        elif topic in ("grid", "settings"):
            self.structure_panel.update()
            with self.state.lock:
                prob = self.state.problem
            if topic == "grid" and prob is not None:
                self.scene.set_grid(prob.grid.points, prob.grid.spacing, self.grid_cb.value)
        elif topic == "error":
            with self.state.lock:
                msg = self.state.error
            self._show_error(msg)
            self.structure_panel.update()
        elif topic == "runs":
            self._refresh_sessions()
        elif topic == "reachable":
            self.scene.set_unreachable(self.state.reachable_mask())
            self.structure_panel.update()
            self.inspect_panel.refresh_text(force=True)
            self.inspect_panel.camera.refresh()  # the images colour unreachable triangles too

    def _publish(self, fig: go.Figure, keys: list[str]) -> None:
        """Throttled page update: chart, run status, progress, comparison table, slider range."""
        self.compare_panel.show_chart(fig, keys)
        shown = self.state.shown_run()
        self.run_panel.update(shown)
        self.compare_panel.update_compare()
        self.inspect_panel.update_slider()
        self.inspect_panel.refresh_text()
        self.inspect_panel.update_refine()
        with self.state.lock:
            computing = (self.state.reachable or {}).get("status") == "computing"
        if computing:
            self.structure_panel.update()
        self.inspect_panel.export_run_btn.disabled = shown is None

    # -- what tests and the panels call by name ----------------------------------------------------------
    def _submit_select(self, choose: Callable[[], Selection | None], t0: float | None = None) -> None:
        self.inspect_panel.submit_select(choose, t0)

    def _on_refine(self, event: Any) -> None:
        self.inspect_panel.on_refine(event)

    def _refresh_sessions(self) -> None:
        self.sessions_panel.refresh()

    def _on_open_session(self, event: Any) -> None:
        self.sessions_panel.on_open(event)

    def _adopt_session_structure(self, entry: RunEntry) -> None:
        self.sessions_panel.adopt_structure(entry)

    # -- lifecycle -------------------------------------------------------------------------------------------
    def url(self) -> str:
        """The address to open (with the token, when there is one)."""
        host = "localhost" if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        base = f"http://{host}:{self.port}/"
        return f"{base}?token={self.guard.token}" if self.guard.token else base

    def stop(self) -> None:
        self.publisher.stop()
        self.inspect_panel.close()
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
    decimate: int | None = None,
    no_decimate: bool = False,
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
            decimate=decimate,
            no_decimate=no_decimate,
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
