"""Computes visible sets of camera-view groups (an edge's snapshots, a waypoint's headings), in this
process or in a pool of worker processes.

Each worker builds its own engine (and GL context) once; the parent sends camera poses and gets back
sorted uint32 ID arrays. moderngl holds the GIL, so processes are how both cores work.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from mocpp_app.coverage.engine import CoverageEngine, make_engine
from mocpp_app.coverage.views import CameraViews, edge_views
from mocpp_app.settings import ModelSettings

ViewGroup = list[CameraViews]  # everything one visible set is the union over
_worker: dict = {}


def _init_worker(vertices: np.ndarray, faces: np.ndarray, engine_name: str) -> None:
    # Ctrl-C reaches the whole process group: the parent cancels cleanly, workers must not die mid-batch.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker["engine"] = make_engine(engine_name, vertices, faces)


def _render(engine: CoverageEngine, groups: list[ViewGroup]) -> tuple[list[np.ndarray], int]:
    before = engine.frames_rendered
    sets = [engine.visible(g) for g in groups]
    return sets, engine.frames_rendered - before


def _work(groups: list[ViewGroup]) -> tuple[list[np.ndarray], int]:
    return _render(_worker["engine"], groups)


def default_workers(engine: str = "auto") -> int:
    """Worker processes that pay off: one for the raster engine, whose GL driver (Mesa's llvmpipe, or a
    GPU) already spreads one context over every core (measured: 2 processes ran 5-15% slower than one),
    and one per core for embree ray casting."""
    if engine.startswith("raster"):
        return 1
    if engine == "auto":
        from mocpp_app.coverage.raster import gl_available

        if gl_available():
            return 1
    return max(1, min(os.cpu_count() or 1, 8))


class VisibilityService:
    """Visible sets; `workers` > 1 uses a spawn-started process pool (made on first use, reused)."""

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        settings: ModelSettings,
        centre: np.ndarray,
        engine: str = "auto",
        workers: int = 1,
    ) -> None:
        self._mesh = (vertices, faces)
        self.settings = settings
        self.centre = np.asarray(centre, dtype=np.float64)
        self.engine_name = engine
        self.workers = max(1, int(workers))
        self._local: CoverageEngine | None = None
        self._pool: ProcessPoolExecutor | None = None
        self.edges_computed = 0
        self.frames_rendered = 0
        self.seconds = 0.0

    @property
    def engine(self) -> CoverageEngine:
        if self._local is None:
            self._local = make_engine(self.engine_name, *self._mesh)
        return self._local

    def compute(self, edges: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """Visible set of each edge: the union over its snapshots of both cameras."""
        s = self.settings
        groups = [edge_views(a, b, s.cameras(), self.centre, s.snapshot_spacing) for a, b in edges]
        out = self.visible_sets(groups)
        self.edges_computed += len(edges)
        return out

    def visible_sets(self, groups: list[ViewGroup]) -> list[np.ndarray]:
        """Visible set of each group of views, spread over the worker processes."""
        t0 = time.perf_counter()
        if not groups:
            return []
        if self.workers == 1 or len(groups) < 2 * self.workers:
            out, frames = _render(self.engine, groups)
        else:
            if self._pool is None:
                ctx = multiprocessing.get_context("spawn")  # never fork a process holding a GL context
                self._pool = ProcessPoolExecutor(
                    self.workers, ctx, _init_worker, (*self._mesh, self.engine_name)
                )
            # Interleave so every worker gets a similar mix of long and short groups.
            n = min(len(groups), self.workers * 4)
            results = list(self._pool.map(_work, [groups[i::n] for i in range(n)]))
            out = [None] * len(groups)
            frames = 0
            for i, (sets, f) in enumerate(results):
                out[i::n] = sets
                frames += f
        self.frames_rendered += frames
        self.seconds += time.perf_counter() - t0
        return out  # type: ignore[return-value]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
