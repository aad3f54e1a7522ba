"""GUI controls generated from declarations: ModelSettings' dataclass fields and planners' Params.

Nothing here lists which settings or parameters exist, so a new setting or planner parameter shows
up in the workbench without touching it. What the declarations do not carry (an operator's plain
words for a name, and units the declarations leave out) is mapped here by name; a name without an
entry is shown as the name with spaces and still gets its declared help as the hover hint.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import viser

from mocpp_app.planners.base import Param
from mocpp_app.settings import ModelSettings

# Plain names for planners (the dropdown shows these; the value sent to the planner is the name).
PLANNER_WORDS = {
    "nsga2": "NSGA-II (evolutionary)",
    "moead": "MOEA/D (evolutionary)",
    "circling": "Circling sweeps",
    "sampling": "Sampling + tour IP",
}

# Model settings: (plain words, unit). The unit falls back to the field's declared "unit".
SETTING_WORDS: dict[str, tuple[str, str]] = {
    "pad": ("grid padding", "m"),
    "buffer": ("closest waypoint to structure", "m"),
    "volume_scaling": ("grid density", "cells"),
    "safety_buffer": ("collision distance", "m"),
    "snapshot_spacing": ("photo spacing along path", "m"),
    "resolution": ("camera image width", "px"),
    "fov_deg": ("camera field of view", "deg"),
    "near": ("camera near limit", "m"),
    "far": ("camera far limit", "m"),
    "w_trans": ("energy per metre flown", "per m"),
    "w_rot": ("energy per turn", "× (1 − cos)"),
    "collision_factor": ("collision cost", "× box side"),
    "max_incidence_deg": ("max. view angle off square-on", "deg"),
    "max_gsd_mm": ("max. ground sample distance", "mm/px"),
    "drop_far_points": ("drop waypoints that see nothing", ""),
}

# Planner parameters: (plain words, unit), shared by every planner declaring the name.
PARAM_WORDS: dict[str, tuple[str, str]] = {
    "pop_size": ("population", "plans"),
    "generations": ("generations", ""),
    "evaluations": ("evaluation budget", "plans"),
    "neighbourhood": ("neighbourhood size", "subproblems"),
    "delta": ("mating in neighbourhood", "probability"),
    "p_mutation": ("mutation", "probability"),
    "mutation": ("mutation operators", ""),
    "p_crossover": ("crossover", "probability"),
    "seeded": ("start from sweep plans", ""),
    "p_seeded": ("share of sweep plans at start", "probability"),
    "seed_all": ("every sweep plan in the start", ""),
    "seed_spirals": ("add spiral sweeps to the start", ""),
    "energy_cap": ("cap energy at the densest sweep", ""),
    "refine": ("refine the plans found (remove detours)", ""),
    "refine_seconds": ("refinement time limit", "s"),
    "refine_plans": ("plans to refine", "plans"),
    "refine_evaluations": ("refinement budget", "plans scored"),
    "trim": ("add the front plans' shortened ends", ""),
    "operators": ("operator set", ""),
    "f": ("coverage targets f", "0–1, comma-separated"),
    "f_max": ("largest coverage target", "0–1; 0 = reachable"),
    "f_count": ("number of coverage targets", ""),
    "starts": ("random starts", ""),
    "start": ("one start position x,y,z", "m"),
    "k": ("roadmap neighbours k", ""),
    "k_missing": ("neighbours of a new view", ""),
    "epsilon": ("switch to missing views within", "coverage"),
    "stall_gain": ("stall threshold per 64 samples", "coverage"),
    "missing_attempts": ("missing-view attempts", "0 = no limit"),
    "max_samples": ("samples per start, at most", ""),
    "batch": ("samples computed together", ""),
    "turn_cost": ("turn cost estimate", "× w_rot"),
    "shortcut": ("drop redundant waypoints", ""),
    "ip_time_limit": ("integer program time limit", "CPU s"),
    "ip_max_nodes": ("integer program node limit", "0 = no limit"),
    "reachable": ("aim at reachable coverage", ""),
    "parallel": ("parallel processes", "0 = one per core"),
}


def planner_label(name: str, cls: type | None = None) -> str:
    """The operator's name for a planner (the registered name when nothing better is known)."""
    return PLANNER_WORDS.get(name) or (getattr(cls, "label", None) if cls is not None else None) or name


def _words(name: str, table: dict[str, tuple[str, str]], unit: str = "") -> tuple[str, str]:
    words, mapped = table.get(name, (name.replace("_", " "), ""))
    return words, mapped or unit


