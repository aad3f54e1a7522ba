"""Reference coverage engine: ray cast every pixel of every view with embree.

Duplicate faces follow the tie rule of coverage/ties.py (the lowest index wins), as in the raster
engine: a hit on any face of a group of duplicates counts for the group's lowest index.

Quality limits (coverage/views.py `counts`) are applied per ray: the distance along the ray comes
from the hit triangle's plane and the incidence from its geometric normal (float64, exact enough
for the rule; embree gives only the hit ID here). A ray that hits but does not count still hides
what is behind it. `best_gsd` gives per triangle the smallest GSD of a counting ray.

Back faces on closed meshes: when every body is closed and wound outward (the raster engine then
culls back faces), a camera outside the bodies can only meet a front face first. A back-face first
hit is then a ray that slipped through a crack between two triangles (embree's traversal is not
watertight: seen on the ssiv, one such pixel at the base plate's edge counted its 6.4 m² underside
resting on the seabed), and is dropped, as the rasterizer, which is watertight, never draws it."""

from __future__ import annotations

import numpy as np

from mocpp_app.coverage.ties import duplicate_winner
from mocpp_app.coverage.views import CameraViews, counts, gsd_mm, pixel_rays
from mocpp_app.geometry.raycast import RayScene


class EmbreeEngine:
    name = "embree"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cull_back: bool | None = None) -> None:
        from mocpp_app.geometry.structure import closed_outward

        self.n_faces = len(faces)
        self.cull_back = closed_outward(vertices, faces) if cull_back is None else bool(cull_back)
        self._scene = RayScene(vertices, faces)
        winner = duplicate_winner(vertices, faces)
        self.duplicates = 0 if winner is None else int((winner != np.arange(len(faces))).sum())
        # hit ID (-1: none, the spare last slot) -> the face it counts for
        self._winner = None if winner is None else np.r_[winner, len(faces)]
        tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        self._normal = normal / np.where(norm > 0, norm, 1.0)  # geometric unit normals
        self._offset = np.einsum("ij,ij->i", self._normal, tri[:, 0])  # plane: n . x = offset
        self.frames_rendered = 0

    def _frames(self, views: list[CameraViews], need_gsd: bool):
        """Per image: the faces its rays count for (-1: none) and, when asked or limited, each ray's GSD
        (mm) and whether it counts."""
        for group in views:
            cam = group.camera
            for k in range(len(group)):  # one image at a time bounds memory (1M rays)
                one = group.part(k, k + 1)
                origins, dirs = pixel_rays(one)
                ids = self._scene.first_hit(origins, dirs, cam.near, cam.far)
                self.frames_rendered += 1
                if self.cull_back:
                    hit = np.flatnonzero(ids >= 0)
                    leaked = np.einsum("ij,ij->i", self._normal[ids[hit]], dirs[hit]) > 0.0
                    if leaked.any():
                        ids = ids.copy()
                        ids[hit[leaked]] = -1
                if not (need_gsd or group.limited):
                    yield ids, None, None
                    continue
                hit = np.flatnonzero(ids >= 0)
                f = ids[hit]
                d = dirs[hit].astype(np.float64)
                length = np.linalg.norm(d, axis=1)
                n = self._normal[f]
                dn = np.einsum("ij,ij->i", n, d)
                eye = group.eyes[k].astype(np.float64)
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (self._offset[f] - n @ eye) / dn  # ray parameter of the hit on its plane
                    cos_inc = np.abs(dn) / length
                distance = np.nan_to_num(t * length, nan=0.0)
                ok = counts(cam, group.limits, distance, cos_inc)
                gsd = gsd_mm(cam, distance, cos_inc) if need_gsd else None
                ids = ids.copy()
                ids[hit[~ok]] = -1
                yield ids, hit, (gsd, ok)

    def visible(self, views: list[CameraViews]) -> np.ndarray:
        seen = np.zeros(self.n_faces + 1, dtype=bool)
        for ids, _, _ in self._frames(views, need_gsd=False):
            seen[ids if self._winner is None else self._winner[ids]] = True  # -1: the spare slot
        return np.flatnonzero(seen[:-1]).astype(np.uint32)

    def best_gsd(self, views: list[CameraViews]) -> np.ndarray:
        """(F,) float64: per triangle the smallest GSD (mm) of a counting pixel, inf where none."""
        best = np.full(self.n_faces + 1, np.inf)
        for ids, hit, (gsd, ok) in self._frames(views, need_gsd=True):
            f = ids[hit[ok]]
            if self._winner is not None:
                f = self._winner[f]
            np.minimum.at(best, f, gsd[ok])
        return best[:-1]
