"""Computes visible sets of camera-view groups (an edge's snapshots, a waypoint's headings), in this
process or in a pool of worker processes.

Each worker builds its own engine (and GL context) once; the parent cuts the batch's frames into
pieces of similar size (an edge's frames may go to several workers), sends camera poses and gets back
sorted uint32 ID arrays, which it unites per group. moderngl holds the GIL, so processes are how
several cores work.

Workers are disposable: one that dies (killed, out of memory) or stops answering is replaced, with
the whole pool, and the batch's unfinished pieces are rendered again (the same pieces, so the same
result); after `max_restarts` in one batch the service gives up with `CoverageWorkerError`. A worker
watches its parent and exits as soon as the parent is gone, whatever killed it, so no worker (and,
once they are gone, no multiprocessing resource tracker) outlives the program.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
import weakref
from collections.abc import Callable
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from mocpp_app.coverage.engine import CoverageEngine, make_engine
from mocpp_app.coverage.views import CameraViews, edge_views
from mocpp_app.errors import MocppError
from mocpp_app.settings import ModelSettings

ViewGroup = list[CameraViews]  # everything one visible set is the union over
Piece = list[tuple[int, ViewGroup]]
_worker: dict = {}
_EMPTY = np.zeros(0, dtype=np.uint32)
_EXIT_NO_ENGINE = 3  # a worker's exit code when its engine cannot be made (retrying will not help)
_WATCH_S = 0.25  # how often a worker checks that its parent is alive
# Sent to the whole process group by a terminal (Ctrl-C, the terminal closed): the parent decides.
_GROUP_SIGNALS = {getattr(signal, n) for n in ("SIGINT", "SIGHUP") if hasattr(signal, n)}
_HAVE_SIGMASK = hasattr(signal, "pthread_sigmask")


class CoverageWorkerError(MocppError):
    """The coverage worker processes cannot do the work (they keep dying or the service was closed)."""


def _watch_parent(parent_pid: int) -> None:
    """Exit this worker once its parent is gone: the pool's pipes stay open while any worker holds
    them, so a worker of a killed parent would otherwise wait for work forever."""
    while os.getppid() == parent_pid:
        time.sleep(_WATCH_S)
    os._exit(1)


def _init_worker(
    vertices: np.ndarray, faces: np.ndarray, engine_name: str, gl_threads: int, parent_pid: int
) -> None:
    # Ctrl-C and a closed terminal reach the whole process group: the parent decides (it cancels
    # cleanly and then closes the pool); workers must not die mid-batch.
    for sig in _GROUP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    if _HAVE_SIGMASK:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _GROUP_SIGNALS)  # blocked while it started
    # The parent's stdout carries results (and may be a pipe into `tee`): a worker neither writes
    # to it nor holds it open; what a worker prints goes to stderr.
    try:
        os.dup2(2, 1)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
    except OSError:
        pass
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()
    # Mesa's llvmpipe reads this when the context is made; GPU drivers ignore it.
    os.environ.setdefault("LP_NUM_THREADS", str(gl_threads))
    try:
        _worker["engine"] = make_engine(engine_name, vertices, faces)
    except Exception as exc:  # noqa: BLE001 - one line for the operator, then a code the parent knows
        print(f"mocpp: coverage worker cannot make its {engine_name} engine: {exc}", file=sys.stderr)
        sys.stderr.flush()
        os._exit(_EXIT_NO_ENGINE)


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


@contextlib.contextmanager
def _group_signals_blocked(on: bool = True):
    """Processes started inside inherit the signal mask: a Ctrl-C or a closed terminal cannot kill a
    worker before it ignores them, nor the multiprocessing resource tracker (which ignores SIGINT
    but not SIGHUP) at all. Only this thread's mask changes."""
    if not (on and _HAVE_SIGMASK):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _GROUP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _frames(piece: Piece) -> int:
    return sum(len(v) for _, group in piece for v in group)


def _processes(pool: ProcessPoolExecutor) -> list:
    """The pool's worker processes (the executor keeps them in `_processes`, None once shut down)."""
    for _ in range(3):  # the executor's manager thread may change the dict while it is copied
        try:
            return list((getattr(pool, "_processes", None) or {}).values())
        except RuntimeError:
            continue
    return []


