"""From the mesh frame (metres, z up) to the Earth: origin, bearing of +x and altitude mode.

The mesh's +x axis points `bearing` degrees clockwise from north and +y 90 degrees counter-clockwise
from it (a right-handed frame, z up), so bearing 90 is ENU. Positions go mesh -> ENU by that rotation
and ENU -> geodetic with pymap3d (WGS84), never with hand-written spherical formulas.

Altitude modes (what the number written in a mission file means):
- `relative`: metres above the origin (the home / take-off point); the usual drone case.
- `amsl`: the origin's altitude plus the height above it: an absolute altitude in the origin's datum.
- `depth`: an AUV: the origin's altitude is that of the mesh's (0, 0, 0) relative to the water
  surface (negative below it), and the altitude written is relative to the surface (negative down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from mocpp_app.errors import MocppError

ALTITUDE_MODES = ("relative", "amsl", "depth")


def parse_origin(text: str) -> tuple[float, float, float]:
    """`LAT,LON,ALT` (degrees, degrees, metres) checked to be a place on Earth."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise MocppError(f"--origin must be LAT,LON,ALT (three numbers), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise MocppError(f"--origin must be LAT,LON,ALT (three numbers), got {text!r}") from None
    check_origin(lat, lon, alt)
    return lat, lon, alt


def check_origin(lat: float, lon: float, alt: float) -> None:
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise MocppError("--origin must be three finite numbers")
    if not -89.0 <= lat <= 89.0:
        raise MocppError(f"--origin latitude {lat} must lie in [-89, 89] degrees")
    if not -180.0 <= lon <= 180.0:
        raise MocppError(f"--origin longitude {lon} must lie in [-180, 180] degrees")
    if not -11000.0 <= alt <= 9000.0:
        raise MocppError(f"--origin altitude {alt} m is not on Earth (use [-11000, 9000])")


def wrap180(deg: np.ndarray | float) -> np.ndarray:
    """Angles in [-180, 180)."""
    return (np.asarray(deg, dtype=float) + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class Georef:
    """Where the mesh's (0, 0, 0) is on Earth, which way its +x points, and what altitudes mean."""

    lat: float
    lon: float
    alt: float
    bearing: float = 90.0
    mode: str = "relative"

    def __post_init__(self) -> None:
        check_origin(self.lat, self.lon, self.alt)
        if not math.isfinite(self.bearing):
            raise MocppError(f"--bearing must be a finite number, got {self.bearing}")
        if self.mode not in ALTITUDE_MODES:
            raise MocppError(f"--altitude-mode must be one of {', '.join(ALTITUDE_MODES)}, got {self.mode!r}")

    # -- horizontal frame -------------------------------------------------------------------------
    def to_enu(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) mesh positions -> (N, 3) east, north, up (metres) at the origin."""
        p = np.asarray(xyz, dtype=float).reshape(-1, 3)
        b = math.radians(self.bearing)
        s, c = math.sin(b), math.cos(b)
        return np.stack([p[:, 0] * s - p[:, 1] * c, p[:, 0] * c + p[:, 1] * s, p[:, 2]], axis=1)

    def from_enu(self, enu: np.ndarray) -> np.ndarray:
        """The inverse of to_enu."""
        e = np.asarray(enu, dtype=float).reshape(-1, 3)
        b = math.radians(self.bearing)
        s, c = math.sin(b), math.cos(b)
        return np.stack([e[:, 0] * s + e[:, 1] * c, -e[:, 0] * c + e[:, 1] * s, e[:, 2]], axis=1)

    def heading(self, yaw_deg: np.ndarray | float) -> np.ndarray:
        """Mesh yaw (deg, counter-clockwise from +x) -> compass heading (clockwise from north, [0, 360))."""
        return (self.bearing - np.asarray(yaw_deg, dtype=float)) % 360.0

    # -- geodetic ---------------------------------------------------------------------------------
    def to_geodetic(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latitude, longitude (degrees, WGS84) and the altitude a mission file holds (see the modes)."""
        enu = self.to_enu(xyz)
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], self.lat, self.lon, self.alt)
        lat, lon, h = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (lat, lon, h))
        return lat, lon, self._written_alt(h)

    def to_local(self, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
        """What a mission file holds -> mesh positions (the inverse of to_geodetic; used by tests)."""
        h = self._height(np.asarray(alt, dtype=float))
        e, n, u = pymap3d.geodetic2enu(
            np.asarray(lat, float), np.asarray(lon, float), h, self.lat, self.lon, self.alt
        )
        return self.from_enu(np.stack([np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)], axis=1))

    def _written_alt(self, h: np.ndarray) -> np.ndarray:
        return h - self.alt if self.mode == "relative" else h

    def _height(self, alt: np.ndarray) -> np.ndarray:
        return alt + self.alt if self.mode == "relative" else alt

    @property
    def home(self) -> tuple[float, float, float]:
        """The planned home position: the origin (for an AUV, the surface above it)."""
        return (self.lat, self.lon, 0.0 if self.mode == "depth" else self.alt)

    def altitude_warnings(self, alt: np.ndarray) -> list[str]:
        """A drone below its origin (take-off) altitude, or an AUV above the surface."""
        alt = np.asarray(alt, dtype=float)
        if self.mode == "depth":
            bad = np.flatnonzero(alt > 0.0)
            what = "above the water surface (depth mode)"
        else:
            floor = 0.0 if self.mode == "relative" else self.alt
            bad = np.flatnonzero(alt < floor)
            what = f"below the origin altitude ({self.alt:g} m)"
        if len(bad) == 0:
            return []
        first = ", ".join(str(int(i)) for i in bad[:5]) + (", ..." if len(bad) > 5 else "")
        return [f"{len(bad)} waypoint(s) {what}: mission waypoint(s) {first}"]
