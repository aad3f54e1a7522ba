"""A thin wrapper over an embree scene: first-hit triangle IDs of many rays with a [near, far] range."""

from __future__ import annotations

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


class RayScene:
    """Embree BVH over the mesh; `run` releases the GIL, so threads can share one scene."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        # Robust (watertight) traversal: rays must not slip through the edges shared by two triangles.
        self._scene = rtcore_scene.EmbreeScene(robust=True)
        TriangleMesh(self._scene, np.ascontiguousarray(vertices, dtype=np.float32), faces.astype(np.int32))

    def first_hit(self, origins: np.ndarray, directions: np.ndarray, near: float, far: float) -> np.ndarray:
        """Triangle ID hit first by each ray with parameter t in [near, far] (-1 for none).

        `t` is measured in units of each direction vector (they need not be unit length).
        embree starts rays at t = 0, so the origins are moved to t = near and the range shortened.
        """
        directions = np.asarray(directions, dtype=np.float32)
        origins = np.asarray(origins, dtype=np.float32)
        if near > 0:
            origins = origins + np.float32(near) * directions
        span = np.float32(far - near) if np.isfinite(far) else np.float32(1e30)
        dists = np.full(len(origins), span, dtype=np.float32)  # embree writes hit distances into it
        return self._scene.run(
            np.ascontiguousarray(origins), np.ascontiguousarray(directions), dists=dists, query="INTERSECT"
        )

    def first_hits_from(self, points: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(P, D) first-hit triangle IDs (-1 for none) of a ray from every point in every direction."""
        origins = np.repeat(points, len(directions), axis=0)
        rays = np.tile(directions, (len(points), 1))
        return self.first_hit(origins, rays, 0.0, np.inf).reshape(len(points), len(directions))
