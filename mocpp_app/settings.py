"""Model settings: one dataclass holding the reference model's numbers, all user-settable.

Every field carries its help text, so the CLI and the workbench build their controls from it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from numpy import bool_ as np_bool

from mocpp_app.errors import MocppError


def _f(default: float, help: str, low: float | None = None, high: float | None = None, unit: str = ""):
    return field(default=default, metadata={"help": help, "low": low, "high": high, "unit": unit})


CAMERA_KEYS = (
    "name",
    "pitch_deg",
    "yaw_offset_deg",
    "fov_h_deg",
    "fov_v_deg",
    "resolution_x",
    "resolution_y",
    "near",
    "far",
)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera fixed on the robot: pitch 0 looks horizontally, -90 straight down; yaw offset
    turns it (counter-clockwise seen from above) from the direction the horizontal camera faces.

    `fov_deg` and `resolution` are the horizontal field of view and image width; `fov_v_deg` and
    `resolution_y` (None: a square image) the vertical ones. With only `resolution_y` given the
    pixels are square (the vertical FOV follows from the aspect ratio).
    """

    name: str
    pitch_deg: float
    fov_deg: float = 46.0
    resolution: int = 1024
    near: float = 0.1
    far: float = 10.0
    yaw_offset_deg: float = 0.0
    fov_v_deg: float | None = None
    resolution_y: int | None = None

    def __post_init__(self) -> None:
        if self.resolution_y is None:
            object.__setattr__(self, "resolution_y", int(self.resolution))
        if self.fov_v_deg is None and self.resolution_y == self.resolution:
            object.__setattr__(self, "fov_v_deg", float(self.fov_deg))
        elif self.fov_v_deg is None:
            tan_v = math.tan(math.radians(self.fov_deg) / 2.0) * self.resolution_y / self.resolution
            object.__setattr__(self, "fov_v_deg", math.degrees(2.0 * math.atan(tan_v)))

    @property
    def tan_half_fov(self) -> float:
        """Horizontal (the square cameras' only) half-FOV tangent."""
        return math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def tan_half_v(self) -> float:
        return math.tan(math.radians(self.fov_v_deg) / 2.0)

    @property
    def size(self) -> tuple[int, int]:
        """Image (width, height) in pixels."""
        return (int(self.resolution), int(self.resolution_y))

    @property
    def square(self) -> bool:
        return self.resolution == self.resolution_y and abs(self.fov_deg - self.fov_v_deg) < 1e-9

    @property
    def pixel_angle(self) -> float:
        """Size of a pixel per metre of distance (2 tan(fov/2) / resolution): the GSD rule's factor;
        for non-square pixels the coarser axis."""
        return max(2.0 * self.tan_half_fov / self.resolution, 2.0 * self.tan_half_v / self.resolution_y)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "pitch_deg": float(self.pitch_deg),
            "yaw_offset_deg": float(self.yaw_offset_deg),
            "fov_h_deg": float(self.fov_deg),
            "fov_v_deg": float(self.fov_v_deg),
            "resolution_x": int(self.resolution),
            "resolution_y": int(self.resolution_y),
            "near": float(self.near),
            "far": float(self.far),
            "fov_deg": float(self.fov_deg),  # older readers (missions) know this name
            "resolution": int(self.resolution),
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "camera") -> CameraSpec:
        """A camera from a rig file or a recorded settings block (new keys, or the older fov_deg and
        resolution); every number checked, one clear line when one is wrong."""
        if not isinstance(data, dict):
            raise MocppError(f"{where}: a camera is an object with {', '.join(CAMERA_KEYS)}")
        known = set(CAMERA_KEYS) | {"fov_deg", "resolution"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise MocppError(f"{where}: unknown camera key(s) {', '.join(unknown)}")
        name = data.get("name")
        if not isinstance(name, str) or not name:
            raise MocppError(f"{where}: every camera needs a name")

        def num(key: str, default: Any, low: float, high: float, whole: bool = False) -> Any:
            value = data.get(key, default)
            if value is None:
                return None
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise MocppError(f"{where} {name}: {key} must be a finite number, got {value!r}")
            if whole and not float(value).is_integer():
                raise MocppError(f"{where} {name}: {key} must be a whole number, got {value!r}")
            if not low <= value <= high:
                raise MocppError(f"{where} {name}: {key}={value} is outside [{low:g}, {high:g}]")
            return int(value) if whole else float(value)

        fov_h = num("fov_h_deg", data.get("fov_deg", 46.0), 1.0, 170.0)
        res_x = num("resolution_x", data.get("resolution", 1024), 16, 16384, True)
        cam = cls(
            name,
            num("pitch_deg", 0.0, -90.0, 90.0),
            fov_h,
            res_x,
            num("near", 0.1, 0.001, 100.0),
            num("far", 10.0, 0.01, 1000.0),
            num("yaw_offset_deg", 0.0, -360.0, 360.0),
            num("fov_v_deg", None, 1.0, 170.0),
            num("resolution_y", None, 16, 16384, True),
        )
        if cam.near >= cam.far:
            raise MocppError(f"{where} {name}: near {cam.near} must be closer than far {cam.far}")
        if not 1.0 <= cam.fov_v_deg <= 170.0:
            fov_v = f"{cam.fov_v_deg:.4g}"
            raise MocppError(f"{where} {name}: vertical field of view {fov_v} is outside [1, 170]")
        return cam

    def scaled(self, width: int) -> CameraSpec:
        """The same camera with an image `width` pixels wide (height in proportion, at least 16)."""
        height = max(16, int(round(self.resolution_y * width / self.resolution)))
        return dataclasses.replace(self, resolution=int(width), resolution_y=height)


class Cameras(tuple):
    """A model's cameras (a tuple of CameraSpec) carrying the model's quality limits (max incidence
    deg, max GSD mm; 0: no limit): views made from them (coverage.views.edge_views) apply the limits
    wherever they are made, so no caller can forget them."""

    limits: tuple[float, float] = (0.0, 0.0)

    def __new__(cls, cameras=(), limits: tuple[float, float] = (0.0, 0.0)) -> Cameras:
        out = super().__new__(cls, cameras)
        out.limits = (float(limits[0]), float(limits[1]))
        return out

    def __reduce__(self):
        return (Cameras, (tuple(self), self.limits))


def load_cameras(path: str | Path) -> tuple[CameraSpec, ...]:
    """A camera rig file: JSON (a list of cameras, or {"cameras": [...]}) or TOML ([[cameras]])."""
    import json
    import tomllib

    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise MocppError(f"cannot read camera file {path} ({exc.strerror or exc})") from None
    try:
        if path.suffix.lower() == ".toml":
            data: Any = tomllib.loads(text.decode("utf-8"))
        else:
            data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise MocppError(f"camera file {path} is not valid {kind}: {exc}") from None
    return parse_cameras(data, str(path))


def parse_cameras(data: Any, where: str) -> tuple[CameraSpec, ...]:
    if isinstance(data, dict):
        data = data.get("cameras")
    if not isinstance(data, list) or not data:
        raise MocppError(f'{where}: expected a non-empty list of cameras (or {{"cameras": [...]}})')
    if len(data) > 16:
        raise MocppError(f"{where}: at most 16 cameras, got {len(data)}")
    cams = tuple(CameraSpec.from_dict(c, where) for c in data)
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise MocppError(f"{where}: camera names must differ, got {', '.join(names)}")
    return cams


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
    max_incidence_deg: float = _f(
        0.0,
        "a pixel counts only where the ray meets the surface at most this far from square-on (0: no limit)",
        0.0,
        90.0,
        "deg",
    )
    max_gsd_mm: float = _f(
        0.0,
        "a pixel counts only where it resolves the surface this finely or better: distance x"
        " pixel angle / cos(incidence) (0: no limit)",
        0.0,
        1e5,
        "mm",
    )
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

    # -- the camera rig: the two reference cameras, or an operator's own (`with_rig`) ---------------
    # The rig is not a dataclass field (the workbench builds one number input per field); it is kept
    # beside them, compared, hashed, pickled and written with them.
    _rig = None  # no annotation: not a field

    def default_cameras(self) -> tuple[CameraSpec, ...]:
        """The two cameras of the reference model: horizontal (perpendicular to the edge) and down."""
        common = dict(fov_deg=self.fov_deg, resolution=self.resolution, near=self.near, far=self.far)
        return (CameraSpec("horizontal", 0.0, **common), CameraSpec("down", -90.0, **common))

    def cameras(self) -> Cameras:
        """The rig given with `with_rig` (--cameras FILE), else the two reference cameras, with the
        model's quality limits."""
        return Cameras(self.default_cameras() if self._rig is None else self._rig, self.limits)

    @property
    def rig(self) -> tuple[CameraSpec, ...] | None:
        return self._rig

    def with_rig(self, cameras: tuple[CameraSpec, ...] | None) -> ModelSettings:
        """These settings with an operator's camera rig (None: the reference cameras again)."""
        out = dataclasses.replace(self)
        object.__setattr__(out, "_rig", None if cameras is None else tuple(cameras))
        return out

    def coarse(self, pixels: int) -> ModelSettings | None:
        """These settings with every camera's image shrunk by one whole factor f, to about `pixels`
        on its smaller side, and the GSD limit times f (a pixel f times larger: the same ground counts):
        what a cheap screen renders, at 1/f^2 of the pixels. None when no camera image is at least
        twice `pixels` on both sides."""
        f = min(min(c.size) for c in self.cameras()) // max(int(pixels), 1)
        if f < 2:
            return None

        def shrunk(n: int) -> int:
            return max(1, int(n) // f)

        rig = None
        if self._rig is not None:
            rig = tuple(
                dataclasses.replace(c, resolution=shrunk(c.resolution), resolution_y=shrunk(c.resolution_y))
                for c in self._rig
            )
        gsd_high = type(self).__dataclass_fields__["max_gsd_mm"].metadata["high"]
        out = dataclasses.replace(
            self,
            resolution=max(16, shrunk(self.resolution)),
            max_gsd_mm=min(self.max_gsd_mm * f, gsd_high),
        )
        return out.with_rig(rig)

    @property
    def camera_far(self) -> float:
        """The farthest any camera sees (m): the rig's largest far plane (--cameras), else `far`. What
        the grid's far filter and the planners' reach use, so a rig's range is what counts."""
        return max(float(c.far) for c in self.cameras())

    @property
    def limits(self) -> tuple[float, float]:
        """(max incidence deg, max GSD mm); 0 is no limit."""
        return (self.max_incidence_deg, self.max_gsd_mm)

    @property
    def has_limits(self) -> bool:
        return self.max_incidence_deg > 0 or self.max_gsd_mm > 0

    def gsd_reach(self) -> float:
        """The farthest distance (m) at which some camera meets the GSD limit head-on (inf: no limit)."""
        if self.max_gsd_mm <= 0:
            return math.inf
        return max(self.max_gsd_mm / 1000.0 / c.pixel_angle for c in self.cameras())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ModelSettings):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        fields = ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in dataclasses.fields(self))
        return f"ModelSettings({fields}{', rig=' + repr(self._rig) if self._rig else ''})"

    def _key(self) -> tuple:
        return (*(getattr(self, f.name) for f in dataclasses.fields(self)), self._rig)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["cameras"] = [c.to_dict() for c in self.cameras()]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelSettings:
        """Settings as a run or plan file records them; a recorded rig (cameras other than those the
        recorded numbers make) is kept."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names - {"cameras"}
        if unknown:
            raise MocppError(f"unknown setting(s): {', '.join(sorted(unknown))}")
        out = cls(**{k: v for k, v in data.items() if k in names})
        return out.with_rig(recorded_rig(data, out))

    def replace(self, **changes: Any) -> ModelSettings:
        return dataclasses.replace(self, **changes).with_rig(self._rig)


def recorded_rig(data: dict[str, Any], settings: ModelSettings) -> tuple[CameraSpec, ...] | None:
    """The rig a settings block records in "cameras", or None when those are just the reference
    cameras of its numbers (or absent): then `--resolution` and the like still apply to them."""
    cams = data.get("cameras") if isinstance(data, dict) else None
    if cams is None:
        return None
    rig = parse_cameras(cams, "settings.cameras")
    return None if rig == settings.default_cameras() else rig
