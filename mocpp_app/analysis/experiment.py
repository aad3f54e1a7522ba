"""Experiments: many independent runs of several treatments, resumable, locally or on a Dask cluster.

A *treatment* is a planner with fixed parameters (``nsga2-seeded`` = NSGA-II with seeding,
``moead[neighbourhood=20]`` = MOEA/D with that neighbourhood). A *run* is (treatment, run index); run i
of every treatment uses seed ``base_seed + i`` (distinct per run, common across treatments), and its
run file goes to ``DIR/runs/<treatment>/<i>.json``, written atomically by the coordinating process.
A run whose file is present and complete is skipped, so an interrupted experiment resumes where it
stopped. ``DIR/experiment.json`` fixes the structure, settings, treatments and the reference point
shared by every treatment, so hypervolumes are comparable.

Runs execute in a local process pool (each process builds its own InspectionProblem from the structure
name and settings and keeps it for its next runs, so edge visibility is computed once per process)
or on an existing ``dask.distributed`` cluster through ``client.submit`` of the top-level `run_job`.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import importlib
import itertools
import json
import multiprocessing
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocpp_app.errors import MocppError
from mocpp_app.runs import now_iso, read_json, read_run_file, write_json_atomic

EXPERIMENT_FORMAT = "mocpp-experiment/1"
EXPERIMENT_FILE = "experiment.json"
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+(\[[^\[\]/\\]*\])?$")


# -- treatments --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Treatment:
    """A named planner configuration; every run of it uses exactly these parameters."""

    name: str
    planner: str
    params: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "planner": self.planner, "params": _jsonable(self.params)}


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return ":".join(_fmt(v) for v in value)
    return str(value)


def split_list(text: str) -> list[str]:
    """Split on commas that are not inside [...], so ``moead[a=1,b=2],nsga2`` is two items."""
    items, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            items.append(cur.strip())
            cur = ""
        else:
            cur += ch
    items.append(cur.strip())
    return [i for i in items if i]


def parse_treatment(spec: str, overrides: dict[str, Any] | None = None) -> Treatment:
    """``planner[-seeded|-unseeded][k=v,...]`` -> Treatment, parameters validated by the planner.

    For a planner that declares ``seeded``, the bare name means unseeded (``nsga2`` vs
    ``nsga2-seeded``); a planner with several random ``starts`` (sampling) gets one per run unless
    told otherwise, so the runs of a treatment are its distinct starts. `overrides` (from the
    command line) apply to every planner declaring them; the name's own settings win over them.
    """
    from mocpp_app.planners import get_planner, load_planners

    spec = spec.strip()
    if not _NAME.match(spec):
        raise MocppError(f"bad treatment {spec!r}: use planner[-seeded][param=value,...]")
    base, _, inner = spec.partition("[")
    inner = inner.rstrip("]")
    planners = load_planners()
    seeded: bool | None = None
    planner = base
    if base not in planners:
        for suffix, flag in (("-seeded", True), ("-unseeded", False)):
            if base.endswith(suffix) and base[: -len(suffix)] in planners:
                planner, seeded = base[: -len(suffix)], flag
    cls = get_planner(planner)
    declared = {p.name for p in cls.params}
    given = {k: v for k, v in (overrides or {}).items() if k in declared}
    if "seeded" in declared:
        given["seeded"] = bool(seeded)
    elif seeded is not None:
        raise MocppError(f"planner {planner} has no seeded parameter; drop the -seeded suffix")
    own: dict[str, str] = {}
    for item in split_list(inner) if inner else []:
        key, eq, value = item.partition("=")
        if not eq:
            raise MocppError(f"bad treatment {spec!r}: expected param=value inside [...], got {item!r}")
        own[key.strip()] = value.strip()
    given.update(own)
    if "starts" in declared and "starts" not in given:
        given["starts"] = 1  # one random start per run (drawn from the run's seed): runs differ by start
    params = cls.resolve_params(given)
    name = base if not own else f"{base}[{','.join(f'{k}={_fmt(params[k])}' for k in own)}]"
    return Treatment(name, planner, params)


def parse_sweep(text: str) -> tuple[str, str, list[str]]:
    """``planner.param=v1,v2`` -> (planner, param, [v1, v2])."""
    key, eq, values = text.partition("=")
    planner, dot, param = key.strip().partition(".")
    vals = [v.strip() for v in values.split(",") if v.strip()]
    if not eq or not dot or not planner or not param or not vals:
        raise MocppError(f"bad --set {text!r}: use planner.param=value1,value2,...")
    return planner, param, vals


def expand_sweeps(treatments: Sequence[Treatment], sweeps: Sequence[str]) -> list[Treatment]:
    """Each sweep multiplies the treatments of its planner: moead -> moead[neighbourhood=10], ..."""
    from mocpp_app.planners import get_planner

    out = list(treatments)
    for text in sweeps:
        planner, param, values = parse_sweep(text)
        cls = get_planner(planner)
        known = {p.name: p for p in cls.params}
        if param not in known:
            raise MocppError(f"{planner} has no parameter {param!r}; it has {', '.join(known) or 'none'}")
        parsed = [known[param].parse(v) for v in values]
        if not any(t.planner == planner for t in out):
            raise MocppError(f"--set {text!r}: no treatment uses planner {planner}")
        nxt = []
        for t in out:
            if t.planner != planner:
                nxt.append(t)
                continue
            base, _, inner = t.name.partition("[")
            inner = inner.rstrip("]")
            for v in parsed:
                params = cls.resolve_params({**t.params, param: v})
                tag = ",".join([*([inner] if inner else []), f"{param}={_fmt(v)}"])
                nxt.append(Treatment(f"{base}[{tag}]", planner, params))
        out = nxt
    names = [t.name for t in out]
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise MocppError(f"treatment(s) given twice: {', '.join(sorted(dupes))}")
    return out


def termination_spec(planner: str, params: dict[str, Any]) -> dict[str, Any]:
    """The limits a run of this planner stops at, from its parameters (generations / evaluations)."""
    spec: dict[str, Any] = {}
    try:
        from mocpp_app.planners import runner

        fn = getattr(runner, "termination_for", None)
    except ImportError:
        fn = None
    if fn is not None:
        term = fn(planner, params)
        return {
            "max_generations": term.max_generations,
            "max_evaluations": term.max_evaluations,
            "max_seconds": term.max_seconds,
        }
    if params.get("generations"):
        spec["max_generations"] = int(params["generations"])
    if params.get("evaluations"):
        spec["max_evaluations"] = int(params["evaluations"])
    return spec


# -- runs ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """Everything a worker needs for one run; plain data so it pickles to any process or cluster node."""

    structure: str
    settings: dict[str, Any]
    engine: str
    workers: int
    treatment: str
    planner: str
    params: dict[str, Any]
    seed: int
    index: int
    termination: dict[str, Any] = field(default_factory=dict)
    planner_module: str | None = None  # imported first in the worker (planners defined outside mocpp)
    reading: dict[str, str] = field(default_factory=dict)  # how the mesh file is read: units, up axis
    decimate: int | None = None  # plan on a proxy of this many triangles (geometry/proxy.py); None: full


_PROBLEMS: dict[tuple, Any] = {}
_PROBLEMS_LOCK = threading.Lock()


def _problem_for(job: Job):
    """This process's (and thread's) InspectionProblem for the job's structure and settings, kept
    for the next runs so edge visibility is computed once per process, not once per run."""
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.settings import ModelSettings

    key = _problem_key(job)
    with _PROBLEMS_LOCK:
        problem = _PROBLEMS.get(key)
        if problem is None:
            while len(_PROBLEMS) >= 2:
                _PROBLEMS.pop(next(iter(_PROBLEMS))).close()
            settings = ModelSettings.from_dict(job.settings)
            structure = load_structure(job.structure, **job.reading)
            proxy = None
            if job.decimate is not None:  # the search sees the proxy; the run file gets full-mesh scores
                from mocpp_app.geometry.proxy import decimate

                proxy = decimate(structure, job.decimate)
            problem = InspectionProblem(
                structure, settings, engine=job.engine, workers=job.workers, proxy=proxy
            )
            _PROBLEMS[key] = problem
    return problem


def adopt_problem(job: Job, problem) -> None:
    """Let in-process runs reuse a problem the caller already built (same structure and settings)."""
    with _PROBLEMS_LOCK:
        _PROBLEMS[_problem_key(job)] = problem


def _problem_key(job: Job) -> tuple:
    """What makes two jobs' problems the same, per thread (so each thread has its own)."""
    key = (job.structure, json.dumps(job.settings, sort_keys=True), job.engine, job.workers)
    return key + (json.dumps(job.reading, sort_keys=True), job.decimate, threading.get_ident())


