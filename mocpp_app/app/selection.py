"""The selection: the one plan being inspected, named by (run key, plan uid) so it survives the live
front being renumbered, chosen by click, slider or step, re-mapped to its id when its run ends."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocpp_app.app.fronts import nearest, plan_objectives
from mocpp_app.app.run_registry import RunEntry
from mocpp_app.errors import MocppError
from mocpp_app.problem import InspectionProblem
from mocpp_app.runs import plan_points, plan_to_dict
from mocpp_app.settings import ModelSettings


@dataclass
class Selection:
    """The plan being inspected: one plan of one run, named by (run key, plan uid).

    `plan_id` is the plan's id in the run's final run file, and None while the run is still going
    (ids are renumbered every generation then) or when the plan is not in the final file (`gone`).
    """

    seq: int
    run_key: str
    uid: str
    plan: dict[str, Any]
    plan_id: int | None = None
    evaluation: dict[str, Any] | None = None
    covered: np.ndarray | None = None
    edge_collides: np.ndarray | None = None
    rendered: bool = False
    message: str = ""
    live: bool = False  # taken from a running run's streamed front
    gone: bool = False  # the run ended and its final file does not hold this plan

    @property
    def name(self) -> str:
        if self.plan_id is not None:
            return f"plan {self.plan_id} (#{self.uid[:6]})"
        return f"plan #{self.uid[:6]}"


class PlanSelection:
    """WorkbenchState's selection: choose, step along the front, re-map, evaluate on the inspector.

    Part of WorkbenchState (uses its lock, runs, selection, structure, _selection_seq, _inspector,
    _inspect_problems, problem_for, sibling_problem, latest_run, refresh_from_session)."""

    def _install(self, entry: RunEntry, uid: str, plan: dict[str, Any], live: bool) -> Selection:
        """Make (entry, uid) the selection; called with the lock held."""
        self._selection_seq += 1
        plan_id = None if (live or entry.active) else int(plan["id"])
        self.selection = Selection(self._selection_seq, entry.key, uid, plan, plan_id=plan_id, live=live)
        self.version += 1
        return self.selection

    def _live_plan(self, entry: RunEntry, index: int) -> dict[str, Any]:
        plan = plan_to_dict(entry.problem, entry.live[index], index, True)
        plan["id"] = None  # a live plan has no run-file id yet
        return plan

    def _remap_selection(self, entry: RunEntry) -> None:
        """After a run ends (lock held): the selected plan of this run gets its id in the final
        file, with the file's scores, or is marked gone (still shown and exportable as what it is)."""
        sel = self.selection
        if sel is None or sel.run_key != entry.key:
            return
        plan = entry.file_plan(sel.uid)
        if plan is not None:
            sel.plan, sel.plan_id, sel.live, sel.gone = plan, int(plan["id"]), False, False
            sel.message = ""
        else:
            sel.plan_id, sel.live, sel.gone = None, False, True
            sel.message = (
                f"the run ended and its final file does not hold plan #{sel.uid[:6]} "
                "(it left the population); it is still shown and exported as it is"
            )
        self.version += 1

    def select(self, run_key: str, plan_id: int) -> Selection:
        """Select a plan of a finished/reopened run by its run-file id."""
        with self.lock:
            entry = self.runs.get(run_key)
            if entry is None:
                raise MocppError(f"no run {run_key!r}")
        if entry.active or not entry.plans():
            self.refresh_from_session(entry)
        with self.lock:
            plan = next((p for p in entry.plans() if int(p["id"]) == int(plan_id)), None)
            if plan is None:
                raise MocppError(f"run {run_key} has no plan {plan_id} (yet)")
            return self._install(entry, entry.uid_of(plan), plan, live=False)

    def select_uid(self, run_key: str, uid: str, objectives: tuple[float, float] | None = None) -> Selection:
        """Select exactly the plan `uid` of a run (a chart click); when it is no longer there (the
        front moved on since the chart was drawn), the run's plan nearest `objectives`."""
        with self.lock:
            entry = self.runs.get(run_key)
            if entry is None:
                raise MocppError(f"no run {run_key!r}")
            if entry.active and uid in entry.live_uids:
                i = entry.live_uids.index(uid)
                return self._install(entry, uid, self._live_plan(entry, i), live=True)
            if not entry.active:
                plan = entry.file_plan(uid)
                if plan is not None:
                    return self._install(entry, uid, plan, live=False)
        if objectives is None:
            raise MocppError(f"run {run_key} no longer has plan #{uid[:6]}")
        return self.select_objectives(run_key, objectives)

    def select_objectives(self, run_key: str, objectives: tuple[float, float]) -> Selection:
        """Select the plan of a run closest to (coverage, energy)."""
        target = np.asarray(objectives, float)
        if target.shape != (2,) or not np.isfinite(target).all():
            raise MocppError("a point needs two finite numbers (coverage score, energy)")
        with self.lock:
            entry = self.runs.get(run_key)
            if entry is None:
                raise MocppError(f"no run {run_key!r}")
            if entry.active and entry.live:
                obj = np.array([r.objectives for r in entry.live], float).reshape(-1, 2)
                i = nearest(obj, target)
                return self._install(entry, entry.live_uids[i], self._live_plan(entry, i), live=True)
        self.refresh_from_session(entry)
        with self.lock:
            plans = entry.plans()
            if not plans:
                raise MocppError("this run has not written any plans yet; try again after its next update")
            obj, _ = plan_objectives(plans)
            best = plans[nearest(obj, target)]
            return self._install(entry, entry.uid_of(best), best, live=False)

    def _front_of(self, entry: RunEntry) -> list[tuple[str, Callable[[], dict[str, Any]], bool]]:
        """The run's front in stepping order (by energy) as (uid, plan maker, live); lock held."""
        if entry.active and entry.live:
            order = sorted(range(len(entry.live)), key=lambda i: entry.live[i].objectives[::-1])
            return [(entry.live_uids[i], lambda i=i: self._live_plan(entry, i), True) for i in order]
        return [(entry.uid_of(p), lambda p=p: p, False) for p in entry.front_plans()]

    def front_uids(self) -> tuple[RunEntry | None, list[str]]:
        """The run the slider steps along and its front's uids in order (the slider's positions)."""
        with self.lock:
            sel = self.selection
            entry = self.runs.get(sel.run_key) if sel else self.latest_run()
            if entry is None:
                return None, []
            return entry, [u for u, _, _ in self._front_of(entry)]

    def _step_to(self, index: int | None, delta: int) -> Selection | None:
        with self.lock:
            sel = self.selection
            entry = self.runs.get(sel.run_key) if sel else self.latest_run()
        if entry is None:
            return None
        if not entry.active and not entry.front_plans():
            self.refresh_from_session(entry)
        with self.lock:
            front = self._front_of(entry)
            if not front:
                return None
            uids = [u for u, _, _ in front]
            if index is None:
                at = (
                    uids.index(sel.uid)
                    if sel is not None and sel.run_key == entry.key and sel.uid in uids
                    else None
                )
                k = (0 if delta >= 0 else len(uids) - 1) if at is None else at + delta
            else:
                k = index
            k = max(0, min(len(uids) - 1, int(k)))
            uid, make, live = front[k]
            return self._install(entry, uid, make(), live=live)

    def step(self, delta: int) -> Selection | None:
        """Move the selection along its run's front (by energy); start at the latest run's front."""
        return self._step_to(None, delta)

    def select_index(self, index: int) -> Selection | None:
        """Select the index-th plan (by energy) of the selected or latest run's front (the slider)."""
        return self._step_to(int(index), 0)

    def problem_of(self, entry: RunEntry) -> InspectionProblem | None:
        """The problem a run's plans belong to (the run's own, or the current one if it matches)."""
        if entry.problem is not None:
            return entry.problem
        with self.lock:
            if self.structure is None or entry.structure_key != self.structure.geometry_key:
                return None
            try:
                settings = ModelSettings.from_dict(entry.settings)
            except (MocppError, TypeError, ValueError):
                return None
            structure = self.structure
        return self.problem_for(structure, settings)

    def evaluate_selection(self, selection: Selection) -> Selection:
        """Coverage mask and scores of the selected plan (slow on big meshes: run in a thread)."""
        entry = self.runs[selection.run_key]
        problem = self.problem_of(entry)
        if problem is None:
            selection.message = "this run is on another structure; its plan is not drawn"
            return selection
        points = plan_points(problem, selection.plan)
        ev = self._inspector.submit(self._inspect, problem, points).result()
        with self.lock:
            selection.evaluation = ev.to_dict()
            selection.covered = ev.covered
            selection.edge_collides = ev.edge_collides
        return selection

    def _inspect(self, base: InspectionProblem, points: np.ndarray):
        """Runs on the inspector thread only, so its problems' engines stay on one thread."""
        prob = self._inspect_problems.get(id(base))
        if prob is None:
            prob = self._inspect_problems[id(base)] = self.sibling_problem(base)
        return prob.evaluate(points)
