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
import hashlib
import json
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure, geometry_key_of
from mocpp_app.planners import get_planner, load_planners
from mocpp_app.planners.base import Progress, Termination
from mocpp_app.problem import InspectionProblem
from mocpp_app.runs import SessionStore, plan_file, plan_to_dict
from mocpp_app.settings import ModelSettings

PALETTE = (
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e",
    "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#393b79",
)  # fmt: skip
DEFAULT_REFERENCE = (1.01, 215.0)
START_GUARD_S = 1.5  # a second Start within this time of an accepted one is a double click


def execute_run(problem, planner_name, params, seed, termination, callback=None, session=None):
    """The runner's contract: a run (with its session file kept up to date) and its run file."""
    from mocpp_app.planners.runner import execute

    return execute(problem, planner_name, params, seed, termination, callback=callback, session=session)


def plan_uid(waypoints: Any) -> str:
    """A plan's identity within a run: a hash of its waypoints as the run file writes them (0.1 mm).

    Plan ids of a run file are positions in the final population, and a running run's front is
    renumbered every generation, so a selection names its plan by this instead: the same plan has
    the same uid on the live front, in every partial session file and in the final run file.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    rounded = [[round(float(v), 4) for v in p] for p in pts]
    return hashlib.sha256(json.dumps(rounded, separators=(",", ":")).encode()).hexdigest()[:12]


@dataclass
class RunEntry:
    """One run the workbench knows: started here (running or finished) or reopened from a session."""

    key: str  # the session id
    planner: str
    params: dict[str, Any]
    seed: int
    colour: str
    structure_sha: str  # the mesh file's sha256 (how a kept upload is found)
    settings: dict[str, Any]
    status: str = "running"  # running | finished | cancelled | failed | reopened
    problem: InspectionProblem | None = None
    termination: Termination | None = None
    started: float = field(default_factory=time.time)
    started_by: int | None = None  # the browser (viser client id) that pressed Start
    structure_key: str = ""  # the mesh as read (Structure.geometry_key; default: the file in metres, z up)
    generation: int = 0
    evaluations: int = 0
    hypervolume: float = 0.0
    fraction: float | None = None
    elapsed_s: float = 0.0
    front: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    population: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    updates: int = 0
    run: dict[str, Any] | None = None  # latest run file content (plans), validated
    live: tuple = ()  # PlanRecords of the latest streamed front (Progress.plans), while running
    live_uids: tuple[str, ...] = ()  # plan_uid of each live record
    error: str = ""
    thread: threading.Thread | None = None
    _uids: dict[int, str] = field(default_factory=dict)  # run-file plan id -> uid (of `run`)
    _uids_of: int = 0  # id() of the run dict _uids belongs to

    def __post_init__(self) -> None:
        self.structure_key = self.structure_key or self.structure_sha

    @property
    def active(self) -> bool:
        return self.status == "running"

    def plans(self) -> list[dict[str, Any]]:
        return list((self.run or {}).get("plans") or [])

    def front_plans(self) -> list[dict[str, Any]]:
        """Non-dominated plans of the run file, by increasing energy (the stepping order)."""
        plans = [p for p in self.plans() if p.get("nondominated")]
        return sorted(plans, key=lambda p: (p["energy"], p["coverage_score"]))

    def uid_of(self, plan: dict[str, Any]) -> str:
        """The uid of a plan of this run's file (cached per run file)."""
        if self._uids_of != id(self.run):
            self._uids, self._uids_of = {}, id(self.run)
        pid = int(plan["id"])
        uid = self._uids.get(pid)
        if uid is None:
            uid = self._uids[pid] = plan_uid(plan["waypoints"])
        return uid

    def file_plan(self, uid: str) -> dict[str, Any] | None:
        return next((p for p in self.plans() if self.uid_of(p) == uid), None)

    def describe(self) -> str:
        """Planner, seed and the parameters this run was started with (shown with the run)."""
        params = ", ".join(f"{k} {v}" for k, v in sorted(self.params.items()))
        return f"{self.planner} · seed {self.seed}" + (f" · {params}" if params else "")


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
        self.refining: RefineJob | None = None
        self.reachable: dict[str, Any] | None = None  # {token, status, fraction, mask, seconds, error}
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
        key = (structure.geometry_key, repr(sorted(settings.to_dict().items())))
        with self.lock:
            prob = self._problems.get(key)
            if prob is None:
                prob = InspectionProblem(structure, settings, engine=self.engine, workers=self.workers)
                self._problems[key] = prob
            return prob

    def sibling_problem(self, base: InspectionProblem, workers: int | None = None) -> InspectionProblem:
        """A problem like `base` for use on another thread: own engine, shared edge cache and grid."""
        n = self.workers if workers is None else workers
        prob = InspectionProblem(base.structure, base.settings, engine=self.engine, workers=n)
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
        threading.Thread(target=self.compute_reachable, args=(token,), name="reachable", daemon=True).start()

    def compute_reachable(self, token: int) -> None:
        """The structure's reachable coverage (what no candidate waypoint can see), after the grid;
        slow on big meshes (cached on disk by coverage.reachable): run it in its own thread."""
        with self.lock:
            base = self.problem
            if base is None or token != self._build_token:
                return
            self.reachable = {"token": token, "status": "computing", "started": time.monotonic()}
            self.version += 1
        self._notify("reachable")
        prob = None
        try:
            from mocpp_app.coverage.reachable import reachable_coverage

            # Worker processes: moderngl holds the GIL, and one long batch in a server thread would
            # freeze the page (and every run's thread) until it is done.
            prob = self.sibling_problem(base, workers=max(2, self.workers))
            fraction, mask = reachable_coverage(prob)
            result = {"status": "ready", "fraction": float(fraction), "mask": np.asarray(mask, bool)}
        except Exception as exc:  # noqa: BLE001 - said in the page; inspection works without it
            if not isinstance(exc, MocppError):
                traceback.print_exc()
            result = {"status": "failed", "error": _one_line(exc)}
        finally:
            if prob is not None:
                with contextlib.suppress(Exception):
                    prob.close()
        with self.lock:
            if token != self._build_token:
                return
            started = self.reachable.get("started", time.monotonic()) if self.reachable else time.monotonic()
            self.reachable = {"token": token, "seconds": time.monotonic() - started, **result}
            self.version += 1
        self._notify("reachable")

    def reachable_mask(self) -> np.ndarray | None:
        with self.lock:
            r = self.reachable
            if r is None or r.get("status") != "ready" or r.get("token") != self._build_token:
                return None
            return r["mask"]

    def set_error(self, message: str) -> None:
        with self.lock:
            self.error = message
        self._notify("error")

    # -- runs --------------------------------------------------------------------------------------
    def _colour_for(self, key: str) -> str:
        """A run's colour from its id (the same after a restart), moved on to the next colour only
        when a run already shown has that one (lock held)."""
        used = {e.colour for e in self.runs.values()}
        start = int(hashlib.sha256(key.encode()).hexdigest()[:8], 16) % len(PALETTE)
        for k in range(len(PALETTE)):
            colour = PALETTE[(start + k) % len(PALETTE)]
            if colour not in used:
                return colour
        return PALETTE[start]

    def planners(self) -> dict[str, type]:
        return dict(load_planners())

    def start_run(
        self, planner: str, params: dict[str, Any], seed: int, client: int | None = None
    ) -> RunEntry:
        """Start a run in a worker thread on the current problem; returns its entry at once."""
        cls = get_planner(planner)
        resolved = cls.resolve_params(params)
        if isinstance(seed, bool) or not isinstance(seed, int | float) or not np.isfinite(seed) or seed < 0:
            raise MocppError(f"random seed must be a non-negative integer, got {seed!r}")
        with self.lock:
            if self.problem is None or self.structure is None:
                raise MocppError("the grid is not ready yet")
            key = self.sessions.new_id(planner)
            entry = RunEntry(
                key=key,
                planner=planner,
                params=resolved,
                seed=int(seed),
                colour=self._colour_for(key),
                structure_sha=self.structure.sha256,
                structure_key=self.structure.geometry_key,
                settings=self.settings.to_dict(),
                problem=self.problem,
                termination=Termination(),
                started_by=client,
            )
            self.runs[key] = entry
            self.version += 1
        entry.thread = threading.Thread(target=self._worker, args=(entry,), name=f"run-{key}", daemon=True)
        entry.thread.start()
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
            if not isinstance(exc, MocppError):
                traceback.print_exc()
            with self.lock:
                entry.status = "failed"
                entry.error = _one_line(exc)
                entry.live, entry.live_uids = (), ()
                self._remap_selection(entry)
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
            obj, nd = _objectives(entry.plans())
            entry.front = obj[nd] if len(obj) else entry.front
            entry.population = obj
            if not result.cancelled:
                entry.fraction = 1.0
            entry.live, entry.live_uids = (), ()
            self._remap_selection(entry)
            self.version += 1
        self._notify("runs")

    def _on_progress(self, entry: RunEntry, progress: Progress) -> None:
        live = tuple(getattr(progress, "plans", ()) or ())
        uids = tuple(plan_uid(r.waypoints) for r in live)
        with self.lock:
            entry.generation = int(progress.generation)
            entry.evaluations = int(progress.evaluations)
            entry.hypervolume = float(progress.hypervolume)
            entry.elapsed_s = float(progress.elapsed_s)
            entry.front = np.asarray(progress.front, float).reshape(-1, 2).copy()
            entry.population = np.asarray(progress.population, float).reshape(-1, 2).copy()
            entry.live, entry.live_uids = live, uids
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

    def stop_run(self, key: str) -> bool:
        """Ask one running run to stop (it keeps what it found); False if it is not running."""
        with self.lock:
            entry = self.runs.get(key)
            if entry is None or not entry.active or entry.termination is None:
                return False
            entry.termination.cancel.set()
            return True

    def stop_runs(self) -> int:
        """Ask every running run to stop (shutdown); returns how many."""
        with self.lock:
            keys = [e.key for e in self.runs.values() if e.active]
        return sum(self.stop_run(k) for k in keys)

    def running(self) -> list[RunEntry]:
        with self.lock:
            return [e for e in self.runs.values() if e.active]

    def latest_run(self) -> RunEntry | None:
        with self.lock:
            return next(reversed(self.runs.values()), None) if self.runs else None

    def shown_run(self) -> RunEntry | None:
        """The run the Run tab shows and Stop acts on: the selected run if it is running, else the
        most recently started running run, else the latest run."""
        with self.lock:
            sel = self.selection
            chosen = self.runs.get(sel.run_key) if sel else None
            if chosen is not None and chosen.active:
                return chosen
            running = [e for e in self.runs.values() if e.active]
            return running[-1] if running else self.latest_run()

    def refresh_from_session(self, entry: RunEntry) -> None:
        """Reload a running run's plans from its session file (the runner keeps it updated).

        The file is validated on load; a bad or missing one leaves the entry as it was."""
        try:
            run = self.sessions.load(entry.key)
        except MocppError:
            return
        with self.lock:
            if entry.active:
                entry.run = run

    # -- sessions ------------------------------------------------------------------------------------
    def reopen(self, session_id: str) -> RunEntry:
        """Load a session's run file (validated: one-line MocppError) as a run; reuses a known entry."""
        with self.lock:
            if session_id in self.runs:
                return self.runs[session_id]
        run = self.sessions.load(session_id)
        plans = list(run["plans"])
        obj, nd = _objectives(plans)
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

    def comparable(self) -> list[RunEntry]:
        """Runs on the structure shown now (the chart overlays these)."""
        with self.lock:
            key = self.structure.geometry_key if self.structure else None
            return [e for e in self.runs.values() if e.structure_key == key]

    # -- selection -------------------------------------------------------------------------------------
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
                i = _nearest(obj, target)
                return self._install(entry, entry.live_uids[i], self._live_plan(entry, i), live=True)
        self.refresh_from_session(entry)
        with self.lock:
            plans = entry.plans()
            if not plans:
                raise MocppError("this run has not written any plans yet; try again after its next update")
            obj, _ = _objectives(plans)
            best = plans[_nearest(obj, target)]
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

    # -- refinement ------------------------------------------------------------------------------------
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
                problem, _start_points(problem, job.source), job.max_seconds, on_step, cancel=job.cancel
            )
            record = PlanRecord(res.waypoints, None, res.coverage_score, res.energy, res.collisions)
            with self.lock:
                plans = entry.plans()
                new_id = max((int(p["id"]) for p in plans), default=-1) + 1
                plan = plan_to_dict(problem, record, new_id, True)
                plan["refined_from"] = job.source["id"] if job.source.get("id") is not None else job.uid
                plan["refine"] = res.to_dict()
                run = dict(entry.run or {})
                run["plans"] = _mark_front([*plans, plan])
                entry.run = run
                obj, nd = _objectives(run["plans"])
                entry.front, entry.population = obj[nd], obj
                entry.hypervolume = _run_hypervolume(run, entry.hypervolume)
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
                job.status, job.error = "failed", _one_line(exc)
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

    # -- export ----------------------------------------------------------------------------------------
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

    # -- comparison ------------------------------------------------------------------------------------
    def comparison_rows(self) -> tuple[list[dict[str, Any]], tuple[float, float]]:
        """Hypervolume (one common reference point), evaluations, runtime of each comparable run."""
        import moocore

        runs = self.comparable()
        refs = []
        for e in runs:
            ref = (e.run or {}).get("reference_point")
            if isinstance(ref, list | tuple) and len(ref) == 2 and np.isfinite(np.asarray(ref, float)).all():
                refs.append(tuple(float(v) for v in ref))
        ref = np.max(np.array(refs or [DEFAULT_REFERENCE], float), axis=0)
        rows = []
        with self.lock:
            current = self.settings.to_dict()
            for e in runs:
                try:
                    front = np.asarray(e.front, float).reshape(-1, 2)
                    front = front[np.isfinite(front).all(axis=1)]
                    inside = front[(front < ref).all(axis=1)] if len(front) else front
                    hv = float(moocore.hypervolume(inside, ref=ref)) if len(inside) else 0.0
                except (TypeError, ValueError) as exc:  # one bad entry never hides the others
                    e.error = e.error or f"cannot compare: {_one_line(exc)}"
                    continue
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
                        "front_points": front.tolist(),
                        "best_coverage": float(front[:, 0].min()) if len(front) else None,
                        "params": dict(e.params),
                        "seed": e.seed,
                        # model settings of this run that differ from the ones shown now
                        "settings_differ": sorted(
                            k for k, v in e.settings.items() if k in current and current[k] != v
                        ),
                    }
                )
        return rows, tuple(float(x) for x in ref)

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


