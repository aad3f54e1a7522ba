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
import copy
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure
from mocpp_app.planners import get_planner, load_planners
from mocpp_app.planners.base import Progress, Termination
from mocpp_app.problem import InspectionProblem
from mocpp_app.runs import SessionStore, plan_file, plan_to_dict, run_to_dict
from mocpp_app.settings import ModelSettings

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")
DEFAULT_REFERENCE = (1.01, 215.0)


def execute_run(problem, planner_name, params, seed, termination, callback=None, session=None):
    """runner.execute when the runner module exists; otherwise the same contract done locally."""
    try:
        from mocpp_app.planners.runner import execute
    except ModuleNotFoundError as exc:
        if exc.name != "mocpp_app.planners.runner":
            raise
        return _execute_locally(problem, planner_name, params, seed, termination, callback, session)
    return execute(problem, planner_name, params, seed, termination, callback=callback, session=session)


def _execute_locally(problem, planner_name, params, seed, termination, callback, session):
    import moocore

    cls = get_planner(planner_name)
    params = cls.resolve_params(params)
    result = cls().solve(problem, params, seed, termination, callback)
    obj = result.objectives()
    nd = result.nondominated()
    ref = DEFAULT_REFERENCE
    hv = float(moocore.hypervolume(obj[nd], ref=ref)) if len(obj) else 0.0
    run = run_to_dict(problem, result, reference_point=ref, hypervolume=hv)
    if session is not None:
        store, sid = session
        store.save(sid, run)
    return result, run


@dataclass
class RunEntry:
    """One run the workbench knows: started here (running or finished) or reopened from a session."""

    key: str  # the session id
    planner: str
    params: dict[str, Any]
    seed: int
    colour: str
    structure_sha: str
    settings: dict[str, Any]
    status: str = "running"  # running | finished | cancelled | failed | reopened
    problem: InspectionProblem | None = None
    termination: Termination | None = None
    started: float = field(default_factory=time.time)
    generation: int = 0
    evaluations: int = 0
    hypervolume: float = 0.0
    fraction: float | None = None
    elapsed_s: float = 0.0
    front: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    population: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    updates: int = 0
    run: dict[str, Any] | None = None  # latest run file content (plans)
    live: tuple = ()  # PlanRecords of the latest streamed front (Progress.plans), while running
    error: str = ""

    @property
    def active(self) -> bool:
        return self.status == "running"

    def plans(self) -> list[dict[str, Any]]:
        return list((self.run or {}).get("plans") or [])

    def front_plans(self) -> list[dict[str, Any]]:
        """Non-dominated plans of the run file, by increasing energy (the stepping order)."""
        plans = [p for p in self.plans() if p.get("nondominated")]
        return sorted(plans, key=lambda p: (p["energy"], p["coverage_score"]))


@dataclass
class Selection:
    """The plan being inspected."""

    seq: int
    run_key: str
    plan_id: int
    plan: dict[str, Any]
    evaluation: dict[str, Any] | None = None
    covered: np.ndarray | None = None
    edge_collides: np.ndarray | None = None
    rendered: bool = False
    message: str = ""
    live: bool = False  # taken from a running run's streamed front (plan_id = index in that front)


