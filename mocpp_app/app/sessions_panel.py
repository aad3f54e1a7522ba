"""The Sessions tab: the kept run files (a table of the newest), and reopening one with its structure
and model settings (bundled, a kept upload, or the one shown)."""

from __future__ import annotations

import threading
from typing import Any

import viser

from mocpp_app.app.charts import PLANNER_NAMES
from mocpp_app.app.state import RunEntry
from mocpp_app.app.words import md_escape
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import bundled_names, load_structure, recorded_reading
from mocpp_app.settings import ModelSettings

SESSIONS_SHOWN = 12  # rows of the sessions table


class SessionsPanel:
    """The Sessions tab's controls and callbacks. `bench` is the Workbench (state, meshes, executor,
    _guarded, _load, and its structure and run panels)."""

    def __init__(self, bench: Any, gui: viser.GuiApi) -> None:
        self.bench = bench
        self.state = bench.state
        self._lock = threading.Lock()
        self._rows: dict[tuple, tuple[str, str]] = {}  # (id, mtime, size) -> (table row, dropdown label)
        self.ids: dict[str, str] = {}  # dropdown label -> session id
        self.sessions_dd = gui.add_dropdown(
            "session",
            ["(none)"],
            initial_value="(none)",
            hint="a kept run: date and time, structure, planner and the end of its id (newest first)",
        )
        refresh = gui.add_button(
            "Refresh list", icon=viser.Icon.REFRESH, hint="read the sessions folder again"
        )
        refresh.on_click(lambda _e: self.refresh())
        self.open_btn = gui.add_button(
            "Open session",
            icon=viser.Icon.FOLDER_OPEN,
            hint="show the chosen run's front with its structure and model settings",
        )
        self.open_btn.on_click(self.on_open)
        self.sessions_md = gui.add_markdown(f"folder: `{self.state.sessions.root}`")

    def refresh(self) -> None:
        with self._lock:  # one listing at a time: an older one never lands after a newer one
            self._refresh_locked()

    def _refresh_locked(self) -> None:
        checked = self.state.sessions.list_checked()
        ids = [sid for sid, error in checked if error is None]
        bad = [(sid, error) for sid, error in checked if error is not None]
        labels: dict[str, str] = {}
        for sid in ids:
            label = self._label(sid)
            labels[label if label not in labels else sid] = sid
        self.ids = labels
        opts = list(labels) or ["(none)"]
        if tuple(self.sessions_dd.options) != tuple(opts):
            self.sessions_dd.options = opts
        self.open_btn.disabled = not ids
        text = f"{len(ids)} session(s) in `{md_escape(str(self.state.sessions.root))}`"
        if bad:
            text += f"  \n{len(bad)} unreadable, not listed; first: {md_escape(str(bad[0][1])[:160])}"
        rows = [self._row(sid) for sid in ids[:SESSIONS_SHOWN]]
        rows = [r for r in rows if r]
        if rows:
            text += (
                "\n\n| session | structure | planner | status | front | HV |\n|---|---|---|---|---|---|\n"
                + "\n".join(rows)
            )
            if len(ids) > SESSIONS_SHOWN:
                text += f"\n\n(newest {SESSIONS_SHOWN} shown; all are in the list above)"
        self.sessions_md.content = text

    def session_id(self, value: str) -> str:
        """The session id a dropdown value names (scripts may also set the id itself)."""
        return self.ids.get(value, value)

    def _label(self, sid: str) -> str:
        return self._described(sid)[1] or sid

    def _row(self, sid: str) -> str:
        return self._described(sid)[0]

    def _described(self, sid: str) -> tuple[str, str]:
        """(table row, dropdown label) of one session (cached by the run file's mtime and size)."""
        try:
            st = self.state.sessions.path(sid).stat()
        except (MocppError, OSError):
            return "", ""
        key = (sid, st.st_mtime_ns, st.st_size)
        row = self._rows.get(key)
        if row is None:
            try:
                run = self.state.sessions.load(sid)
            except MocppError:
                return "", ""
            planner = run["planner"].get("name", "?")
            running = sid in {e.key for e in self.state.running()}
            status = "cancelled" if run.get("cancelled") else ("running" if running else "done")
            front = sum(1 for p in run["plans"] if p.get("nondominated"))
            hv = run.get("hypervolume")
            when = f"{sid[:4]}-{sid[4:6]}-{sid[6:8]} {sid[9:11]}:{sid[11:13]}" if sid[:8].isdigit() else "?"
            structure = str(run["structure"].get("name", "?"))[:24]
            line = (
                f"| {when} `{sid[-6:]}` | {md_escape(structure)} "
                f"| {md_escape(PLANNER_NAMES.get(planner, planner))} | {status} | {front} "
                f"| {'–' if hv is None else f'{hv:.2f}'} |"
            )
            label = f"{when} · {structure} · {PLANNER_NAMES.get(planner, planner)} · {sid[-6:]}"
            row = (line, label)
            if status != "running":
                self._rows[key] = row
        return row

    def on_open(self, event: Any) -> None:
        sid = self.session_id(self.sessions_dd.value)
        if sid == "(none)":
            return

        def job() -> None:
            entry = self.state.reopen(sid)
            self.state.set_error("")  # an earlier failure is no longer the news
            self.adopt_structure(entry)
            self.bench.run_panel.run_md.content = (
                f"reopened `{sid}` ({md_escape(entry.describe())}, {len(entry.plans())} plans)"
            )

        self.bench.executor.submit(self.bench._guarded, job)

    def adopt_structure(self, entry: RunEntry) -> None:
        """Show a reopened run's structure and settings: bundled, a kept upload, or the one shown now."""
        panel = self.bench.structure_panel
        meshes = self.bench.meshes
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
        if structure is None and meshes.has(entry.structure_sha):
            read = recorded_reading(info)
            structure = meshes.load(entry.structure_sha, **read)
            panel.offer_upload(entry.structure_sha)
        if structure is None:
            name = md_escape(str(info.get("name", "?"))[:60])
            self.state.set_error(
                f"session {entry.key} is on structure {name!r}, which is not bundled or kept here; "
                "upload that mesh to inspect it"
            )
            return
        if structure is not current or settings != self.state.settings:
            if structure is not current:
                panel.structure_dd.value = panel.label_of(structure)
            panel.settings_controls.show(settings)
            self.bench._load(structure, settings)
