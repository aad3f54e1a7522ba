"""The refine job: one shown plan made cheaper by local search in a thread, added to its run as a new plan."""

from __future__ import annotations

import contextlib
import copy
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mocpp_app.app.fronts import mark_front, plan_objectives, run_hypervolume
from mocpp_app.app.run_registry import RunEntry
from mocpp_app.app.words import one_line
from mocpp_app.errors import MocppError
from mocpp_app.runs import plan_points, plan_to_dict


@dataclass
class RefineJob:
    """The refinement of one shown plan (one at a time): progress while it runs, the new plan's id."""

    run_key: str
    uid: str
    name: str
    source: dict[str, Any]
    max_seconds: float
    status: str = "refining"  # refining | done | cancelled | failed
    moves: int = 0
    energy: float | None = None
    coverage_score: float | None = None
    start: tuple[float, float] | None = None
    elapsed_s: float = 0.0
    fraction: float | None = None
    stopped: str = ""
    plan_id: int | None = None
    error: str = ""
    cancel: threading.Event = field(default_factory=threading.Event)
    started: float = field(default_factory=time.monotonic)
    thread: threading.Thread | None = None


class Refining:
    """WorkbenchState's refinement (one job at a time, in `refining`).

    Part of WorkbenchState (uses its lock, runs, selection, refining, sessions, version, _notify,
    problem_of, sibling_problem, select)."""

    def refine_selection(
        self, expect: tuple[str, str], max_seconds: float = 30.0, on_done: Callable[[], None] | None = None
    ) -> RefineJob:
        """Refine the shown plan (`expect` = its (run key, uid)) in a background thread.

        The refined plan is added to its run (a new id, `refined_from` the source's id or uid), the
        run's front marks are recomputed and its session file rewritten, then it is selected."""
        with self.lock:
            sel = self.selection
            if sel is None or (sel.run_key, sel.uid) != tuple(expect):
                raise MocppError("select a plan first (the selection changed)")
            if self.refining is not None and self.refining.status == "refining":
                raise MocppError("a plan is being refined already; wait for it or stop it")
            entry = self.runs.get(sel.run_key)
            if entry is None or entry.active:
                raise MocppError("this run is still going: stop it or wait for it to end, then refine")
            if len(sel.plan["waypoints"]) < 2:
                raise MocppError("a plan needs at least two waypoints to be refined")
            plan = copy.deepcopy(sel.plan)
            job = RefineJob(entry.key, sel.uid, sel.name, plan, float(max_seconds))
            self.refining = job
            self.version += 1
        base = self.problem_of(entry)
        if base is None:
            with self.lock:
                job.status, job.error = "failed", "this run is on another structure: show it first"
            raise MocppError(job.error)
        job.thread = threading.Thread(
            target=self._refine_worker, args=(job, entry, base, on_done), name="refine", daemon=True
        )
        job.thread.start()
        return job

    def _refine_worker(self, job: RefineJob, entry: RunEntry, base, on_done) -> None:
        from mocpp_app.planners.base import PlanRecord
        from mocpp_app.planners.refine import refine_plan

        def on_step(step) -> None:
            with self.lock:
                job.moves, job.energy = step.moves, float(step.energy)
                job.coverage_score, job.elapsed_s = float(step.coverage_score), float(step.elapsed_s)
                job.fraction = step.fraction
                self.version += 1

        problem = None
        try:
            problem = self.sibling_problem(base)
            res = refine_plan(
                problem, plan_points(problem, job.source), job.max_seconds, on_step, cancel=job.cancel
            )
            record = PlanRecord(res.waypoints, None, res.coverage_score, res.energy, res.collisions)
            with self.lock:
                plans = entry.plans()
                new_id = max((int(p["id"]) for p in plans), default=-1) + 1
                plan = plan_to_dict(problem, record, new_id, True)
                plan["refined_from"] = job.source["id"] if job.source.get("id") is not None else job.uid
                plan["refine"] = res.to_dict()
                run = dict(entry.run or {})
                run["plans"] = mark_front([*plans, plan])
                entry.run = run
                obj, nd = plan_objectives(run["plans"])
                entry.front, entry.population = obj[nd], obj
                entry.hypervolume = run_hypervolume(run, entry.hypervolume)
                run["hypervolume"] = round(entry.hypervolume, 6)
                job.status, job.plan_id = ("cancelled" if res.stopped == "cancelled" else "done"), new_id
                job.energy, job.coverage_score = res.energy, res.coverage_score
                job.start = (res.start_coverage_score, res.start_energy)
                job.stopped, job.elapsed_s = res.stopped, res.elapsed_s
                self.version += 1
            with contextlib.suppress(MocppError):  # a read-only sessions folder keeps it in memory
                self.sessions.save(entry.key, run)
            self.select(entry.key, new_id)
        except Exception as exc:  # noqa: BLE001 - shown in the page as one line
            if not isinstance(exc, MocppError):
                traceback.print_exc()
            with self.lock:
                job.status, job.error = "failed", one_line(exc)
                self.version += 1
        finally:
            if problem is not None:
                with contextlib.suppress(Exception):
                    problem.close()
        self._notify("refine")
        if on_done is not None:
            on_done()

    def stop_refining(self) -> bool:
        with self.lock:
            job = self.refining
            if job is None or job.status != "refining":
                return False
            job.cancel.set()
            return True
