"""The workbench's mission export panel (issue 15): the shown plan as a flight-ready mission file.

The file is built by `missions.build_mission` from exactly the plan the Inspect panel shows (the
same `mocpp-plan/1` document "Download plan" gives), so the workbench and `mocpp export --format`
write the same bytes for the same options. The georeference an operator types (origin, bearing,
altitude mode) belongs to the run: it is kept as `<sessions>/<run id>/mission.json` (atomic write)
and put back in the panel whenever a plan of that run is selected, also after a restart.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import viser

from mocpp_app.app.words import md_escape
from mocpp_app.errors import MocppError
from mocpp_app.missions import FORMATS, MissionOptions, build_mission
from mocpp_app.missions.georef import ALTITUDE_MODES, parse_origin
from mocpp_app.runs import SessionStore, read_json, write_json_atomic

MISSION_FILE = "mission.json"
MISSION_FORMAT = "mocpp-mission-options/1"
_DESCRIPTIONS = {
    "json": "json: mocpp plan file",
    "qgc": "qgc: QGroundControl .plan",
    "wpl": "wpl: QGC WPL 110 (Mission Planner)",
    "kmz": "kmz: DJI WPML",
    "csv": "csv: waypoints + snapshot poses",
}
FORMAT_LABELS = {f: _DESCRIPTIONS.get(f, f) for f in FORMATS}  # every format missions offers
DIRECTIONS = ("as planned", "reversed")
KEPT = ("origin", "bearing", "altitude_mode", "speed")  # what is kept with the session


def _plain(message: str) -> str:
    """The CLI's wording without its option dashes (`--origin` -> `origin`)."""
    return message.replace("--", "")


def mission_path(sessions: SessionStore, run_key: str) -> Path:
    """`<sessions>/<run id>/mission.json` (the id checked by the store: it never leaves the folder)."""
    return sessions.path(run_key).parent / MISSION_FILE


def load_kept(sessions: SessionStore, run_key: str) -> dict[str, Any] | None:
    """The georeference kept with a run, checked; None when there is none or it is unusable."""
    try:
        path = mission_path(sessions, run_key)
    except MocppError:
        return None
    if not path.is_file():
        return None
    try:
        doc = read_json(path, "mission options", max_bytes=64 * 1024)
    except MocppError:
        return None
    if not isinstance(doc, dict) or doc.get("format") != MISSION_FORMAT:
        return None
    out: dict[str, Any] = {}
    origin = doc.get("origin")
    if origin is None or origin == "":
        out["origin"] = ""
    elif isinstance(origin, str) and len(origin) < 100:
        try:
            parse_origin(origin)
            out["origin"] = origin
        except MocppError:
            return None
    else:
        return None
    for k in ("bearing", "speed"):
        v = doc.get(k)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            return None
        out[k] = float(v)
    if doc.get("altitude_mode") not in ALTITUDE_MODES:
        return None
    out["altitude_mode"] = doc["altitude_mode"]
    return out