def run_job(job: Job, callback=None) -> dict[str, Any]:
    """Execute one run and return its run file (top-level so process pools and Dask can call it).

    `callback` gets the planner's per-generation Progress (in-process runs only)."""
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.runner import execute

    _planner_class(job)  # registers a planner defined outside mocpp
    problem = _problem_for(job)
    termination = Termination(**job.termination)
    _, run = execute(problem, job.planner, dict(job.params), job.seed, termination, callback)
    run["experiment"] = {"treatment": job.treatment, "index": job.index}
    return run


def _planner_class(job: Job):
    """The job's planner class (a planner defined outside mocpp is imported first)."""
    from mocpp_app.planners import get_planner

    if job.planner_module:
        importlib.import_module(job.planner_module)
    return get_planner(job.planner)


def run_path(out: Path, treatment: str, index: int) -> Path:
    return Path(out) / "runs" / treatment / f"{index}.json"


def run_is_complete(path: Path, job: Job) -> bool:
    """A finished run of this very job: readable, not cancelled, same planner, params and seed. The
    params compared are those the run uses (`Planner.run_params`: with operators=published the preset
    overrides the treatment's refine and mutation), as its file records them."""
    if not path.is_file():
        return False
    try:
        run = read_run_file(path)  # a corrupt or hand-edited file is run again
    except MocppError:
        return False
    planner = run["planner"]
    written = planner.get("params") or {}
    wanted = _jsonable(_planner_class(job).run_params(job.params))
    return (
        not run.get("cancelled", False)
        and planner.get("name") == job.planner
        and planner.get("seed") == job.seed
        and all(written.get(k) == v for k, v in wanted.items())  # a planner may record more
        and (run.get("experiment") or {}).get("treatment") == job.treatment
    )


