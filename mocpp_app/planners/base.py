"""The planner interface (after OMPL's solve(termination) and pymoo's Algorithm/Callback/Result).

A planner declares its parameters (`Param`, with ranges) so the CLI and the workbench build their
controls generically; `solve` streams a `Progress` per generation to a callback and returns a
`PlannerResult`. Same problem, params and seed: same result.
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mocpp_app.errors import MocppError


@dataclass(frozen=True)
class Param:
    """A declared planner parameter: type, default, suggested range, help."""

    name: str
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    choices: tuple | None = None

    @property
    def kind(self) -> type:
        return type(self.default)

    def parse(self, value: Any) -> Any:
        """Validate and convert a user value (CLI string, GUI value, JSON).

        Numbers must be finite (NaN and inf fail every range check), integers must be whole ("4.5"
        and 4.5 are refused, not truncated), booleans must say yes or no.
        """
        v = self._convert(value)
        if self.choices is not None and v not in self.choices:
            raise MocppError(f"parameter {self.name} must be one of {self.choices}, got {_show(value)}")
        numeric = isinstance(v, int | float) and not isinstance(v, bool)
        if numeric and (self.low is not None and v < self.low or self.high is not None and v > self.high):
            raise MocppError(f"parameter {self.name}={v} is outside [{self.low}, {self.high}]")
        return v

    def _convert(self, value: Any) -> Any:
        wanted = _KIND_WORDS.get(self.kind, "a " + self.kind.__name__)
        bad = MocppError(f"parameter {self.name} must be {wanted}, got {_show(value)}")
        if self.kind is bool:
            if isinstance(value, bool):
                return value
            word = str(value).strip().lower()
            if word in ("1", "true", "yes", "on"):
                return True
            if word in ("0", "false", "no", "off", ""):
                return False
            raise bad
        if self.kind is int:
            if isinstance(value, bool):
                raise bad
            if isinstance(value, float):
                if not math.isfinite(value) or not value.is_integer():
                    raise bad
                return int(value)
            try:
                return int(str(value).strip()) if isinstance(value, str) else int(value)
            except (TypeError, ValueError, OverflowError):
                raise bad from None
        if self.kind is float:
            if isinstance(value, bool):
                raise bad
            try:
                v = float(value.strip() if isinstance(value, str) else value)
            except (TypeError, ValueError, OverflowError):
                raise bad from None
            if not math.isfinite(v):
                raise bad
            return v
        if self.kind is tuple:
            items = value.split(",") if isinstance(value, str) else value
            if isinstance(value, str) and not value.strip():
                return ()
            try:
                v = tuple(float(x) for x in items)
            except (TypeError, ValueError, OverflowError):
                raise bad from None
            if not all(math.isfinite(x) for x in v) or any(isinstance(x, bool) for x in items):
                raise bad
            return v
        if self.kind is str:
            if not isinstance(value, str):
                raise bad
            return value
        try:
            return self.kind(value)
        except (TypeError, ValueError):
            raise bad from None


_KIND_WORDS = {
    bool: "true or false",
    int: "an integer",
    float: "a finite number",
    tuple: "comma-separated finite numbers",
    str: "a string",
}


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass
class Termination:
    """When to stop: any limit reached, or `cancel` set (from another thread, e.g. the workbench)."""

    max_generations: int | None = None
    max_evaluations: int | None = None
    max_seconds: float | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    started: float = field(default_factory=time.monotonic)

    def should_stop(self, generation: int = 0, evaluations: int = 0) -> bool:
        if self.cancel.is_set():
            return True
        if self.max_generations is not None and generation >= self.max_generations:
            return True
        if self.max_evaluations is not None and evaluations >= self.max_evaluations:
            return True
        return self.max_seconds is not None and time.monotonic() - self.started >= self.max_seconds

    def fraction(self, generation: int = 0, evaluations: int = 0) -> float | None:
        """How far along the run is (0..1) by the tightest limit, for progress bars and ETAs."""
        parts = []
        if self.max_generations:
            parts.append(generation / self.max_generations)
        if self.max_evaluations:
            parts.append(evaluations / self.max_evaluations)
        if self.max_seconds:
            parts.append((time.monotonic() - self.started) / self.max_seconds)
        return min(1.0, max(parts)) if parts else None


@dataclass(frozen=True)
class PlanRecord:
    """One plan a planner returns, with its scores."""

    waypoints: np.ndarray  # (N, 3)
    waypoint_ids: tuple[int, ...] | None
    coverage_score: float
    energy: float
    collisions: int

    @property
    def objectives(self) -> tuple[float, float]:
        return (self.coverage_score, self.energy)


@dataclass(frozen=True)
class Progress:
    """What a planner reports once per generation (its named progress properties)."""

    generation: int
    evaluations: int  # real evaluations so far
    elapsed_s: float
    population: np.ndarray  # (n, 2) objectives (coverage_score, energy) of the current population
    front: np.ndarray  # (m, 2) non-dominated objectives so far
    hypervolume: float
    fraction: float | None = None  # 0..1 of the termination budget, when known
    message: str = ""
    plans: tuple[PlanRecord, ...] = ()  # the front's plans, when known (partial run files, workbench)

    def to_dict(self) -> dict[str, Any]:
        return {
            "generation": self.generation,
            "evaluations": self.evaluations,
            "elapsed_s": round(self.elapsed_s, 3),
            "hypervolume": round(float(self.hypervolume), 6),
            "front": [[round(float(c), 6), round(float(e), 6)] for c, e in self.front],
        }


ProgressCallback = Callable[[Progress], None]


@dataclass
class PlannerResult:
    """Everything a run produced: every plan returned, which are non-dominated, and the history."""

    planner: str
    params: dict[str, Any]
    seed: int
    plans: list[PlanRecord]
    history: list[Progress]
    evaluations: int
    runtime_s: float
    cancelled: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # planner-specific report (e.g. IP sizes)

    def objectives(self) -> np.ndarray:
        return np.array([p.objectives for p in self.plans], dtype=float).reshape(-1, 2)

    def nondominated(self) -> np.ndarray:
        """Boolean mask of the plans on the front."""
        import moocore

        obj = self.objectives()
        return np.asarray(moocore.is_nondominated(obj), dtype=bool) if len(obj) else np.zeros(0, bool)


PLANNERS: dict[str, type[Planner]] = {}


class Planner(ABC):
    """Base of all planners: declare `name`, `label`, `params`; implement `solve`."""

    name: ClassVar[str]
    label: ClassVar[str]
    params: ClassVar[tuple[Param, ...]] = ()
    # Names of the Progress fields this planner fills in meaningfully (for GUIs and benchmarks).
    progress_properties: ClassVar[tuple[str, ...]] = ("generation", "evaluations", "hypervolume")
    # Whether the planner builds plans from the candidate grid (an empty grid is refused before a run).
    needs_grid: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "name", None):
            PLANNERS[cls.name] = cls

    @classmethod
    def resolve_params(cls, given: dict[str, Any] | None = None) -> dict[str, Any]:
        """Defaults overlaid with validated user values; unknown names are an error."""
        given = dict(given or {})
        known = {p.name: p for p in cls.params}
        unknown = set(given) - set(known)
        if unknown:
            raise MocppError(f"{cls.name} has no parameter(s) {', '.join(sorted(unknown))}")
        return {n: (p.parse(given[n]) if n in given else p.default) for n, p in known.items()}

    @classmethod
    def run_params(cls, given: dict[str, Any] | None = None) -> dict[str, Any]:
        """The parameters a run with `given` uses, as its run file records them: resolve_params, then
        whatever the planner derives from them (a preset overriding other parameters). A resumed
        experiment compares a run file against these, not against the parameters asked for."""
        return cls.resolve_params(given)

    @abstractmethod
    def solve(
        self,
        problem,
        params: dict[str, Any],
        seed: int,
        termination: Termination,
        callback: ProgressCallback | None = None,
    ) -> PlannerResult:
        """Run until `termination` says stop; call `callback` once per generation."""