class WorkbenchState:
    """Thread-safe state of one workbench server; `listeners` are told what changed (by topic)."""

    def __init__(
        self,
        sessions: SessionStore,
        settings: ModelSettings | None = None,
        engine: str = "auto",
        workers: int = 1,
    ) -> None:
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
        self.version = 0  # bumped whenever something the chart shows changes
        self._problems: dict[tuple, InspectionProblem] = {}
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

    # -- structure, settings, grid ------------------------------------------------------------------
    def problem_for(self, structure: Structure, settings: ModelSettings) -> InspectionProblem:
        """A cached problem per (mesh, settings): reopened runs and reruns share edge caches."""
        key = (structure.sha256, repr(sorted(settings.to_dict().items())))
        with self.lock:
            prob = self._problems.get(key)
            if prob is None:
                prob = InspectionProblem(structure, settings, engine=self.engine, workers=self.workers)
                self._problems[key] = prob
            return prob

    def sibling_problem(self, base: InspectionProblem) -> InspectionProblem:
        """A problem like `base` for use on another thread: own engine, shared edge cache and grid."""
        prob = InspectionProblem(base.structure, base.settings, engine=self.engine, workers=self.workers)
        prob.cache = base.cache
        prob.__dict__["grid"] = base.grid  # the cached_property's slot: same grid, not rebuilt
        return prob

    def set_structure(self, structure: Structure, settings: ModelSettings | None = None) -> int:
        """Switch structure (and settings); the grid is built by `build_grid` (call it off the GUI)."""
        with self.lock:
            self.structure = structure
            if settings is not None:
                self.settings = settings
            self.problem = None
            self.grid_status = "building grid"
            self.error = ""
            self._build_token += 1
            token = self._build_token
            self.version += 1
        self._notify("structure")
        return token

    def set_settings(self, settings: ModelSettings) -> int:
        with self.lock:
            self.settings = settings
            self.problem = None
            self.grid_status = "building grid"
            self._build_token += 1
            token = self._build_token
            self.version += 1
        self._notify("settings")
        return token

    def build_grid(self, token: int) -> None:
        """Build the problem's grid for the current structure/settings (slow: run in a thread).

        A newer request (token) supersedes this one; only the latest result is installed.
        """
        with self.lock:
            structure, settings = self.structure, self.settings
        if structure is None:
            return
        try:
            prob = self.problem_for(structure, settings)
            _ = prob.grid
        except Exception as exc:  # noqa: BLE001 - shown to the operator as one line
            with self.lock:
                if token == self._build_token:
                    self.grid_status = "grid failed"
                    self.error = _one_line(exc)
            self._notify("error")
            return
        with self.lock:
            if token != self._build_token:
                return
            self.problem = prob
            self.grid_status = "ready"
            self.version += 1
        self._notify("grid")

    def set_error(self, message: str) -> None:
        with self.lock:
            self.error = message
        self._notify("error")

    # -- runs --------------------------------------------------------------------------------------
    def planners(self) -> dict[str, type]:
        return dict(load_planners())

    def start_run(self, planner: str, params: dict[str, Any], seed: int) -> RunEntry:
        """Start a run in a worker thread on the current problem; returns its entry at once."""
        cls = get_planner(planner)
        resolved = cls.resolve_params(params)
        with self.lock:
            if self.problem is None or self.structure is None:
                raise MocppError("the grid is not ready yet")
            key = self.sessions.new_id(planner)
            entry = RunEntry(
                key=key,
                planner=planner,
                params=resolved,
                seed=int(seed),
                colour=PALETTE[len(self.runs) % len(PALETTE)],
                structure_sha=self.structure.sha256,
                settings=self.settings.to_dict(),
                problem=self.problem,
                termination=Termination(),
            )
            self.runs[key] = entry
            self.version += 1
        thread = threading.Thread(target=self._worker, args=(entry,), name=f"run-{key}", daemon=True)
        thread.start()
        self._notify("runs")
        return entry

    def _worker(self, entry: RunEntry) -> None:
        def on_progress(progress: Progress) -> None:
            self._on_progress(entry, progress)

        problem = None
        try:
            problem = self.sibling_problem(entry.problem)
            result, run = execute_run(
                problem,
                entry.planner,
                entry.params,
                entry.seed,
                entry.termination,
                callback=on_progress,
                session=(self.sessions, entry.key),
            )
        except Exception as exc:  # noqa: BLE001 - reported in the page, the server keeps serving
            traceback.print_exc()
            with self.lock:
                entry.status = "failed"
                entry.error = _one_line(exc)
                self.version += 1
            self._notify("runs")
            return
        finally:
            if problem is not None:
                with contextlib.suppress(Exception):
                    problem.close()
        with self.lock:
            entry.run = run
            entry.status = "cancelled" if result.cancelled else "finished"
            entry.evaluations = int(run.get("evaluations") or entry.evaluations)
            entry.elapsed_s = float(run.get("runtime_s") or entry.elapsed_s)
            if run.get("hypervolume") is not None:
                entry.hypervolume = float(run["hypervolume"])
            obj = np.array([[p["coverage_score"], p["energy"]] for p in entry.plans()], float).reshape(-1, 2)
            nd = np.array([bool(p.get("nondominated")) for p in entry.plans()], bool)
            entry.front = obj[nd] if len(obj) else entry.front
            entry.population = obj
            entry.fraction = 1.0
            self.version += 1
        self._notify("runs")

    def _on_progress(self, entry: RunEntry, progress: Progress) -> None:
        with self.lock:
            entry.generation = int(progress.generation)
            entry.evaluations = int(progress.evaluations)
            entry.hypervolume = float(progress.hypervolume)
            entry.elapsed_s = float(progress.elapsed_s)
            entry.front = np.asarray(progress.front, float).reshape(-1, 2).copy()
            entry.population = np.asarray(progress.population, float).reshape(-1, 2).copy()
            entry.live = tuple(getattr(progress, "plans", ()) or ())
            frac = progress.fraction
            if frac is None:
                gens = entry.params.get("generations")
                evals = entry.params.get("evaluations")
                if gens:
                    frac = min(1.0, progress.generation / float(gens))
                elif evals:
                    frac = min(1.0, progress.evaluations / float(evals))
            entry.fraction = frac
            entry.updates += 1
            self.version += 1
        self._notify("progress")

    def stop_runs(self) -> int:
        """Ask every running run to stop (they keep what they found); returns how many."""
        n = 0
        with self.lock:
            for entry in self.runs.values():
                if entry.active and entry.termination is not None:
                    entry.termination.cancel.set()
                    n += 1
        return n

    def running(self) -> list[RunEntry]:
        with self.lock:
            return [e for e in self.runs.values() if e.active]

    def latest_run(self) -> RunEntry | None:
        with self.lock:
            return next(reversed(self.runs.values()), None) if self.runs else None

    def refresh_from_session(self, entry: RunEntry) -> None:
        """Reload a running run's plans from its session file (the runner keeps it updated)."""
        try:
            run = self.sessions.load(entry.key)
        except MocppError:
            return
        with self.lock:
            if entry.active:
                entry.run = run

    # -- sessions ------------------------------------------------------------------------------------
    def reopen(self, session_id: str) -> RunEntry:
        """Load a session's run file as a run (front, plans, settings); reuses a known entry."""
        with self.lock:
            if session_id in self.runs:
                return self.runs[session_id]
        run = self.sessions.load(session_id)
        if run.get("format") != "mocpp-run/1":
            raise MocppError(f"session {session_id}: not a mocpp-run/1 file")
        plans = list(run.get("plans") or [])
        obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float).reshape(-1, 2)
        nd = np.array([bool(p.get("nondominated")) for p in plans], bool)
        history = run.get("history") or []
        planner = run.get("planner") or {}
        with self.lock:
            entry = RunEntry(
                key=session_id,
                planner=str(planner.get("name", "?")),
                params=dict(planner.get("params") or {}),
                seed=int(planner.get("seed") or 0),
                colour=PALETTE[len(self.runs) % len(PALETTE)],
                structure_sha=str((run.get("structure") or {}).get("sha256", "")),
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

    def comparable(self) -> list[RunEntry]:
        """Runs on the structure shown now (the chart overlays these)."""
        with self.lock:
            sha = self.structure.sha256 if self.structure else None
            return [e for e in self.runs.values() if e.structure_sha == sha]

    # -- selection -------------------------------------------------------------------------------------
    def select(self, run_key: str, plan_id: int) -> Selection:
        """Make a plan of a run the selection (cheap); `evaluate_selection` fills in its coverage."""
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
            self._selection_seq += 1
            self.selection = Selection(self._selection_seq, run_key, int(plan_id), plan)
            self.version += 1
            return self.selection

    def select_objectives(self, run_key: str, objectives: tuple[float, float]) -> Selection:
        """Select the plan of a run closest to (coverage, energy): for fronts streamed without ids."""
        with self.lock:
            entry = self.runs.get(run_key)
            if entry is None:
                raise MocppError(f"no run {run_key!r}")
            live = entry.live if entry.active else ()
        if live:
            return self._select_live(entry, live, objectives)
        self.refresh_from_session(entry)
        with self.lock:
            plans = entry.plans()
            if not plans:
                raise MocppError("this run has not written any plans yet; try again after its next update")
            obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float)
            scale = np.maximum(np.ptp(obj, axis=0), 1e-9)
            d = np.linalg.norm((obj - np.asarray(objectives, float)) / scale, axis=1)
            best = plans[int(np.argmin(d))]
        return self.select(run_key, int(best["id"]))

    def _select_live(self, entry: RunEntry, live: tuple, objectives: tuple[float, float]) -> Selection:
        """Select from the front a running planner streamed (its plans have no run-file ids yet)."""
        obj = np.array([r.objectives for r in live], float).reshape(-1, 2)
        scale = np.maximum(np.ptp(obj, axis=0), 1e-9)
        index = int(np.argmin(np.linalg.norm((obj - np.asarray(objectives, float)) / scale, axis=1)))
        problem = entry.problem
        plan = plan_to_dict(problem, live[index], index, True)
        with self.lock:
            self._selection_seq += 1
            self.selection = Selection(self._selection_seq, entry.key, index, plan, live=True)
            self.version += 1
            return self.selection

    def _stepping_context(self) -> tuple:
        """The selection, the run to step along (the selected one, else the latest) and, while that
        run is active, its live plans with their order by energy."""
        with self.lock:
            sel = self.selection
            entry = self.runs.get(sel.run_key) if sel else self.latest_run()
        live = entry.live if entry is not None and entry.active else ()
        order = sorted(range(len(live)), key=lambda i: live[i].objectives[::-1])
        return sel, entry, live, order

    def step(self, delta: int) -> Selection | None:
        """Move the selection along its run's front (by energy); start at the latest run's front."""
        sel, entry, live, order = self._stepping_context()
        if entry is None:
            return None
        if live:
            at = (
                order.index(sel.plan_id)
                if sel and sel.live and sel.run_key == entry.key and sel.plan_id in order
                else None
            )
            k = (
                (0 if delta >= 0 else len(order) - 1)
                if at is None
                else max(0, min(len(order) - 1, at + delta))
            )
            return self._select_live(entry, live, live[order[k]].objectives)
        front = entry.front_plans()
        if not front:
            self.refresh_from_session(entry)
            front = entry.front_plans()
        if not front:
            return None
        ids = [int(p["id"]) for p in front]
        if sel is None or sel.run_key != entry.key or sel.plan_id not in ids:
            index = 0 if delta >= 0 else len(ids) - 1
        else:
            index = max(0, min(len(ids) - 1, ids.index(sel.plan_id) + delta))
        return self.select(entry.key, ids[index])

    def select_index(self, index: int) -> Selection | None:
        """Select the index-th plan (by energy) of the selected or latest run's front (the slider)."""
        sel, entry, live, order = self._stepping_context()
        if entry is None:
            return None
        if live:
            k = order[max(0, min(len(order) - 1, int(index)))]
            return self._select_live(entry, live, live[k].objectives)
        front = entry.front_plans()
        if not front:
            return None
        index = max(0, min(len(front) - 1, int(index)))
        return self.select(entry.key, int(front[index]["id"]))

    def problem_of(self, entry: RunEntry) -> InspectionProblem | None:
        """The problem a run's plans belong to (the run's own, or the current one if it matches)."""
        if entry.problem is not None:
            return entry.problem
        with self.lock:
            if self.structure is None or entry.structure_sha != self.structure.sha256:
                return None
            try:
                settings = ModelSettings.from_dict(entry.settings)
            except (MocppError, TypeError):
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
        points = np.asarray(selection.plan["waypoints"], float).reshape(-1, 3)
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

    # -- export ----------------------------------------------------------------------------------------
    def export_plan(self) -> tuple[str, dict[str, Any]]:
        """The selected plan as a mocpp-plan/1 document, and a file name for it (may evaluate: slow)."""
        with self.lock:
            sel = self.selection
            if sel is None:
                raise MocppError("select a plan first")
        if sel.evaluation is None:
            self.evaluate_selection(sel)
        with self.lock:
            entry = self.runs[sel.run_key]
            run = entry.run or {}
            if "structure" not in run and entry.problem is not None:
                run = entry.problem.describe()
            if "structure" not in run:
                raise MocppError("this run has not written its run file yet")
            plan = dict(sel.plan)
            if sel.evaluation is not None:
                # Scores of exactly the waypoints written (the run file rounds positions to 0.1 mm),
                # so `mocpp evaluate` on the exported file reproduces them.
                for k in ("coverage_score", "energy", "collisions"):
                    plan[k] = sel.evaluation[k]
            doc = plan_file(run, plan, entry.planner)
            return f"{entry.key}-plan{sel.plan_id}.json", copy.deepcopy(doc)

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

    # -- comparison ------------------------------------------------------------------------------------
    def comparison_rows(self) -> tuple[list[dict[str, Any]], tuple[float, float]]:
        """Hypervolume (one common reference point), evaluations, runtime of each comparable run."""
        import moocore

        runs = self.comparable()
        refs = [
            tuple((e.run or {}).get("reference_point") or DEFAULT_REFERENCE)
            for e in runs
            if e.run is not None
        ]
        ref = np.max(np.array(refs or [DEFAULT_REFERENCE], float), axis=0)
        rows = []
        with self.lock:
            for e in runs:
                front = np.asarray(e.front, float).reshape(-1, 2)
                inside = front[(front < ref).all(axis=1)] if len(front) else front
                hv = float(moocore.hypervolume(inside, ref=ref)) if len(inside) else 0.0
                rows.append(
                    {
                        "key": e.key,
                        "planner": e.planner,
                        "seeded": e.params.get("seeded"),
                        "status": e.status,
                        "colour": e.colour,
                        "hypervolume": hv,
                        "evaluations": e.evaluations,
                        "runtime_s": e.elapsed_s,
                        "front": len(front),
                    }
                )
        return rows, tuple(float(x) for x in ref)

    def close(self) -> None:
        self.stop_runs()
        self._inspector.shutdown(wait=False, cancel_futures=True)
        with self.lock:
            problems = [*self._problems.values(), *self._inspect_problems.values()]
        for p in problems:
            with contextlib.suppress(Exception):
                p.close()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
