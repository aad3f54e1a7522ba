"""Model settings: one dataclass holding the reference model's numbers, all user-settable.

Every field carries its help text, so the CLI and the workbench build their controls from it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from numpy import bool_ as np_bool

from mocpp_app.errors import MocppError


def _f(default: float, help: str, low: float | None = None, high: float | None = None, unit: str = ""):
    return field(default=default, metadata={"help": help, "low": low, "high": high, "unit": unit})


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera fixed on the robot: pitch 0 looks horizontally, -90 straight down."""

    name: str
    pitch_deg: float
    fov_deg: float = 46.0
    resolution: int = 1024
    near: float = 0.1
    far: float = 10.0

    @property
    def tan_half_fov(self) -> float:
        return math.tan(math.radians(self.fov_deg) / 2.0)


@dataclass(frozen=True)
class ModelSettings:
    """Grid, camera, energy and safety numbers of the inspection model (reference defaults)."""

    pad: float = _f(4.0, "grid padding around the bounding box in x, y and on top", 0.0, 50.0, "m")
    buffer: float = _f(2.0, "no candidate waypoint closer than this to the structure", 0.0, 20.0, "m")
    volume_scaling: float = _f(1000.0, "about this many grid cells fill the padded box", 10.0, 1e5)
    safety_buffer: float = _f(1.5, "an edge closer than this to the structure collides", 0.0, 20.0, "m")
    snapshot_spacing: float = _f(2.0, "distance between snapshots along an edge", 0.1, 50.0, "m")
    resolution: int = field(
        default=1024, metadata={"help": "camera image size in pixels (square)", "low": 16, "high": 4096}
    )
    fov_deg: float = _f(46.0, "camera field of view (square)", 1.0, 170.0, "deg")
    near: float = _f(0.1, "camera near plane (depth along the view axis)", 0.001, 100.0, "m")
    far: float = _f(10.0, "camera far plane (depth along the view axis)", 0.01, 1000.0, "m")
    w_trans: float = _f(0.1, "energy per metre travelled", 0.0, 100.0)
    w_rot: float = _f(1.0, "energy weight of a turn, times (1 - cos angle)", 0.0, 100.0)
    collision_factor: float = _f(2.0, "a colliding edge costs this times the longest box side", 0.0, 100.0)
    drop_far_points: bool = field(
        default=True,
        metadata={
            "help": "drop grid points with no geometry within the far plane",
            "low": None,
            "high": None,
        },
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool | np_bool):
                    raise MocppError(f"setting {f.name} must be true or false, got {value!r}")
                continue
            if f.type not in ("float", float, "int", int):
                continue  # e.g. an optional or text field: its own checks apply
            if isinstance(value, bool | np_bool) or not isinstance(value, numbers.Real):
                raise MocppError(f"setting {f.name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise MocppError(f"setting {f.name} must be a finite number, got {value!r}")
            if f.type in ("int", int):
                if not isinstance(value, numbers.Integral) and not float(value).is_integer():
                    raise MocppError(f"setting {f.name} must be a whole number, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                object.__setattr__(self, f.name, float(value))  # plain floats: JSON-ready
            low, high = f.metadata.get("low"), f.metadata.get("high")
            if low is not None and value < low or high is not None and value > high:
                raise MocppError(f"setting {f.name}={value} is outside [{low}, {high}]")
        if self.near >= self.far:
            raise MocppError(f"near plane {self.near} must be closer than far plane {self.far}")

    def cameras(self) -> tuple[CameraSpec, ...]:
        """The two cameras of the reference model: horizontal (perpendicular to the edge) and down."""
        common = dict(fov_deg=self.fov_deg, resolution=self.resolution, near=self.near, far=self.far)
        return (CameraSpec("horizontal", 0.0, **common), CameraSpec("down", -90.0, **common))

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["cameras"] = [dataclasses.asdict(c) for c in self.cameras()]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelSettings:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names - {"cameras"}
        if unknown:
            raise MocppError(f"unknown setting(s): {', '.join(sorted(unknown))}")
        return cls(**{k: v for k, v in data.items() if k in names})

    def replace(self, **changes: Any) -> ModelSettings:
        return dataclasses.replace(self, **changes)