def _stop(pool: ProcessPoolExecutor, procs: list, grace: float, kill: bool = False) -> None:
    """Shut `pool` down without waiting on it; workers get `grace` seconds to exit, then are killed
    and reaped (no zombie is left)."""
    if kill:
        for p in procs:
            p.kill()
    with contextlib.suppress(Exception):  # a broken pool may fail to shut down; the kills below end it
        pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.exitcode is None:
            p.kill()
            p.join(2.0)


def describe_exit(procs: list) -> str:
    """Why a pool broke, from its workers' exit codes. When one worker dies the executor terminates
    the others (SIGTERM), so a code other than that one names the cause."""
    codes = [(p.pid, p.exitcode) for p in procs]
    deadline = time.monotonic() + 1.0
    while any(c is None for _, c in codes) and time.monotonic() < deadline:
        # The executor's manager thread may be reaping the same worker: its exit code is set a moment
        # after our own poll found nothing (a killed worker then went unnamed: seen once in a CI run).
        time.sleep(0.05)
        codes = [(p.pid, p.exitcode) for p in procs]
    cause = [c for c in codes if c[1] is not None and c[1] != -signal.SIGTERM]
    if not cause:
        if any(c[1] is None for c in codes) or not codes:  # reaped by someone else: code unknown
            return "a coverage worker died"
        cause = codes
    pid, code = cause[0]
    if code < 0:
        try:
            name = f" ({signal.Signals(-code).name})"
        except ValueError:
            name = ""
        return f"coverage worker {pid} was killed by signal {-code}{name}"
    return f"coverage worker {pid} exited with code {code}"


def _say(message: str) -> None:
    """One line on stderr; through tqdm, so a progress bar there is redrawn below it, not cut."""
    from tqdm import tqdm

    tqdm.write(f"mocpp: {message}", file=sys.stderr)


_LIVE: weakref.WeakSet = weakref.WeakSet()


def close_all() -> None:
    """Close every service's pool (run at exit, before the interpreter joins the pools' threads)."""
    for service in list(_LIVE):
        with contextlib.suppress(Exception):  # exiting anyway; the workers also watch their parent
            service.close()


# threading's exit hooks run before the interpreter waits for the executors' manager threads (which
# wait for running pieces): closing first means a hung worker cannot hold up the exit.
getattr(threading, "_register_atexit", atexit.register)(close_all)


