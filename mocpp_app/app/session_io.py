"""Session IO: reopening a kept run file as a run, and the plan and run files the page downloads."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from mocpp_app.app.fronts import plan_objectives
from mocpp_app.app.run_registry import RunEntry
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import geometry_key_of
from mocpp_app.runs import plan_file, plan_points


class SessionIO:
    """WorkbenchState's files: reopen a session, export the selected plan or run.

    Part of WorkbenchState (uses its lock, runs, sessions, selection, version, _notify, _colour_for,
    evaluate_selection, latest_run, refresh_from_session)."""

    def reopen(self, session_id: str) -> RunEntry:
        """Load a session's run file (validated: one-line MocppError) as a run; reuses a known entry."""
        with self.lock:
            if session_id in self.runs:
                return self.runs[session_id]
        run = self.sessions.load(session_id)
        plans = list(run["plans"])
        obj, nd = plan_objectives(plans)
        history = run.get("history") or []
        planner = run["planner"]
        with self.lock:
            entry = RunEntry(
                key=session_id,
                planner=str(planner.get("name", "?")),
                params=dict(planner.get("params") or {}),
                seed=int(planner.get("seed") or 0),
                colour=self._colour_for(session_id),
                structure_sha=str(run["structure"].get("sha256", "")),
                structure_key=geometry_key_of(run["structure"]),
                settings=dict(run.get("settings") or {}),
                status="reopened",
                generation=int(history[-1]["generation"]) if history else 0,
                evaluations=int(run.get("evaluations") or 0),
                hypervolume=float(run.get("hypervolume") or 0.0),
                elapsed_s=float(run.get("runtime_s") or 0.0),
                fraction=1.0,
                front=obj[nd] if len(obj) else np.zeros((0, 2)),
                population=obj,
                run=run,
            )
            self.runs[session_id] = entry
            self.version += 1
        self._notify("runs")
        return entry

    def export_plan(self, expect: tuple[str, str] | None = None) -> tuple[str, dict[str, Any]]:
        """The selected plan as a mocpp-plan/1 document and a file name (may evaluate: slow).

        Exactly the plan shown: its waypoints and scores, named by its run and id (or uid while it has
        no id). With `expect=(run key, uid)` (what the page showed when Download was pressed) a
        selection that changed in the meantime is refused instead of exporting another plan."""
        with self.lock:
            sel = self.selection
            if sel is None:
                raise MocppError("select a plan first")
            if expect is not None and (sel.run_key, sel.uid) != tuple(expect):
                raise MocppError("the selection changed while downloading; press Download plan again")
        if sel.evaluation is None:
            self.evaluate_selection(sel)
        with self.lock:
            entry = self.runs[sel.run_key]
        problem = self.problem_of(entry)
        with self.lock:
            run = entry.run or {}
            if "structure" not in run and entry.problem is not None:
                run = entry.problem.describe()
            if "structure" not in run:
                raise MocppError("this run has not written its run file yet")
            plan = dict(sel.plan)
            if problem is not None:  # the positions scored (evaluate_selection), written exactly
                plan["waypoints"] = plan_points(problem, plan).tolist()
            if sel.evaluation is not None:
                # Scores of exactly the waypoints written (an older run file's, rounded to 0.1 mm,
                # are mapped back to its grid points), so `mocpp evaluate` on the file reproduces them.
                for k in ("coverage_score", "energy", "collisions"):
                    plan[k] = sel.evaluation[k]
            doc = plan_file(run, plan, entry.planner)
            doc["source"] = {"run": entry.key, "plan_id": sel.plan_id, "plan_uid": sel.uid}
            tag = f"plan{sel.plan_id}" if sel.plan_id is not None else f"plan-{sel.uid[:12]}"
            return f"{entry.key}-{tag}.json", copy.deepcopy(doc)

    def export_run(self) -> tuple[str, dict[str, Any]]:
        """The selected (or latest) run's run file."""
        with self.lock:
            sel = self.selection
            entry = self.runs.get(sel.run_key) if sel else self.latest_run()
        if entry is None:
            raise MocppError("no run yet")
        if entry.active or entry.run is None:
            self.refresh_from_session(entry)
        with self.lock:
            if entry.run is None:
                raise MocppError("this run has not written its run file yet")
            return f"{entry.key}.json", copy.deepcopy(entry.run)
