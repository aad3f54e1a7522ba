"""The workbench's state, shared by every browser tab: structure, problem, runs, selection.

It lives in the server (not per client), so a reload or a second browser shows the same runs. All
mutation goes through one lock; GUI callbacks only read/modify it briefly and hand slow work (grid
builds, runs, plan evaluation) to threads. No viser import here, so it is unit-tested directly.

A coverage engine may be bound to the thread that made it (the raster engine's GL context is), so
no InspectionProblem here is used for rendering from two threads: each run gets its own problem
(made in its thread), plan inspection uses one more on a single inspector thread, and all of them
share the grid problem's edge cache (thread-safe) and grid, so nothing is computed twice.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from mocpp_app.app.comparison import DEFAULT_REFERENCE, Comparison
from mocpp_app.app.refine_job import RefineJob, Refining
from mocpp_app.app.run_registry import PALETTE, RunEntry, RunRegistry, execute_run, plan_uid
from mocpp_app.app.selection import PlanSelection, Selection
from mocpp_app.app.session_io import SessionIO
from mocpp_app.app.structure_state import MAX_PROBLEMS, StructureState
from mocpp_app.geometry.structure import Structure
from mocpp_app.problem import InspectionProblem
from mocpp_app.runs import SessionStore
from mocpp_app.settings import ModelSettings

__all__ = [
    "DEFAULT_REFERENCE",
    "PALETTE",
    "START_GUARD_S",
    "RefineJob",
    "RunEntry",
    "Selection",
    "WorkbenchState",
    "execute_run",
    "plan_uid",
]

# A second Start within this time of an accepted one (counted from when its start is done) is a
# double click. 1.5 s let a double click start two runs on a 2-core host also running an experiment
# and the test suite: the second press, sent before the page learnt Start was disabled, was handled
# more than 1.5 s after the first start was done. Start stays disabled for this long after a run.
START_GUARD_S = 3.0


class WorkbenchState(StructureState, RunRegistry, PlanSelection, Refining, SessionIO, Comparison):
    """Thread-safe state of one workbench server; `listeners` are told what changed (by topic).

    Its parts live in their own modules: structure_state (structure, settings, grid, reachable),
    run_registry (runs), selection (the inspected plan), refine_job, session_io (reopen, export),
    comparison. Here: the shared fields, the lock, notification and shutdown."""

    def __init__(
        self,
        sessions: SessionStore,
        settings: ModelSettings | None = None,
        engine: str = "auto",
        workers: int = 1,
        decimate: int | None = None,
        no_decimate: bool = False,
        max_problems: int = MAX_PROBLEMS,
    ) -> None:
        """`decimate` / `no_decimate`: the planning proxy, as `mocpp plan --decimate N / --no-decimate`
        (default: a proxy above the CLI's triangle budget); `max_problems`: the problem cache's bound."""
        self.lock = threading.RLock()
        self.sessions = sessions
        self.engine = engine
        self.workers = workers
        self.settings = settings or ModelSettings()
        self.structure: Structure | None = None
        self.problem: InspectionProblem | None = None
        self.grid_status = "no structure"
        self.error = ""
        self.runs: dict[str, RunEntry] = {}
        self.selection: Selection | None = None
        self.refining: RefineJob | None = None
        self.reachable: dict[str, Any] | None = None  # {token, status, fraction, mask, seconds, error}
        self.version = 0  # bumped whenever something the chart shows changes
        self._problems: OrderedDict[tuple, InspectionProblem] = OrderedDict()  # LRU, at most max_problems
        self.max_problems = max(1, int(max_problems))
        self.decimate, self.no_decimate = decimate, bool(no_decimate)
        self._proxies: OrderedDict[tuple, tuple] = OrderedDict()  # (geometry key, target) -> (proxy, note)
        self._proxy_lock = threading.Lock()
        self._inspector = ThreadPoolExecutor(max_workers=1, thread_name_prefix="workbench-inspector")
        self._inspect_problems: dict[int, InspectionProblem] = {}  # touched only on the inspector
        self._build_token = 0
        self._selection_seq = 0
        self._listeners: list[Callable[[str], None]] = []

    # -- notification -------------------------------------------------------------------------
    def subscribe(self, fn: Callable[[str], None]) -> None:
        self._listeners.append(fn)

    def _notify(self, topic: str) -> None:
        for fn in list(self._listeners):
            try:
                fn(topic)
            except Exception:  # a broken listener must not kill a worker thread
                traceback.print_exc()

    def _bump(self) -> None:
        with self.lock:
            self.version += 1

    def set_error(self, message: str) -> None:
        with self.lock:
            self.error = message
        self._notify("error")

    def close(self, wait_s: float = 20.0) -> None:
        """Stop every run, wait (up to `wait_s`) for them to write their cancelled run files, then
        close every problem (their coverage worker pools)."""
        self.stop_runs()
        deadline = time.monotonic() + wait_s
        with self.lock:
            threads = [e.thread for e in self.runs.values() if e.thread is not None]
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        self._inspector.shutdown(wait=False, cancel_futures=True)
        with self.lock:
            problems = [*self._problems.values(), *self._inspect_problems.values()]
        for p in problems:
            with contextlib.suppress(Exception):
                p.close()
