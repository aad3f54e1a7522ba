"""Reference coverage engine: ray cast every pixel of every view with embree.

Duplicate faces follow the tie rule of coverage/ties.py (the lowest index wins), as in the raster
engine: a hit on any face of a group of duplicates counts for the group's lowest index."""

from __future__ import annotations

import numpy as np

from mocpp_app.coverage.ties import duplicate_winner
from mocpp_app.coverage.views import CameraViews, pixel_rays
from mocpp_app.geometry.raycast import RayScene


class EmbreeEngine:
    name = "embree"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.n_faces = len(faces)
        self._scene = RayScene(vertices, faces)
        winner = duplicate_winner(vertices, faces)
        self.duplicates = 0 if winner is None else int((winner != np.arange(len(faces))).sum())
        # hit ID (-1: none, the spare last slot) -> the face it counts for
        self._winner = None if winner is None else np.r_[winner, len(faces)]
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
                seen[ids if self._winner is None else self._winner[ids]] = True  # -1: the spare slot
                self.frames_rendered += 1
        return np.flatnonzero(seen[:-1]).astype(np.uint32)
