"""The sampling planner's starts as separate tasks on a Dask cluster (`mocpp plan --planner sampling
--dask ADDRESS`): starts are independent and depend only on (seed, start index), so a task per start
gives the same plans as running them one after another.

The address is not a planner parameter (it says where the run goes, not what it computes, and is not
recorded as one): `use_dask(address)` sets it for the runs started inside the `with` block. Each Dask
worker process keeps one InspectionProblem per structure and model (one coverage engine, built once),
so the tasks after its first pay no set-up.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

from mocpp_app.errors import MocppError

# How long to wait for a scheduler before saying it cannot be reached (dask retries until then).
CONNECT_TIMEOUT_ENV = "MOCPP_DASK_TIMEOUT"
DEFAULT_CONNECT_TIMEOUT = "15s"
_ADDRESS: contextvars.ContextVar[str | None] = contextvars.ContextVar("mocpp_sampling_dask", default=None)
_worker_problems: dict[tuple, Any] = {}  # in a Dask worker: problems by (mesh, model, engine)


@contextlib.contextmanager
def use_dask(address: str | None) -> Iterator[None]:
    """Sampling runs started inside this block send their starts to the scheduler at `address`."""
    token = _ADDRESS.set(address or None)
    try:
        yield
    finally:
        _ADDRESS.reset(token)


def dask_address() -> str | None:
    """The scheduler address set by use_dask, or None (local processes)."""
    return _ADDRESS.get()


def _problem(structure, settings, engine: str):
    """This worker's problem for the structure and model (made once per worker process)."""
    import json

    model = json.dumps(settings.to_dict(), sort_keys=True)
    key = (structure.geometry_key, structure.triangles, model, engine)
    problem = _worker_problems.get(key)
    if problem is None:
        import atexit

        from mocpp_app.problem import InspectionProblem

        problem = InspectionProblem(structure, settings, engine=engine, workers=1)
        atexit.register(problem.close)
        _worker_problems[key] = problem
    return problem


def start_task(payload: tuple, si: int, q0) -> list[tuple]:
    """One start on a Dask worker: its plans (si, fi, plan, report), one per target f. The start
    function comes with the payload (the sampling planner's run_start, pickled by name), so this
    module does not import the planner that imports it."""
    structure, settings, engine, params, fs, seed, reach, run_start = payload
    problem = _problem(structure, settings, engine)
    out: list[tuple] = []
    run_start(problem, params, fs, seed, si, q0, reach, lambda: False, lambda *plan: out.append(plan))
    return out


def connect(address: str):
    """A dask.distributed Client of the scheduler at `address` (one clear line if it cannot be had),
    waiting up to $MOCPP_DASK_TIMEOUT (a Dask duration, default 15s) for it."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise MocppError("--dask needs dask.distributed: pip install 'dask[distributed]'") from None
    timeout = os.environ.get(CONNECT_TIMEOUT_ENV) or DEFAULT_CONNECT_TIMEOUT
    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise MocppError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None


def run_dask(
    problem,
    params: dict[str, Any],
    fs,
    seed: int,
    starts: list,
    reach,
    client,
    stop: Callable[[], bool],
    on_plan: Callable[..., None],
    run_start: Callable[..., bool],
) -> bool:
    """Every start as a task on the cluster of `client` (closed at the end); each start's plans reach
    `on_plan` when its task ends. Returns True when `stop()` cancelled the rest."""
    cancelled = False
    try:
        engine = problem.visibility.engine_name
        payload = (problem.structure, problem.settings, engine, params, fs, seed, reach, run_start)
        [shared] = client.scatter([payload], hash=False)
        stamp = time.monotonic_ns()
        pending = {
            client.submit(start_task, shared, si, q0, key=f"mocpp-sampling-start-{si}-{stamp}", pure=False)
            for si, q0 in enumerate(starts)
        }
        while pending:
            if stop():
                cancelled = True
                client.cancel(list(pending))
                break
            done = {fut for fut in pending if fut.done()}
            if not done:
                time.sleep(0.2)
                continue
            pending -= done
            for fut in sorted(done, key=lambda f: f.key):
                for plan in fut.result():  # a task's error is this run's error
                    on_plan(*plan)
    finally:
        client.close()
    return cancelled
