"""Computes edges' visible sets, in this process or in a pool of worker processes.

Each worker builds its own engine (and GL context) once; the parent sends only edge end points
and gets back sorted uint32 ID arrays. moderngl holds the GIL, so processes are how both cores work.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from mocpp_app.coverage.engine import CoverageEngine, make_engine
from mocpp_app.coverage.views import edge_views
from mocpp_app.settings import ModelSettings

_worker: dict = {}


def _init_worker(vertices, faces, settings_dict, engine_name, centre) -> None:
    # Ctrl-C reaches the whole process group: the parent cancels cleanly, workers must not die mid-batch.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker["engine"] = make_engine(engine_name, vertices, faces)
    _worker["settings"] = ModelSettings.from_dict(settings_dict)
    _worker["centre"] = centre


def _visible_sets(engine: CoverageEngine, settings: ModelSettings, centre, edges) -> list[np.ndarray]:
    cams = settings.cameras()
    return [engine.visible(edge_views(a, b, cams, centre, settings.snapshot_spacing)) for a, b in edges]


def _work(edges) -> tuple[list[np.ndarray], int]:
    engine = _worker["engine"]
    before = engine.frames_rendered
    out = _visible_sets(engine, _worker["settings"], _worker["centre"], edges)
    return out, engine.frames_rendered - before


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


class VisibilityService:
    """Visible sets of edges; `workers` > 1 uses a spawn-started process pool (made on first use)."""

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        settings: ModelSettings,
        centre: np.ndarray,
        engine: str = "auto",
        workers: int = 1,
    ) -> None:
        self._args = (vertices, faces, settings.to_dict(), engine, np.asarray(centre, dtype=np.float64))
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
            self._local = make_engine(self.engine_name, self._args[0], self._args[1])
        return self._local

    def compute(self, edges: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        t0 = time.perf_counter()
        if not edges:
            return []
        if self.workers == 1 or len(edges) < 2 * self.workers:
            before = self.engine.frames_rendered
            out = _visible_sets(self.engine, self.settings, self.centre, edges)
            self.frames_rendered += self.engine.frames_rendered - before
        else:
            if self._pool is None:
                ctx = multiprocessing.get_context("spawn")  # never fork a process holding a GL context
                self._pool = ProcessPoolExecutor(self.workers, ctx, _init_worker, self._args)
            # Interleave so both workers get a similar mix of long and short edges.
            n = min(len(edges), self.workers * 4)
            parts = [edges[i::n] for i in range(n)]
            results = list(self._pool.map(_work, parts))
            out: list[np.ndarray] = [None] * len(edges)  # type: ignore[list-item]
            for i, (sets, frames) in enumerate(results):
                out[i::n] = sets
                self.frames_rendered += frames
        self.edges_computed += len(edges)
        self.seconds += time.perf_counter() - t0
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