def _objectives(plans: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) objectives and the non-dominated mask of validated plans."""
    obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float).reshape(-1, 2)
    nd = np.array([bool(p.get("nondominated")) for p in plans], bool)
    return obj, nd


def _start_points(problem: InspectionProblem, plan: dict[str, Any]) -> np.ndarray:
    """A plan's positions: its grid points when its IDs are this grid's (the run file rounds
    positions to 0.1 mm, which would make every edge new to the memo), else the recorded ones."""
    pts = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 3)
    ids = plan.get("waypoint_ids")
    if ids is not None and len(ids) == len(pts) and all(0 <= int(i) < problem.grid.count for i in ids):
        grid_pts = problem.grid.points[np.asarray(ids, dtype=np.int64)]
        if np.allclose(grid_pts, pts, atol=1e-3):
            return grid_pts
    return pts


def _mark_front(plans: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Copies of the plans with `nondominated` recomputed (minimising coverage score and energy)."""
    obj = np.array([[p["coverage_score"], p["energy"]] for p in plans], float).reshape(-1, 2)
    le = (obj[:, None, :] <= obj[None, :, :]).all(axis=2)
    lt = (obj[:, None, :] < obj[None, :, :]).any(axis=2)
    dominated = (le & lt).any(axis=0)
    return [{**p, "nondominated": bool(not d)} for p, d in zip(plans, dominated)]


def _run_hypervolume(run: dict[str, Any], fallback: float) -> float:
    """The run's hypervolume at its own reference point (after a plan was added)."""
    import moocore

    ref = run.get("reference_point")
    if not (isinstance(ref, list) and len(ref) == 2):
        return fallback
    ref_a = np.asarray(ref, float)
    obj, nd = _objectives(run["plans"])
    front = obj[nd]
    inside = front[(front < ref_a).all(axis=1)]
    return float(moocore.hypervolume(inside, ref=ref_a)) if len(inside) else 0.0


def _nearest(obj: np.ndarray, target: np.ndarray) -> int:
    scale = np.maximum(np.ptp(obj, axis=0), 1e-9)
    return int(np.argmin(np.linalg.norm((obj - target) / scale, axis=1)))


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