class MissionPanel:
    """The "Mission" folder: format, georeference, route options, Download mission, summary.

    `plan_doc(expect)` returns the shown plan's mocpp-plan/1 document (refusing when the selection
    changed); `shown()` the (run key, uid) the Inspect panel shows; `structure()` the shown mesh
    (used to check a return-to-start leg)."""

    def __init__(
        self,
        gui: viser.GuiApi,
        sessions: SessionStore,
        shown: Callable[[], tuple[str, str] | None],
        plan_doc: Callable[[tuple[str, str]], dict[str, Any]],
        structure: Callable[[], Any],
        submit: Callable[[Callable[[], None]], None],
    ) -> None:
        self.sessions = sessions
        self._shown, self._plan_doc, self._structure, self._submit = shown, plan_doc, structure, submit
        self._loaded_for: str | None = None
        self.last: tuple[str, bytes, dict[str, Any]] | None = None  # last file built (tests read it)
        self.folder = gui.add_folder("Mission export", expand_by_default=False)
        with self.folder:
            self.format_dd = gui.add_dropdown(
                "format",
                list(FORMAT_LABELS.values()),
                initial_value=FORMAT_LABELS["qgc"],
                hint="what the mission is for; qgc, wpl and kmz need an origin",
            )
            self.origin_in = gui.add_text(
                "origin lat, lon, alt",
                "",
                hint="degrees WGS84, degrees, metres: where the mesh's (0, 0, 0) is on Earth",
            )
            self.bearing_in = gui.add_number(
                "bearing of +x (deg)",
                90.0,
                min=-360.0,
                max=360.0,
                step=0.1,
                hint="direction of the mesh's +x axis, degrees clockwise from north (90 = east)",
            )
            self.alt_dd = gui.add_dropdown(
                "altitude",
                list(ALTITUDE_MODES),
                initial_value="relative",
                hint="relative: above the origin (drones); amsl: absolute; depth: AUV, below the surface",
            )
            self.speed_in = gui.add_number(
                "speed (m/s)", 1.0, min=0.1, max=30.0, step=0.1, hint="flight speed along the edges"
            )
            self.start_in = gui.add_number(
                "start waypoint",
                0,
                min=0,
                max=100000,
                step=1,
                hint="a closed loop can start at any waypoint; an open path at its first or last",
            )
            self.direction_dd = gui.add_dropdown(
                "direction", list(DIRECTIONS), initial_value=DIRECTIONS[0], hint="fly the path backwards"
            )
            self.return_cb = gui.add_checkbox(
                "return to start", False, hint="add a transit leg back to the start (checked for collisions)"
            )
            self.button = gui.add_button("Download mission", icon=viser.Icon.DOWNLOAD, disabled=True)
            self.summary_md = gui.add_markdown("select a plan to export it as a mission")
        self.button.on_click(self._on_download)
        for h in (self.origin_in, self.bearing_in, self.alt_dd, self.speed_in):
            h.on_update(self._on_kept_change)

    # -- what is kept with the session --------------------------------------------------------------
    def kept_values(self) -> dict[str, Any]:
        return {
            "origin": self.origin_in.value.strip(),
            "bearing": float(self.bearing_in.value),
            "altitude_mode": self.alt_dd.value,
            "speed": float(self.speed_in.value),
        }

    def _on_kept_change(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set from Python (a run's kept options put back)
        shown = self._shown()
        if shown is not None:
            self._submit(lambda: self.save(shown[0]))

    def save(self, run_key: str) -> None:
        """Keep the georeference with the run (ignored when the origin does not parse yet)."""
        values = self.kept_values()
        if values["origin"]:
            try:
                parse_origin(values["origin"])
            except MocppError:
                return
        write_json_atomic(mission_path(self.sessions, run_key), {"format": MISSION_FORMAT, **values})

    def on_selection(self, run_key: str | None) -> None:
        """A plan of `run_key` is shown (None: nothing is): enable Download, put back what was kept."""
        self.button.disabled = run_key is None
        if run_key is None:
            self.summary_md.content = "select a plan to export it as a mission"
            self._loaded_for = None
            return
        if run_key == self._loaded_for:
            return
        self._loaded_for = run_key
        kept = load_kept(self.sessions, run_key)
        if kept is None:
            return
        self.origin_in.value = kept["origin"]
        self.bearing_in.value = kept["bearing"]
        self.alt_dd.value = kept["altitude_mode"]
        self.speed_in.value = max(0.1, min(30.0, kept["speed"]))

    # -- building the file ----------------------------------------------------------------------------
    def options(self) -> tuple[str, MissionOptions]:
        fmt = next(k for k, v in FORMAT_LABELS.items() if v == self.format_dd.value)
        text = self.origin_in.value.strip()
        origin = parse_origin(text) if text else None
        opts = MissionOptions(
            origin=origin,
            bearing=float(self.bearing_in.value),
            altitude_mode=self.alt_dd.value,
            speed=float(self.speed_in.value),
            start_waypoint=int(self.start_in.value),
            reverse=self.direction_dd.value == DIRECTIONS[1],
            return_to_start=bool(self.return_cb.value),
            structure=self._structure(),
        )
        return fmt, opts

    def build(self, expect: tuple[str, str]) -> tuple[str, bytes, dict[str, Any]]:
        """The mission file of the plan `expect` names with the panel's options (MocppError: one line)."""
        fmt, opts = self.options()
        try:
            doc = self._plan_doc(expect)
        except MocppError as exc:
            raise MocppError(str(exc).replace("Download plan", "Download mission")) from None
        name, data, summary = build_mission(doc, fmt, opts)
        run_key = expect[0]
        tag = Path(name).suffix
        plan = doc.get("source", {})
        pid = plan.get("plan_id")
        name = f"{run_key}-plan{pid if pid is not None else '-' + str(plan.get('plan_uid', ''))[:12]}{tag}"
        self.last = (name, data, summary)
        return name, data, summary

    def say(self, summary: dict[str, Any] | None, error: str = "") -> None:
        if error:
            self.summary_md.content = f"<span style='color:#c62828'>⚠ {md_escape(_plain(error))}</span>"
            return
        assert summary is not None
        lines = [md_escape(summary.get("line") or f"{summary.get('format')} file written")]
        for w in summary.get("warnings") or []:
            lines.append(f"<span style='color:#b26a00'>⚠ {md_escape(_plain(w))}</span>")
        self.summary_md.content = "  \n".join(lines)

    def _on_download(self, event: Any) -> None:
        client = event.client
        expect = self._shown()

        def job() -> None:
            if expect is None:
                self.say(None, "select a plan first")
                return
            try:
                name, data, summary = self.build(expect)
            except MocppError as exc:
                self.say(None, str(exc))
                return
            self.save(expect[0])
            self.say(summary)
            if client is not None:
                client.send_file_download(name, data, save_immediately=True)

        self._submit(job)