def setting_label(f: dataclasses.Field) -> str:
    """ "grid padding (m)": plain words and the unit of one ModelSettings field."""
    words, unit = _words(f.name, SETTING_WORDS, f.metadata.get("unit") or "")
    return f"{words} ({unit})" if unit else words


def param_label(p: Param) -> str:
    words, unit = _words(p.name, PARAM_WORDS)
    return f"{words} ({unit})" if unit else words


def _range(low: Any, high: Any, unit: str) -> str:
    if low is None and high is None:
        return ""
    u = f" {unit}" if unit and not unit[0].isdigit() and "=" not in unit else ""
    lo = "" if low is None else f"{low:g}"
    hi = "" if high is None else f"{high:g}"
    return f" Range {lo}…{hi}{u}."


def setting_hint(f: dataclasses.Field) -> str:
    """Hover help of a setting: its declared help, unit, range and the CLI flag that sets it."""
    _, unit = _words(f.name, SETTING_WORDS, f.metadata.get("unit") or "")
    text = (f.metadata.get("help") or f.name.replace("_", " ")).rstrip(".")
    text = text[0].upper() + text[1:] + "."
    text += _range(f.metadata.get("low"), f.metadata.get("high"), unit)
    return text + f" CLI: --{f.name.replace('_', '-')}"


def param_hint(p: Param) -> str:
    _, unit = _words(p.name, PARAM_WORDS)
    text = (p.help or p.name.replace("_", " ")).rstrip(".")
    text = text[0].upper() + text[1:] + "."
    if p.choices is None:
        text += _range(p.low, p.high, unit)
    return text + f" CLI: --{p.name.replace('_', '-')}"


def _step(value: float, low: float | None, high: float | None) -> float:
    """The input's step (viser derives the digits it keeps from it): fine enough for the default's
    own digits (a 2.5 mm GSD limit, a 0.05 energy weight) and for the range."""
    if isinstance(value, int) and not isinstance(value, bool):
        return 1
    span = (high - low) if low is not None and high is not None else abs(value) or 1.0
    by_span = 10.0 ** round(math.log10(max(span, 1e-6)) - 3)
    by_value = 10.0 ** (math.floor(math.log10(abs(value))) - 2) if value else 0.1
    return min(by_span, by_value)


class SettingsControls:
    """One input per ModelSettings field (checkbox for bools, number for the rest).

    `on_change(event)` gets viser's event; `event.client` is None when the value was set from Python.
    """

    def __init__(self, gui: viser.GuiApi, settings: ModelSettings, on_change: Callable[[Any], None]) -> None:
        self.handles: dict[str, Any] = {}
        for f in dataclasses.fields(ModelSettings):
            value = getattr(settings, f.name)
            label, hint = setting_label(f), setting_hint(f)
            if isinstance(value, bool):
                h = gui.add_checkbox(label, value, hint=hint)
            else:
                low, high = f.metadata.get("low"), f.metadata.get("high")
                h = gui.add_number(label, value, min=low, max=high, step=_step(value, low, high), hint=hint)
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
    """One input for a declared planner parameter, labelled in plain words with its unit."""
    label, hint = param_label(p), param_hint(p)
    if p.choices is not None:
        return gui.add_dropdown(label, [str(c) for c in p.choices], initial_value=str(p.default), hint=hint)
    if p.kind is bool:
        return gui.add_checkbox(label, p.default, hint=hint)
    if p.kind in (int, float):
        return gui.add_number(
            label, p.default, min=p.low, max=p.high, step=_step(p.default, p.low, p.high), hint=hint
        )
    if p.kind is tuple:
        return gui.add_text(label, ",".join(str(x) for x in p.default), hint=hint)
    return gui.add_text(label, str(p.default), hint=hint)


class PlannerControls:
    """A folder of inputs per registered planner (only the chosen one visible); a planner without
    parameters gets a line saying so instead of an empty folder."""

    def __init__(self, gui: viser.GuiApi, planners: dict[str, type]) -> None:
        self.planners = planners
        self.folders: dict[str, Any] = {}
        self.handles: dict[str, dict[str, Any]] = {}
        for name, cls in planners.items():
            if cls.params:
                folder = gui.add_folder(f"{planner_label(name, cls)}: parameters", visible=False)
                with folder:
                    self.handles[name] = {p.name: param_control(gui, p) for p in cls.params}
            else:
                what = (cls.__doc__ or "").strip().splitlines()[0].rstrip(".") if cls.__doc__ else ""
                folder = gui.add_markdown(
                    f"<small>{planner_label(name, cls)} has no parameters"
                    + (f": {what[0].lower() + what[1:]}." if what else ".")
                    + "</small>",
                    visible=False,
                )
                self.handles[name] = {}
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