class VisibilityService:
    """Visible sets; `workers` > 1 uses a spawn-started process pool (made on first use, reused,
    replaced when a worker dies or hangs).

    `worker_restarts` counts the pool restarts and `restart_reasons` says why; each restart is
    reported once through `on_restart` (one line; default: on stderr).
    """

    max_restarts = 3  # pool restarts allowed within one batch before giving up
    piece_timeout_s = 60.0  # a piece that takes longer than this ...
    frame_timeout_s = 1.0  # ... plus this per frame (1-10 ms normally) is taken for a hung worker
    start_timeout_s = 120.0  # and the first answer of a new pool may take this much longer
    close_grace_s = 2.0  # close(): how long workers may take to exit before they are killed

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        settings: ModelSettings,
        centre: np.ndarray,
        engine: str = "auto",
        workers: int = 1,
        on_restart: Callable[[str], None] | None = None,
    ) -> None:
        self._mesh = (vertices, faces)
        self.settings = settings
        self.centre = np.asarray(centre, dtype=np.float64)
        self.engine_name = engine
        self.workers = max(1, int(workers))
        self.on_restart = on_restart or _say
        self._local: CoverageEngine | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._closes = 0  # bumped by close(): a batch that sees its pool go away then stops
        self.edges_computed = 0
        self.frames_rendered = 0
        self.seconds = 0.0
        self.screen_edges = self.screen_frames = 0  # compute(..., settings): a screen's renders
        self.screen_seconds = 0.0
        self._count_lock = threading.Lock()
        self.worker_restarts = 0
        self.restart_reasons: list[str] = []
        _LIVE.add(self)

    @property
    def engine(self) -> CoverageEngine:
        if self._local is None:
            self._local = make_engine(self.engine_name, *self._mesh)
        return self._local

    def compute(
        self, edges: list[tuple[np.ndarray, np.ndarray]], settings: ModelSettings | None = None
    ) -> list[np.ndarray]:
        """Visible set of each edge: the union over its snapshots of every camera. With `settings`
        (e.g. a coarse screen's, ModelSettings.coarse) the same workers render those cameras instead
        (a view carries its camera); that work is counted apart, in `screen_*`."""
        t0 = time.perf_counter()
        out, frames = self._visible_sets(self.edge_groups(edges, settings))
        self._count(frames, time.perf_counter() - t0, len(edges), screen=settings is not None)
        return out

    def edge_groups(
        self, edges: list[tuple[np.ndarray, np.ndarray]], settings: ModelSettings | None = None
    ) -> list[ViewGroup]:
        """Every edge's views: all cameras at all snapshots, with the model's quality limits."""
        s = settings or self.settings
        return [edge_views(a, b, s.cameras(), self.centre, s.snapshot_spacing, s.limits) for a, b in edges]

    def best_gsd(self, edges: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, str]:
        """(F,) smallest GSD (mm) of a counting pixel per triangle over the edges (inf: not covered),
        and the engine that measured it: this process's engine when it can (raster in the compute
        modes, embree), else an embree engine (the raster readback mode cannot)."""
        views = [v for g in self.edge_groups(edges) for v in g]
        engine = self.engine
        if not hasattr(engine, "best_gsd") or getattr(engine, "mode", "") == "readback":
            from mocpp_app.coverage.embree_engine import EmbreeEngine

            engine = EmbreeEngine(*self._mesh)
        return engine.best_gsd(views), engine.name

    def visible_sets(self, groups: list[ViewGroup]) -> list[np.ndarray]:
        """Visible set of each group of views, spread over the worker processes."""
        t0 = time.perf_counter()
        out, frames = self._visible_sets(groups)
        self._count(frames, time.perf_counter() - t0)
        return out

    def _count(self, frames: int, seconds: float, edges: int = 0, screen: bool = False) -> None:
        """Add a batch to the counters: the model's own frames, or a coarse screen's (`screen_*`)."""
        with self._count_lock:
            if screen:
                self.screen_edges += edges
                self.screen_frames += frames
                self.screen_seconds += seconds
            else:
                self.edges_computed += edges
                self.frames_rendered += frames
                self.seconds += seconds

    def _visible_sets(self, groups: list[ViewGroup]) -> tuple[list[np.ndarray], int]:
        """visible_sets' answer, and how many frames it rendered (counted by the caller)."""
        if not groups:
            return [], 0
        if self.workers == 1:
            out, frames = _render(self.engine, groups)
        else:
            # Pieces of about 16 frames, a multiple of the worker count (at most 8 per worker): frames
            # differ in cost (an empty view is nearly free), a worker that finishes early takes the
            # next piece, and the last piece a worker waits for is short. Smaller pieces would let
            # the per-piece costs (messages, reading the bitset back) show.
            total = sum(len(v) for g in groups for v in g)
            rounds = min(8, max(1, -(-total // (16 * self.workers))))
            parts: list[list[np.ndarray]] = [[] for _ in groups]
            frames = 0
            for results, f in self._run_pieces(split_frames(groups, rounds * self.workers)):
                for i, ids in results:
                    parts[i].append(ids)
                frames += f
            out = [
                p[0] if len(p) == 1 else np.unique(np.concatenate(p)).astype(np.uint32) if p else _EMPTY
                for p in parts
            ]
        return out, frames

    # -- the pool --------------------------------------------------------------------------------
    def _get_pool(self) -> tuple[ProcessPoolExecutor, bool]:
        """The pool, and whether it was made just now (its workers still have to start)."""
        with self._pool_lock:
            if self._pool is not None:
                return self._pool, False
            ctx = multiprocessing.get_context("spawn")  # never fork a process holding a GL context
            threads = max(1, (os.cpu_count() or 1) // self.workers)
            args = (*self._mesh, self.engine_name, threads, os.getpid())
            with _group_signals_blocked():  # the resource tracker starts here
                self._pool = ProcessPoolExecutor(self.workers, ctx, _init_worker, args)
            return self._pool, True

    def _run_pieces(self, pieces: list[Piece]) -> list:
        """Every piece's result, in order; pieces lost with a dead or hung pool are rendered again
        in a new one (at most `max_restarts` times in this batch)."""
        results: list = [None] * len(pieces)
        closes = self._closes
        restarts = 0
        while True:
            pool, fresh = self._get_pool()
            futures: list[tuple[int, Future]] = []
            hung = 0.0  # the time limit a piece ran out of
            limit = 0.0
            try:
                with _group_signals_blocked(fresh):  # a new pool starts its workers in submit()
                    for k, piece in enumerate(pieces):
                        if results[k] is None:
                            futures.append((k, pool.submit(_work, piece)))
                self._seen_workers(pool)
                for k, fut in futures:
                    limit = self.piece_timeout_s + self.frame_timeout_s * _frames(pieces[k])
                    limit += self.start_timeout_s if fresh else 0.0
                    results[k] = fut.result(timeout=limit)
                    fresh = False
                return results
            except TimeoutError:  # before OSError, its base class since Python 3.11
                hung = limit
            except (BrokenProcessPool, CancelledError, RuntimeError, OSError) as exc:
                # RuntimeError: a submit to a pool that close() (in another thread) shut down.
                # OSError: a submit that respawns a worker of a pool whose pipes died with the old
                # workers, before the pool itself noticed it is broken ("handle is closed").
                fails = isinstance(exc, BrokenProcessPool | CancelledError | OSError)
                if not fails and self._closes == closes:
                    raise
            for k, fut in futures:  # keep what finished before the pool went
                if results[k] is None and fut.done() and not fut.cancelled() and fut.exception() is None:
                    results[k] = fut.result()
            if self._closes != closes:
                raise CoverageWorkerError("the coverage workers were stopped (the run is ending)")
            reason = self._discard(pool, hung)
            if reason.endswith(f"exited with code {_EXIT_NO_ENGINE}"):
                raise CoverageWorkerError(f"{reason}: it could not make its coverage engine (see above)")
            restarts += 1
            self.worker_restarts += 1
            self.restart_reasons.append(reason)
            lost = sum(r is None for r in results)
            if restarts > self.max_restarts:
                raise CoverageWorkerError(
                    f"{reason}; the coverage workers failed {restarts} times in one batch, giving up "
                    f"(out of memory? try fewer --workers or a lower --resolution)"
                )
            self.on_restart(
                f"{reason}; restarted the coverage workers, redoing {lost} of {len(pieces)} pieces "
                f"(restart {restarts} of at most {self.max_restarts} in this batch)"
            )

    @staticmethod
    def _seen_workers(pool: ProcessPoolExecutor) -> list:
        """Every worker process `pool` has had (the executor drops a dead one from its list, and
        the reason a pool broke is in that one's exit code); kept on the pool object itself."""
        seen = pool.__dict__.setdefault("_mocpp_seen_workers", {})
        for p in _processes(pool):
            seen[p.pid] = p
        return list(seen.values())

    def _discard(self, pool: ProcessPoolExecutor, hung: float) -> str:
        """Stop a broken pool, or a hung one (`hung`: the time limit a piece ran out of; its workers
        are killed), and say why it went."""
        with self._pool_lock:
            if self._pool is pool:
                self._pool = None
        procs = self._seen_workers(pool)  # a dead worker may have left the pool's own list already
        if hung:
            alive = ", ".join(str(p.pid) for p in procs if p.exitcode is None)
            _stop(pool, procs, grace=0.0, kill=True)
            return f"a coverage worker gave no answer within {hung:.3g} s (killed workers {alive})"
        _stop(pool, procs, grace=5.0)
        return describe_exit(procs)

    def close(self) -> None:
        """Shut the pool down now: idle workers exit at once, busy ones get `close_grace_s` seconds,
        then are killed. Safe from any thread, at exit and in a signal handler's path (no lock
        taken); a later call to `visible_sets` starts a new pool."""
        self._closes += 1
        pool, self._pool = self._pool, None
        if pool is not None:
            _stop(pool, _processes(pool), grace=self.close_grace_s)