# -- the experiment ------------------------------------------------------------------------------------
@dataclass
class Experiment:
    """The plan of an experiment: what runs, where, with which reference point."""

    out: Path
    structure: str
    settings: dict[str, Any]
    treatments: list[Treatment]
    runs: int
    base_seed: int = 0
    engine: str = "auto"
    reference_point: tuple[float, float] | None = None
    structure_info: dict[str, Any] | None = None
    decimate: int | None = None  # every run plans on a proxy of this many triangles (None: the full mesh)

    def jobs(self, workers: int = 1) -> list[Job]:
        """All runs, index-major so an interrupted experiment has balanced treatments."""
        from mocpp_app.geometry.structure import recorded_reading
        from mocpp_app.planners import get_planner

        reading = recorded_reading(self.structure_info)
        out = []
        for index, t in itertools.product(range(self.runs), self.treatments):
            module = get_planner(t.planner).__module__
            out.append(
                Job(
                    structure=self.structure,
                    settings=self.settings,
                    engine=self.engine,
                    workers=workers,
                    treatment=t.name,
                    planner=t.planner,
                    params=dict(t.params),
                    seed=self.base_seed + index,
                    index=index,
                    termination=termination_spec(t.planner, t.params),
                    planner_module=None if module.startswith("mocpp_app.") else module,
                    reading=reading,
                    decimate=self.decimate,
                )
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": EXPERIMENT_FORMAT,
            "created": now_iso(),
            "structure": self.structure_info or {"name": self.structure},
            "structure_arg": self.structure,
            "settings": self.settings,
            "engine": self.engine,
            "reference_point": None if self.reference_point is None else list(self.reference_point),
            "runs": self.runs,
            "base_seed": self.base_seed,
            "treatments": [t.to_dict() for t in self.treatments],
            "decimate": self.decimate,
        }


