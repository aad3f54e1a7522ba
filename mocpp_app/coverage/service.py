"""Computes visible sets of camera-view groups (an edge's snapshots, a waypoint's headings), in this
process or in a pool of worker processes.

Each worker builds its own engine (and GL context) once; the parent cuts the batch's frames into
pieces of similar size (an edge's frames may go to several workers), sends camera poses and gets back
sorted uint32 ID arrays, which it unites per group. moderngl holds the GIL, so processes are how
several cores work.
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
_EMPTY = np.zeros(0, dtype=np.uint32)


def _init_worker(vertices: np.ndarray, faces: np.ndarray, engine_name: str, gl_threads: int) -> None:
    # Ctrl-C reaches the whole process group: the parent cancels cleanly, workers must not die mid-batch.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Mesa's llvmpipe reads this when the context is made; GPU drivers ignore it.
    os.environ.setdefault("LP_NUM_THREADS", str(gl_threads))
    _worker["engine"] = make_engine(engine_name, vertices, faces)


def _render(engine: CoverageEngine, groups: list[ViewGroup]) -> tuple[list[np.ndarray], int]:
    before = engine.frames_rendered
    sets = [engine.visible(g) for g in groups]
    return sets, engine.frames_rendered - before


def _work(piece: list[tuple[int, ViewGroup]]) -> tuple[list[tuple[int, np.ndarray]], int]:
    sets, frames = _render(_worker["engine"], [group for _, group in piece])
    return [(i, ids) for (i, _), ids in zip(piece, sets)], frames


def split_frames(groups: list[ViewGroup], pieces: int) -> list[list[tuple[int, ViewGroup]]]:
    """Cut the groups' frames, in order, into about `pieces` runs of equal length; each run is a list
    of (group index, the part of that group in the run)."""
    total = sum(len(v) for g in groups for v in g)
    quota = max(1, -(-total // max(1, pieces)))
    out: list[list[tuple[int, ViewGroup]]] = []
    current: dict[int, ViewGroup] = {}
    room = quota
    for i, group in enumerate(groups):
        for views in group:
            start = 0
            while start < len(views):
                take = min(room, len(views) - start)
                current.setdefault(i, []).append(views.part(start, start + take))
                start += take
                room -= take
                if room == 0:
                    out.append(list(current.items()))
                    current, room = {}, quota
    if current:
        out.append(list(current.items()))
    return out


def default_workers(engine: str = "auto") -> int:
    """Worker processes that pay off: one per core (up to 8) for embree ray casting and for GL running
    on the CPU, each worker then rendering with one thread (llvmpipe, measured on manifold frames:
    two 1-thread processes 8.6 ms per frame, one 2-thread process 9.0-10.0, two 2-thread ones 10.9);
    one for a GPU, which a single context already keeps busy."""
    cores = max(1, min(os.cpu_count() or 1, 8))
    if engine.startswith("raster") or engine == "auto":
        from mocpp_app.coverage.raster import gl_available, software_gl

        if gl_available():
            return cores if software_gl() else 1
    return cores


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
        if self.workers == 1:
            out, frames = _render(self.engine, groups)
        else:
            if self._pool is None:
                ctx = multiprocessing.get_context("spawn")  # never fork a process holding a GL context
                threads = max(1, (os.cpu_count() or 1) // self.workers)
                self._pool = ProcessPoolExecutor(
                    self.workers, ctx, _init_worker, (*self._mesh, self.engine_name, threads)
                )
            # Pieces of about 16 frames, a multiple of the worker count (at most 8 per worker): frames
            # differ in cost (an empty view is nearly free), a worker that finishes early takes the
            # next piece, and the last piece a worker waits for is short. Smaller pieces would let
            # the per-piece costs (messages, reading the bitset back) show.
            total = sum(len(v) for g in groups for v in g)
            rounds = min(8, max(1, -(-total // (16 * self.workers))))
            pieces = rounds * self.workers
            parts: list[list[np.ndarray]] = [[] for _ in groups]
            frames = 0
            for results, f in self._pool.map(_work, split_frames(groups, pieces)):
                for i, ids in results:
                    parts[i].append(ids)
                frames += f
            out = [
                p[0] if len(p) == 1 else np.unique(np.concatenate(p)).astype(np.uint32) if p else _EMPTY
                for p in parts
            ]
        self.frames_rendered += frames
        self.seconds += time.perf_counter() - t0
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
