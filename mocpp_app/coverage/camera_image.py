"""What a camera sees from one snapshot pose, as an image an operator can check like a photo.

Every pixel's first hit is ray cast with embree through the camera's own pinhole model
(coverage/views.py `pixel_rays`: the rays the embree engine casts, so at the camera's full
resolution the triangles seen here are those the engine counts for that snapshot). For the page
the image is rendered at a reduced resolution (`reduced`: same field of view, fewer pixels), which
is cheap enough to do in the server process (256 x 256 rays: a few ms to tens of ms).

The same back-face rule as the embree engine: on closed outward meshes a back-face first hit is a
ray that slipped through a crack and sees nothing. The quality limits (views.py `counts`) are
applied per pixel, so an image can show which pixels count."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mocpp_app.coverage.views import CameraViews, counts, gsd_mm, pixel_rays
from mocpp_app.geometry.raycast import RayScene
from mocpp_app.settings import CameraSpec

BACKGROUND = (24, 28, 36)
SURFACE = (205, 208, 214)
AMBIENT = 0.25  # the share of a surface's colour it keeps when seen edge-on


def reduced(camera: CameraSpec, max_side: int | None, upscale: bool = False) -> CameraSpec:
    """The camera with at most `max_side` pixels along its longer side (same FOV, same aspect);
    with `upscale`, exactly `max_side` (a small camera drawn finer, for a readable picture)."""
    w, h = camera.size
    if max_side is None or max(w, h) == max_side or (max(w, h) < max_side and not upscale):
        return camera
    scale = max_side / max(w, h)
    return dataclasses.replace(
        camera,
        resolution=max(1, round(w * scale)),
        resolution_y=max(1, round(h * scale)),
        fov_v_deg=camera.fov_v_deg,
    )


@dataclass(frozen=True)
class CameraImage:
    """One camera's image, (H, W) each: the triangle first hit (-1: none), |cos| of the incidence
    angle, the distance along the ray (m), the GSD (mm/px at the camera's real resolution) and
    whether the pixel counts under the quality limits."""

    camera: CameraSpec
    ids: np.ndarray
    cos_incidence: np.ndarray
    distance: np.ndarray
    gsd_mm: np.ndarray
    counts: np.ndarray

    def seen(self) -> np.ndarray:
        """Sorted triangle IDs that some counting pixel sees first (what the engine counts)."""
        return np.unique(self.ids[self.counts & (self.ids >= 0)]).astype(np.uint32)


class CameraImager:
    """Renders camera images of one mesh; thread-safe (embree releases the GIL)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cull_back: bool | None = None) -> None:
        from mocpp_app.geometry.structure import closed_outward

        self.n_faces = len(faces)
        self.cull_back = closed_outward(vertices, faces) if cull_back is None else bool(cull_back)
        self._scene = RayScene(vertices, faces)
        tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        self._normal = normal / np.where(norm > 0, norm, 1.0)
        self._offset = np.einsum("ij,ij->i", self._normal, tri[:, 0])

    def render(
        self, views: CameraViews, k: int = 0, max_side: int | None = 256, upscale: bool = False
    ) -> CameraImage:
        """Pose `k` of `views` seen by its camera at (at most, or with `upscale` exactly) `max_side`
        px along the longer side; None: the camera's own resolution."""
        real = views.camera
        cam = reduced(real, max_side, upscale)
        one = CameraViews(cam, views.eyes[k : k + 1], views.forward[k : k + 1], views.up[k : k + 1])
        origins, dirs = pixel_rays(one)
        ids = self._scene.first_hit(origins, dirs, cam.near, cam.far).astype(np.int64)
        hit = np.flatnonzero(ids >= 0)
        f = ids[hit]
        d = dirs[hit].astype(np.float64)
        n = self._normal[f]
        dn = np.einsum("ij,ij->i", n, d)
        if self.cull_back:
            leaked = dn > 0.0
            ids[hit[leaked]] = -1
            hit, f, d, n, dn = hit[~leaked], f[~leaked], d[~leaked], n[~leaked], dn[~leaked]
        length = np.linalg.norm(d, axis=1)
        eye = np.asarray(views.eyes[k], dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self._offset[f] - n @ eye) / dn
            cos_inc = np.abs(dn) / length
        w, h = cam.size
        size = w * h
        cos_all = np.zeros(size)
        dist_all = np.full(size, np.inf)
        gsd_all = np.full(size, np.inf)
        ok_all = np.zeros(size, dtype=bool)
        distance = np.nan_to_num(t * length, nan=0.0)
        cos_all[hit] = cos_inc
        dist_all[hit] = distance
        gsd_all[hit] = gsd_mm(real, distance, cos_inc)  # the real camera's pixels, not the reduced ones
        ok_all[hit] = counts(real, views.limits, distance, cos_inc)
        shape = (h, w)
        return CameraImage(
            cam,
            ids.reshape(shape),
            cos_all.reshape(shape),
            dist_all.reshape(shape),
            gsd_all.reshape(shape),
            ok_all.reshape(shape),
        )


def shaded(image: CameraImage, colour=SURFACE, background=BACKGROUND) -> np.ndarray:
    """(H, W, 3) uint8: the surface lit from the camera (Lambert: brightness by |cos incidence|)."""
    return coloured(image, np.asarray([colour], np.uint8), background, uniform=True)


def coloured(
    image: CameraImage, face_colours: np.ndarray, background=BACKGROUND, uniform: bool = False
) -> np.ndarray:
    """(H, W, 3) uint8: each pixel the colour of the triangle it sees (`face_colours` (F, 3) uint8;
    one row with `uniform`), shaded by the incidence as in `shaded`, so shape stays readable."""
    ids = image.ids
    hit = ids >= 0
    rgb = np.empty((*ids.shape, 3), dtype=np.float64)
    rgb[:] = np.asarray(background, dtype=np.float64)
    base = np.asarray(face_colours, dtype=np.float64)
    picked = base[0] if uniform else base[ids[hit]]
    light = AMBIENT + (1.0 - AMBIENT) * image.cos_incidence[hit]
    rgb[hit] = picked * light[:, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)
