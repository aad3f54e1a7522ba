"""GUI controls generated from declarations: ModelSettings' dataclass fields and planners' Params.

Nothing here lists settings or parameters by hand, so a new setting or planner parameter shows up in
the workbench without touching it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import viser

from mocpp_app.planners.base import Param
from mocpp_app.settings import ModelSettings


def _label(name: str) -> str:
    return name.replace("_", " ")


def _step(value: float, low: float | None, high: float | None) -> float:
    if isinstance(value, int) and not isinstance(value, bool):
        return 1
    span = (high - low) if low is not None and high is not None else abs(value) or 1.0
    return 10.0 ** round(math.log10(max(span, 1e-6)) - 3)


class SettingsControls:
    """One input per ModelSettings field (checkbox for bools, number for the rest).

    `on_change(event)` gets viser's event; `event.client` is None when the value was set from Python.
    """

    def __init__(self, gui: viser.GuiApi, settings: ModelSettings, on_change: Callable[[Any], None]) -> None:
        self.handles: dict[str, Any] = {}
        for f in dataclasses.fields(ModelSettings):
            value = getattr(settings, f.name)
            unit = f.metadata.get("unit") or ""
            hint = f.metadata.get("help", "") + (f" ({unit})" if unit else "")
            if isinstance(value, bool):
                h = gui.add_checkbox(_label(f.name), value, hint=hint)
            else:
                low, high = f.metadata.get("low"), f.metadata.get("high")
                h = gui.add_number(
                    _label(f.name), value, min=low, max=high, step=_step(value, low, high), hint=hint
                )
            h.on_update(on_change)
            self.handles[f.name] = h

    def values(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(ModelSettings):
            v = self.handles[f.name].value
            out[f.name] = int(v) if f.type in ("int", int) else v
        return out

    def show(self, settings: ModelSettings) -> None:
        """Put these values in the inputs (a reopened session brings its settings)."""
        for f in dataclasses.fields(ModelSettings):
            h = self.handles[f.name]
            v = getattr(settings, f.name)
            if h.value != v:
                h.value = v


def param_control(gui: viser.GuiApi, p: Param) -> Any:
    """One input for a declared planner parameter."""
    hint = p.help + (f" [{p.low}, {p.high}]" if p.low is not None or p.high is not None else "")
    if p.choices is not None:
        return gui.add_dropdown(
            _label(p.name), [str(c) for c in p.choices], initial_value=str(p.default), hint=hint
        )
    if p.kind is bool:
        return gui.add_checkbox(_label(p.name), p.default, hint=hint)
    if p.kind in (int, float):
        return gui.add_number(
            _label(p.name), p.default, min=p.low, max=p.high, step=_step(p.default, p.low, p.high), hint=hint
        )
    if p.kind is tuple:
        return gui.add_text(_label(p.name), ",".join(str(x) for x in p.default), hint=hint)
    return gui.add_text(_label(p.name), str(p.default), hint=hint)


class PlannerControls:
    """A folder of inputs per registered planner (only the chosen one visible)."""

    def __init__(self, gui: viser.GuiApi, planners: dict[str, type]) -> None:
        self.planners = planners
        self.folders: dict[str, Any] = {}
        self.handles: dict[str, dict[str, Any]] = {}
        for name, cls in planners.items():
            folder = gui.add_folder(f"{getattr(cls, 'label', name)} parameters", visible=False)
            with folder:
                self.handles[name] = {p.name: param_control(gui, p) for p in cls.params}
            self.folders[name] = folder

    def show(self, name: str) -> None:
        for n, folder in self.folders.items():
            folder.visible = n == name

    def values(self, name: str) -> dict[str, Any]:
        """Raw values (Param.parse, via resolve_params, validates and converts them)."""
        cls = self.planners[name]
        out = {}
        for p in cls.params:
            v = self.handles[name][p.name].value
            if p.choices is not None:
                v = next((c for c in p.choices if str(c) == v), v)
            elif p.kind is tuple and isinstance(v, str):
                v = tuple(x for x in (s.strip() for s in v.split(",")) if x)  # "" is the empty tuple
            out[p.name] = v
        return out
