"""The run registry: the runs the workbench knows (RunEntry), starting and stopping them, their progress.

Each run works in its own thread on its own problem (engines may be bound to the thread that made
them); what it reports lands in its RunEntry under the state's lock, and listeners hear "progress".
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocpp_app.app.fronts import plan_objectives
from mocpp_app.app.words import one_line
from mocpp_app.errors import MocppError
from mocpp_app.planners import get_planner, load_planners
from mocpp_app.planners.base import Progress, Termination
from mocpp_app.problem import InspectionProblem

PALETTE = (
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e",
    "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#393b79",
)  # fmt: skip


def execute_run(problem, planner_name, params, seed, termination, callback=None, session=None):
    """The runner's contract: a run (with its session file kept up to date) and its run file."""
    from mocpp_app.planners.runner import execute

    return execute(problem, planner_name, params, seed, termination, callback=callback, session=session)


def plan_uid(waypoints: Any) -> str:
    """A plan's identity within a run: a hash of its waypoints rounded to 0.1 mm (so a run file of
    any version, full precision or rounded, names the same plan).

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
    restarts: list[str] = field(default_factory=list)  # why the coverage workers were restarted
    proxy: str = ""  # the planning proxy, said in words ("" = planned on the full mesh)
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


class RunRegistry:
    """WorkbenchState's runs: start, stop, follow their progress, pick the one shown.

    Part of WorkbenchState (uses its lock, runs, sessions, structure, problem, settings, version,
    _notify, sibling_problem and the selection's _remap_selection)."""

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
            proxy, _note = self.proxy_for(entry.problem.structure)
            if proxy is not None:
                with self.lock:
                    entry.proxy = (
                        f"planned on a proxy of {proxy.triangles} of {entry.problem.structure.triangles} "
                        "triangles; the front is re-scored on the full mesh at the end"
                    )
                    self.version += 1
            problem = self.sibling_problem(entry.problem, proxy=proxy)
            self._watch_restarts(entry, problem)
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
                entry.error = one_line(exc)
                entry.live, entry.live_uids = (), ()
                self._remap_selection(entry)
                entry.status = "failed"  # last: who sees the run ended sees its selection remapped
                self.version += 1
            self._notify("runs")
            return
        finally:
            if problem is not None:
                with contextlib.suppress(Exception):
                    problem.close()
        with self.lock:
            entry.run = run
            entry.evaluations = int(run.get("evaluations") or entry.evaluations)
            entry.elapsed_s = float(run.get("runtime_s") or entry.elapsed_s)
            if run.get("hypervolume") is not None:
                entry.hypervolume = float(run["hypervolume"])
            obj, nd = plan_objectives(entry.plans())
            entry.front = obj[nd] if len(obj) else entry.front
            entry.population = obj
            if not result.cancelled:
                entry.fraction = 1.0
            entry.live, entry.live_uids = (), ()
            self._remap_selection(entry)
            # Last: a thread that polls `active` without the lock and sees the run ended must also
            # see its selection remapped (CI caught a live selection read in between).
            entry.status = "cancelled" if result.cancelled else "finished"
            self.version += 1
        self._notify("runs")

    def _watch_restarts(self, entry: RunEntry, problem: InspectionProblem) -> None:
        """Keep every coverage-worker restart of this run's problem (and of its full-mesh problem)
        in the entry, for the run's status line; the service still says it on stderr too."""
        services = [problem.visibility]
        if problem.proxy is not None:
            services.append(problem.full().visibility)
        for service in services:
            said = service.on_restart

            def on_restart(message: str, said=said) -> None:
                with self.lock:
                    entry.restarts.append(message)
                    self.version += 1
                said(message)

            service.on_restart = on_restart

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

    def comparable(self) -> list[RunEntry]:
        """Runs on the structure shown now (the chart overlays these)."""
        with self.lock:
            key = self.structure.geometry_key if self.structure else None
            return [e for e in self.runs.values() if e.structure_key == key]