def prepare(exp: Experiment) -> Experiment:
    """Create or reopen DIR/experiment.json: same structure and settings; a treatment already there
    must keep its parameters; new treatments or more runs extend the experiment."""
    path = Path(exp.out) / EXPERIMENT_FILE
    if path.is_file():
        old = read_json(path, "experiment file")
        if old.get("format") != EXPERIMENT_FORMAT:
            raise MocppError(f"{path}: not a mocpp experiment file")
        old_sha = (old.get("structure") or {}).get("sha256")
        new_sha = (exp.structure_info or {}).get("sha256")
        if old_sha and new_sha and old_sha != new_sha:
            raise MocppError(f"{exp.out} holds an experiment on another structure; use a new --out")
        from mocpp_app.geometry.structure import recorded_reading

        was, now = recorded_reading(old.get("structure")), recorded_reading(exp.structure_info)
        if old_sha and new_sha and was != now:
            raise MocppError(
                f"{exp.out} holds an experiment on this mesh read with --units {was['units']} --up-axis"
                f" {was['up_axis']}; give the same, or use a new --out"
            )
        if old.get("decimate") != exp.decimate:
            was = old.get("decimate")
            how = f"--decimate {was}" if was else "--no-decimate (on the full mesh)"
            raise MocppError(
                f"{exp.out} holds an experiment planned with {how}; give the same, or use a new --out"
            )
        if _settings_core(old.get("settings") or {}) != _settings_core(exp.settings):
            raise MocppError(f"{exp.out} holds an experiment with other model settings; use a new --out")
        known = {t["name"]: t for t in old.get("treatments", [])}
        for t in exp.treatments:
            if t.name in known and (
                known[t.name]["planner"] != t.planner or known[t.name]["params"] != _jsonable(t.params)
            ):
                raise MocppError(
                    f"treatment {t.name} in {exp.out} was run with other parameters; use a new --out"
                )
        if old.get("reference_point"):
            exp.reference_point = tuple(old["reference_point"])
        mine = {t.name for t in exp.treatments}
        keep = [Treatment(t["name"], t["planner"], t["params"]) for t in old["treatments"]]
        exp_all = [t for t in keep if t.name not in mine] + list(exp.treatments)
        record = dataclasses.replace(exp, treatments=exp_all, runs=max(exp.runs, int(old.get("runs", 0))))
        data = record.to_dict()
        data["created"] = old.get("created", data["created"])
    else:
        data = exp.to_dict()
    data["updated"] = now_iso()
    write_json_atomic(path, data)
    return exp


def _settings_core(settings: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in settings.items() if k != "cameras"}


@dataclass
class RunOutcome:
    """What the progress callback hears after each run."""

    job: Job
    path: Path
    skipped: bool
    error: str | None = None
    runtime_s: float | None = None


ProgressFn = Callable[[int, int, RunOutcome], None]


def pending_jobs(exp: Experiment, workers: int = 1) -> tuple[list[Job], list[Job]]:
    """(to run, already complete) jobs of the experiment."""
    todo, done = [], []
    for job in exp.jobs(workers):
        (done if run_is_complete(run_path(exp.out, job.treatment, job.index), job) else todo).append(job)
    return todo, done


def run_experiment(
    exp: Experiment,
    processes: int = 1,
    dask_address: str | None = None,
    inner_workers: int | None = None,
    progress: ProgressFn | None = None,
    problem=None,
    run_progress: Callable[[Job], Any] | None = None,
) -> list[RunOutcome]:
    """Run every missing run of `exp`; returns one outcome per run (skipped ones included).

    processes == 1 runs in this process (coverage with `inner_workers` processes; `problem`, if
    given, is reused); more use a spawn process pool of that size with one coverage worker per run;
    `dask_address` sends the runs to that cluster instead. Files are written here, as runs finish.
    `run_progress(job)` may return a per-generation callback for in-process runs (a progress bar).
    """
    parallel = dask_address is not None or processes > 1
    workers = 1 if parallel else max(1, inner_workers or 1)
    todo, done = pending_jobs(exp, workers)
    total = len(todo) + len(done)
    outcomes: list[RunOutcome] = []

    def record(outcome: RunOutcome) -> None:
        outcomes.append(outcome)
        if progress is not None:
            progress(len(outcomes), total, outcome)

    for job in done:
        record(RunOutcome(job, run_path(exp.out, job.treatment, job.index), skipped=True))

    def finish(job: Job, run: dict[str, Any] | None, error: str | None) -> None:
        path = run_path(exp.out, job.treatment, job.index)
        if run is not None:
            write_json_atomic(path, run)
        record(RunOutcome(job, path, False, error, None if run is None else run.get("runtime_s")))

    if not todo:
        return outcomes
    if dask_address is not None:
        _run_dask(todo, dask_address, finish)
    elif processes > 1:
        _run_pool(todo, processes, finish)
    else:
        if problem is not None:
            adopt_problem(todo[0], problem)
        for job in todo:
            try:
                run = run_job(job, run_progress(job) if run_progress else None)
            except MocppError as exc:
                finish(job, None, str(exc))
            else:
                finish(job, run, None)
    return outcomes


