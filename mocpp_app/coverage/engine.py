"""The coverage-engine interface and its factory.

An engine renders triangle IDs for camera views and returns the union of visible triangles.
`raster` (OpenGL ID buffers) is the fast main engine; `embree` (ray casting every pixel) is the
reference it is checked against and the fallback where no OpenGL 3.3 context can be made
(coverage/platform.py: which GL this machine has, and what `auto` therefore chooses).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from mocpp_app.coverage.views import CameraViews
from mocpp_app.errors import MocppError

# `raster` picks its frame-marking mode per mesh and GL (readback below OpenGL 4.3); `raster:MODE`
# fixes it (for benchmarks and tests).
RASTER_MODES = ("single", "culled", "prepass", "readback")
ENGINE_CHOICES = ("auto", "raster", *(f"raster:{m}" for m in RASTER_MODES), "embree")


class CoverageEngine(Protocol):
    name: str
    frames_rendered: int

    def visible(self, views: list[CameraViews]) -> np.ndarray:
        """Sorted uint32 IDs of the triangles seen (first hit, within near..far) in any view."""
        ...


def make_engine(name: str, vertices: np.ndarray, faces: np.ndarray) -> CoverageEngine:
    """`auto` picks raster when an OpenGL 3.3 context can be created (compute modes from 4.3, readback
    below), embree otherwise (coverage.platform.slow_engine_warning says why)."""
    if name not in ENGINE_CHOICES:
        raise MocppError(f"unknown coverage engine {name!r}; use one of {', '.join(ENGINE_CHOICES)}")
    if name.startswith("raster") or name == "auto":
        from mocpp_app.coverage.raster import RasterEngine, gl_available

        if name != "auto" or gl_available():
            return RasterEngine(vertices, faces, mode=name.partition(":")[2] or "auto")
    from mocpp_app.coverage.embree_engine import EmbreeEngine

    return EmbreeEngine(vertices, faces)
