"""The Structure tab: pick a bundled structure or upload one (units, up axis), model settings, the grid
and reachable coverage said in words, and what this machine renders with."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import viser

from mocpp_app.app.controls import SettingsControls
from mocpp_app.app.mesh_parse import read_mesh_bytes
from mocpp_app.app.scene import frame_camera
from mocpp_app.app.words import duration, md_escape
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import (
    UNITS,
    UP_AXES,
    Structure,
    bundled_names,
    load_structure,
    unit_hint,
)
from mocpp_app.settings import ModelSettings

UPLOAD_MIME = ".stl,.obj,.ply,.off,.glb,.gltf"


class StructurePanel:
    """The Structure tab's controls (built in the current GUI container) and their callbacks.

    `bench` is the Workbench: its state, meshes, scene, executor, _guarded and _load."""

    def __init__(self, bench: Any, gui: viser.GuiApi) -> None:
        self.bench = bench
        self.state = bench.state
        self.meshes = bench.meshes
        self.uploads: dict[str, str] = {}  # structure dropdown label -> sha256 of a kept upload
        for sha in self.meshes.list():
            self.uploads[self.upload_label(sha)] = sha
        self.structure_dd = gui.add_dropdown(
            "structure",
            self.options(),
            initial_value=bundled_names()[0],
            hint="the structure to inspect: a bundled one or a mesh uploaded here (kept by its content)",
        )
        self.structure_dd.on_update(self._on_pick)
        self.upload = gui.add_upload_button(
            "Upload mesh",
            mime_type=UPLOAD_MIME,
            hint=f"STL, OBJ, PLY, OFF, GLB/GLTF up to {bench.max_upload_bytes / 2**20:.0f} MiB; "
            "kept with the sessions so runs on it can be reopened",
        )
        self.upload.on_upload(self._on_upload)
        self.units_dd = gui.add_dropdown(
            "upload units",
            list(UNITS),
            initial_value="m",
            hint="the length unit the file is written in (CAD exports are often mm); read as metres",
        )
        self.up_dd = gui.add_dropdown(
            "upload up axis",
            list(UP_AXES),
            initial_value="z",
            hint="the file's up direction (photogrammetry and many CAD tools write y up); shown z up",
        )
        self.units_dd.on_update(self._on_read_options)
        self.up_dd.on_update(self._on_read_options)
        self.structure_md = gui.add_markdown("loading…")
        frame = gui.add_button(
            "Frame structure", icon=viser.Icon.FOCUS_CENTERED, hint="fill the 3D view with the structure"
        )
        frame.on_click(self._on_frame)
        self.grid_cb = gui.add_checkbox("show grid", True, hint="draw the candidate waypoints")
        self.grid_cb.on_update(lambda _e: bench.scene.set_grid_visible(self.grid_cb.value))
        with gui.add_folder("Model settings", expand_by_default=False):
            self.settings_controls = SettingsControls(gui, self.state.settings, self._on_settings)
        with gui.add_folder("About this machine", expand_by_default=False):
            self.about_md = gui.add_markdown("engine: checking…")

    # -- choices ---------------------------------------------------------------------------------------
    def options(self) -> list[str]:
        return [*bundled_names(), *self.uploads]

    def by_label(self, label: str) -> Structure:
        """A structure the dropdown offered: a bundled name or a kept upload (never a path)."""
        if label in bundled_names():
            return load_structure(label)
        sha = self.uploads.get(label)
        if sha is None:
            raise MocppError(f"structure: {label[:40]!r} is not one of the choices offered; ignored")
        return self.meshes.load(sha)

    def upload_label(self, sha: str) -> str:
        return f"upload: {self.meshes.name_of(sha)} · {sha[:8]}"

    def label_of(self, structure: Structure) -> str:
        if structure.name in bundled_names() and structure.source != structure.name:
            return structure.name
        return next((lab for lab, sha in self.uploads.items() if sha == structure.sha256), structure.name)

    def offer_upload(self, sha: str) -> None:
        """Offer a kept upload in the dropdown (a reopened session's mesh)."""
        label = self.upload_label(sha)
        if label not in self.uploads:
            self.uploads[label] = sha
            self.structure_dd.options = self.options()

    # -- callbacks -------------------------------------------------------------------------------------
    def _on_frame(self, event: Any) -> None:
        with self.state.lock:
            structure = self.state.structure
        if structure is not None and event.client is not None:
            frame_camera(event.client, structure)

    def _on_pick(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return  # set from Python after an upload or a reopened session
        label = self.structure_dd.value
        with self.state.lock:
            current = self.state.structure
        if current is not None and label in (current.name, self.label_of(current)):
            return

        def job() -> None:
            self.bench._load(self.by_label(label))

        self.bench.executor.submit(self.bench._guarded, job)

    def _on_upload(self, event: Any) -> None:
        file = self.upload.value
        name, content = file.name, file.content
        # viser keeps the last upload as the button's value: drop it, the bytes live on in the job only.
        self.upload._impl.value = viser.UploadedFile(name="", content=b"")

        read = self.read_options()

        def job() -> None:
            # Parsed in a child process when big (mesh_parse): the server does not keep its garbage.
            structure = read_mesh_bytes(content, name, name=Path(name).stem, source=f"upload:{name}", **read)
            sha = self.meshes.keep(content, name, structure.name)
            if sha != structure.sha256:
                raise MocppError(f"{name}: the kept copy does not match the upload")
            label = self.upload_label(sha)
            self.uploads[label] = sha
            self.structure_dd.options = self.options()
            self.structure_dd.value = label
            self.bench._load(structure)

        self.bench.executor.submit(self.bench._guarded, job)

    def read_options(self) -> dict[str, str]:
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
        read = self.read_options()
        self.bench.executor.submit(
            self.bench._guarded, lambda: self.bench._load(self.meshes.load(current.sha256, **read))
        )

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
        self.bench.executor.submit(self.bench._guarded, self.state.build_grid, token)

    # -- what is shown -----------------------------------------------------------------------------------
    def update(self) -> None:
        """The structure, its grid and reachable coverage, in words."""
        with self.state.lock:
            s, prob, status = self.state.structure, self.state.problem, self.state.grid_status
        if s is None:
            return
        ext = " × ".join(f"{x:.2f}" for x in s.extents)
        lines = [
            f"**{md_escape(s.name)}**: {s.triangles} triangles, {ext} m, area {s.area:.1f} m²",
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
            lines.append(f"<span style='color:#b26a00'>{md_escape(hint)}; or pick them below</span>")
        self.structure_md.content = "  \n".join(lines)

    def _reachable_words(self) -> str:
        with self.state.lock:
            r = dict(self.state.reachable or {})
            current = r.get("token") == self.state._build_token
        if not r or not current:
            return "reachable coverage: after the grid"
        if r["status"] == "computing":
            took = time.monotonic() - r["started"]
            done = r.get("fraction_done")
            if not done:
                return f"reachable coverage: computing in the background ({duration(took)} so far)…"
            left = took * (1.0 - done) / done
            return (
                f"reachable coverage: computing in the background: {100 * done:.0f} % · "
                f"about {duration(left)} left"
            )
        if r["status"] == "failed":
            return f"reachable coverage: not computed ({md_escape(r['error'])})"
        return (
            f"reachable coverage: **{100 * r['fraction']:.1f} %** of the area "
            "(<span style='color:#8060c8'>■</span> no candidate waypoint sees the rest)"
        )