def _error_text(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, MocppError) else f"{type(exc).__name__}: {exc}"


def _run_pool(todo: list[Job], processes: int, finish) -> None:
    """Runs in a spawn process pool, at most `processes` handed to it at a time. On Ctrl-C / SIGTERM
    nothing more is started, and the runs in progress are waited for and written (a second signal
    abandons them), so no finished work is lost."""
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=processes, mp_context=ctx)
    queue = iter(todo)
    running: dict[cf.Future, Job] = {}

    def submit_next() -> None:
        job = next(queue, None)
        if job is not None:
            running[pool.submit(run_job, job)] = job

    def collect(fut: cf.Future) -> None:
        job = running.pop(fut)
        try:
            run = fut.result()
        except Exception as exc:  # a failed run is reported, the others go on
            finish(job, None, _error_text(exc))
        else:
            finish(job, run, None)

    try:
        for _ in range(processes):
            submit_next()
        while running:
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                collect(fut)
                submit_next()
    except KeyboardInterrupt:
        if running:
            print(
                f"mocpp: interrupted: finishing the {len(running)} run(s) in progress and writing them"
                " (interrupt again to abandon them)",
                file=sys.stderr,
            )
            for fut in cf.as_completed(list(running)):
                collect(fut)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(todo: list[Job], address: str, finish) -> None:
    from mocpp_app.planners.sampling_dask import connect

    client = connect(address)  # the one clear line when dask is missing or the scheduler is not there
    from dask.distributed import as_completed

    try:
        futures = {}
        for job in todo:
            key = f"mocpp-run-{job.treatment}-{job.index}-{time.monotonic_ns()}"
            futures[client.submit(run_job, job, key=key, pure=False)] = job
        for fut in as_completed(list(futures)):
            job = futures[fut]
            try:
                run = fut.result()
            except Exception as exc:
                finish(job, None, _error_text(exc))
            else:
                finish(job, run, None)
    finally:
        client.close()


# -- reading back ----------------------------------------------------------------------------------------
def load_runs(
    out: str | Path, warn: Callable[[str], Any] | None = None
) -> tuple[dict[str, Any], dict[str, list[tuple[Path, dict[str, Any]]]]]:
    """The experiment file and, per treatment (in its order), the complete, valid run files sorted by
    index; files that do not validate are left out and named once through `warn` (default stderr)."""
    out = Path(out)
    if not out.is_dir():
        raise MocppError(f"{out}: no such experiment folder")
    meta_path = out / EXPERIMENT_FILE
    meta = read_json(meta_path, "experiment file") if meta_path.is_file() else {}
    names = [t["name"] for t in meta.get("treatments", [])]
    runs_dir = out / "runs"
    if runs_dir.is_dir():
        names += sorted(p.name for p in runs_dir.iterdir() if p.is_dir() and p.name not in names)
    result: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    skipped: list[str] = []
    for name in names:
        files = sorted((runs_dir / name).glob("*.json"), key=lambda p: (_index(p), p.name))
        runs = []
        for p in files:
            try:
                run = read_run_file(p)
            except MocppError as exc:  # one bad file must not end (or silently skew) a report
                skipped.append(str(exc))
                continue
            if not run.get("cancelled", False):
                runs.append((p, run))
        if runs:
            result[name] = runs
    if skipped:
        (warn or _warn)(f"left out {len(skipped)} unreadable run file(s); first: {skipped[0]}")
    if not result:
        raise MocppError(f"{out}: no finished runs (expected runs/<treatment>/<index>.json)")
    return meta, result


def _warn(message: str) -> None:
    print(f"mocpp: warning: {message}", file=sys.stderr)


def _index(p: Path) -> int:
    try:
        return int(p.stem)
    except ValueError:
        return 1 << 30


def _jsonable(obj: Any) -> Any:
    """Parameters as they appear after a JSON round trip (tuples become lists)."""
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def describe_plan(treatments: Iterable[Treatment], runs: int) -> str:
    """One line saying what will run."""
    names = [t.name for t in treatments]
    return f"{len(names)} treatment(s) x {runs} run(s): {', '.join(names)}"
