"""One entry point for running any planner: the CLI, the workbench and the experiments call `execute`.

It resolves the planner, runs it with the caller's termination (and cancel event), scores the result
against the structure's fixed hypervolume reference point, builds the mocpp-run/1 document and,
given a session, keeps `sessions/<id>/run.json` rewritten atomically while the run goes on.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from typing import Any

from mocpp_app.coverage.service import CoverageWorkerError
from mocpp_app.errors import MocppError
from mocpp_app.planners import get_planner
from mocpp_app.planners.base import PlannerResult, Progress, ProgressCallback, Termination
from mocpp_app.planners.rescore import rescore_result
from mocpp_app.runs import SessionStore, now_iso, run_to_dict

SESSION_WRITE_INTERVAL_S = 2.0


def _partial_result(name: str, params: dict[str, Any], seed: int, history: list[Progress]) -> PlannerResult:
    """A PlannerResult standing for a run in progress: the latest front's plans and the history."""
    last = history[-1]
    return PlannerResult(
        planner=name,
        params=params,
        seed=seed,
        plans=list(last.plans),
        history=list(history),
        evaluations=last.evaluations,
        runtime_s=last.elapsed_s,
        cancelled=False,
        extra={"running": True, "generation": last.generation},
    )


def result_hypervolume(problem, result: PlannerResult) -> tuple[tuple[float, float], float]:
    """(reference point, hypervolume of the result's front) at the structure's fixed reference point."""
    from mocpp_app.indicators import hypervolume
    from mocpp_app.planners.reference import reference_point

    ref = reference_point(problem)
    obj = result.objectives()
    return ref, hypervolume(obj[result.nondominated()] if len(obj) else obj, ref)


def check_problem(cls, problem) -> None:
    """Refuse, before a run, a problem the planner cannot work on (an empty candidate grid)."""
    if not getattr(cls, "needs_grid", True):
        return
    count = int(problem.grid.count)
    if count >= 2:
        return
    s = problem.settings
    name = problem.structure.name
    raise MocppError(
        f"the candidate grid is empty ({count} point{'s' if count != 1 else ''}): no lattice point of the "
        f"box padded {s.pad:g} m around {name} is at least {s.buffer:g} m (--buffer) from it; "
        "lower --buffer, or raise --pad or --volume-scaling"
    )


def _stderr_warning(message: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        print(f"mocpp: warning: {message}", file=sys.stderr)


def execute(
    problem,
    planner_name: str,
    params: dict[str, Any] | None,
    seed: int,
    termination: Termination,
    callback: ProgressCallback | None = None,
    session: tuple[SessionStore, str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> tuple[PlannerResult, dict[str, Any]]:
    """Run a planner to completion (or cancellation); return its result and its run-file dict.

    With `session=(store, id)` the session's run.json holds the partial front at most every ~2 s
    and the complete run at the end (always a valid mocpp-run/1 document). A session write that
    fails never stops the run: `warn` (default: a line on stderr) is told once, the run goes on,
    and the run file records the failure under extra.session_error.
    An empty candidate grid is refused before the run; a run that returns no plan at all is an
    error (MocppError), not a success, unless it was cancelled (Stop, a signal). When the coverage
    workers cannot go on (CoverageWorkerError) after a first generation, the run ends like a cancel
    with the front found so far, and extra.stopped_by says why.
    """
    from mocpp_app.planners.reference import reference_point

    cls = get_planner(planner_name)
    resolved = cls.resolve_params(params)
    check_problem(cls, problem)
    say = warn or _stderr_warning
    created = now_iso()
    ref = reference_point(problem)  # computed before the run, so progress hypervolumes share it
    history: list[Progress] = []
    last_write = [0.0]
    session_error: list[str] = []

    def save_session(run: dict[str, Any]) -> None:
        store, sid = session
        try:
            store.save(sid, run)
        except (MocppError, OSError) as exc:
            if not session_error:
                session_error.append(str(exc))
                say(f"session {sid} could not be written ({exc}); the run goes on")

    def on_progress(progress: Progress) -> None:
        history.append(progress)
        if callback is not None:
            callback(progress)
        if session is not None and time.monotonic() - last_write[0] >= SESSION_WRITE_INTERVAL_S:
            partial = _partial_result(planner_name, resolved, seed, history)
            save_session(run_to_dict(problem, partial, ref, progress.hypervolume, created))
            last_write[0] = time.monotonic()

    if getattr(problem, "proxy", None) is not None and getattr(problem, "proxy_model", 1) is None:
        problem.calibrate_proxy()  # the search's scores estimate the full mesh's (problem.py)
    try:
        result = cls().solve(problem, resolved, seed, termination, on_progress)
    except CoverageWorkerError as exc:  # workers keep dying: end the run with what it found
        if not history or not history[-1].plans:
            raise
        result = _partial_result(planner_name, resolved, seed, history)
        result.cancelled = True
        result.extra = {"generation": history[-1].generation, "stopped_by": str(exc)}
    result = rescore_result(problem, result)  # planned on a proxy: the run file has full-mesh scores
    ref, hv = result_hypervolume(problem, result)
    if session_error:
        result.extra = {**result.extra, "session_error": session_error[0]}
    run = run_to_dict(problem, result, ref, hv, created)
    if session is not None:
        save_session(run)
        if session_error:
            run["extra"] = {**run.get("extra", {}), "session_error": session_error[0]}
    if not result.plans and not termination.cancel.is_set():  # a time limit is no excuse
        raise MocppError(
            f"{planner_name} returned no plan on {problem.structure.name} (grid of "
            f"{problem.grid.count} candidate waypoints); nothing to write (raise --max-seconds?)"
        )
    return result, run
