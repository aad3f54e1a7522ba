"""Camera poses of the snapshots taken along an edge (every `snapshot_spacing`, both ends included), and
the inspection-quality rule both engines apply per pixel (`counts`, `gsd_mm`).

Quality: a pixel counts only where the angle between its ray and the surface normal is at most
max_incidence_deg and its ground sampling distance, distance along the ray x the camera's pixel angle
/ cos(incidence), is at most max_gsd_mm (0: no limit). A pixel that does not count still hides what
is behind it (occlusion is unchanged)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocpp_app.geometry.headings import look_directions
from mocpp_app.settings import CameraSpec

Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class CameraViews:
    """K poses of one camera: eye positions and orthonormal forward/up/right axes, each (K, 3)."""

    camera: CameraSpec
    eyes: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    limits: tuple[float, float] = (0.0, 0.0)  # (max incidence deg, max GSD mm); 0: no limit

    @property
    def limited(self) -> bool:
        return self.limits[0] > 0 or self.limits[1] > 0

    @property
    def right(self) -> np.ndarray:
        return np.cross(self.forward, self.up)

    def __len__(self) -> int:
        return len(self.eyes)

    def part(self, start: int, stop: int) -> CameraViews:
        """Poses start..stop-1 (to split a long run of frames between workers)."""
        return CameraViews(
            self.camera, self.eyes[start:stop], self.forward[start:stop], self.up[start:stop], self.limits
        )


def snapshot_positions(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    """Evenly spaced points from a to b, at most `spacing` apart, both ends included (symmetric in a, b)."""
    length = float(np.linalg.norm(np.asarray(b) - np.asarray(a)))
    n = 1 if length == 0 else int(np.ceil(length / spacing - 1e-9)) + 1
    t = np.linspace(0.0, 1.0, max(n, 1 if length == 0 else 2))[:, None]
    return np.asarray(a, dtype=np.float64) + t * (np.asarray(b, dtype=np.float64) - np.asarray(a))


def camera_axes(look: np.ndarray, pitch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward and image-up axes of a camera pitched from the horizontal look direction."""
    p = np.radians(pitch_deg)
    forward = np.cos(p) * look + np.sin(p) * Z
    up = -np.sin(p) * look + np.cos(p) * Z
    return forward, up


def yawed(look: np.ndarray, yaw_offset_deg: float) -> np.ndarray:
    """Horizontal look directions (..., 3) turned counter-clockwise (seen from above) by the offset."""
    if yaw_offset_deg == 0:
        return look
    y = np.radians(yaw_offset_deg)
    side = np.stack([-look[..., 1], look[..., 0], np.zeros_like(look[..., 0])], axis=-1)
    return np.cos(y) * look + np.sin(y) * side


def edge_views(
    a: np.ndarray,
    b: np.ndarray,
    cameras: tuple[CameraSpec, ...],
    centre: np.ndarray,
    spacing: float,
    limits: tuple[float, float] | None = None,
) -> list[CameraViews]:
    """Every camera's poses at every snapshot along the edge a-b (the same for b-a); `limits` (max
    incidence deg, max GSD mm) default to those the cameras carry (settings.Cameras), else none."""
    if limits is None:
        limits = getattr(cameras, "limits", (0.0, 0.0))
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    lo, hi = (a, b) if tuple(a) <= tuple(b) else (b, a)  # canonical order: identical views both ways
    eyes = snapshot_positions(lo, hi, spacing)
    look = look_directions(lo[None], hi[None], centre)[0]
    out = []
    for cam in cameras:
        forward, up = camera_axes(yawed(look, cam.yaw_offset_deg), cam.pitch_deg)
        k = len(eyes)
        out.append(CameraViews(cam, eyes, np.tile(forward, (k, 1)), np.tile(up, (k, 1)), tuple(limits)))
    return out


def pixel_rays(views: CameraViews) -> tuple[np.ndarray, np.ndarray]:
    """Origins and directions (K*H*W, 3) through pixel centres; each direction has view-axis
    component 1, so a ray's parameter is the depth along the view axis (how GL clips)."""
    cam = views.camera
    w, h = cam.size
    sx = ((2.0 * (np.arange(w) + 0.5) / w - 1.0) * cam.tan_half_fov).astype(np.float32)
    sy = ((2.0 * (np.arange(h) + 0.5) / h - 1.0) * cam.tan_half_v).astype(np.float32)
    x, y = np.meshgrid(sx, -sy)  # rows top to bottom
    x, y = x.ravel()[None, :, None], y.ravel()[None, :, None]
    f, r, u = (np.asarray(v, dtype=np.float32)[:, None, :] for v in (views.forward, views.right, views.up))
    dirs = f + x * r + y * u
    origins = np.broadcast_to(np.asarray(views.eyes, dtype=np.float32)[:, None, :], dirs.shape)
    return origins.reshape(-1, 3), dirs.reshape(-1, 3)


def gsd_mm(camera: CameraSpec, distance: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
    """Ground sampling distance (mm per pixel) at `distance` (m, along the ray) and incidence."""
    with np.errstate(divide="ignore"):
        return 1000.0 * camera.pixel_angle * np.asarray(distance) / np.asarray(cos_incidence)


def counts(
    camera: CameraSpec, limits: tuple[float, float], distance: np.ndarray, cos_incidence: np.ndarray
) -> np.ndarray:
    """Which pixels count under the limits, from the distance along the ray (m) and |cos incidence|."""
    max_inc, max_gsd = limits
    ok = np.ones(np.shape(distance), dtype=bool)
    if max_inc > 0:
        ok &= cos_incidence >= np.cos(np.radians(max_inc))
    if max_gsd > 0:
        ok &= 1000.0 * camera.pixel_angle * distance <= max_gsd * cos_incidence
    return ok
