"""Reference coverage engine: ray cast every pixel of every view with embree."""

from __future__ import annotations

import numpy as np

from mocpp_app.coverage.raycast import RayScene
from mocpp_app.coverage.views import CameraViews, pixel_rays


class EmbreeEngine:
    name = "embree"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.n_faces = len(faces)
        self._scene = RayScene(vertices, faces)
        self.frames_rendered = 0

    def visible(self, views: list[CameraViews]) -> np.ndarray:
        seen = np.zeros(self.n_faces + 1, dtype=bool)
        for group in views:
            for k in range(len(group)):  # one image at a time bounds memory (1M rays)
                one = CameraViews(
                    group.camera, group.eyes[k : k + 1], group.forward[k : k + 1], group.up[k : k + 1]
                )
                origins, dirs = pixel_rays(one)
                ids = self._scene.first_hit(origins, dirs, group.camera.near, group.camera.far)
                seen[ids] = True  # -1 lands in the spare last slot
                self.frames_rendered += 1
        return np.flatnonzero(seen[:-1]).astype(np.uint32)
