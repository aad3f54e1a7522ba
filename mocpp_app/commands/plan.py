"""`mocpp plan`: a headless planner run; writes a run file and prints a one-line summary.

Every registered planner is offered, and every parameter any planner declares becomes an option.
`--generations`/`--evaluations` also set the run's Termination. Ctrl-C sets the cancel event: the
planner stops after the generation in progress and the run file is still written.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

from mocpp_app.commands.common import (
    add_planner_params,
    add_settings_options,
    add_structure_option,
    note,
    planner_params_from_args,
    problem_from_args,
)
from mocpp_app.errors import MocppError


def register(sub) -> None:
    from mocpp_app.planners import load_planners

    planners = load_planners()
    p = sub.add_parser("plan", help="run a planner headless and write a run file")
    add_structure_option(p)
    p.add_argument("--planner", required=True, choices=sorted(planners), help="which planner to run")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same result; default 0)")
    p.add_argument("--out", default="run.json", help="run file to write (default run.json)")
    p.add_argument("--sessions", metavar="DIR", help="also keep DIR/<id>/run.json updated during the run")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this much wall time")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_settings_options(p)
    add_planner_params(p, planners)
    p.set_defaults(func=run)


def _int_option(args, name: str) -> int | None:
    value = getattr(args, f"param_{name}", None)
    if value is None:
        return None
    try:
        n = int(value)
    except ValueError:
        raise MocppError(f"--{name} must be an integer, got {value!r}") from None
    if n < 0:
        raise MocppError(f"--{name} must be at least 0, got {n}")
    return n


class _CancelOnInterrupt:
    """While active, the first Ctrl-C sets the cancel event (a second one interrupts for real)."""

    def __init__(self, cancel: threading.Event, say) -> None:
        self.cancel, self.say, self._old = cancel, say, None
        self.fired = False

    def _handler(self, signum, frame) -> None:
        if self.cancel.is_set():
            raise KeyboardInterrupt
        self.cancel.set()
        self.fired = True
        self.say("interrupted: finishing the current generation and writing the run file")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def run(args) -> int:
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.planners import get_planner
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.runner import execute
    from mocpp_app.runs import SessionStore, write_json_atomic

    cls = get_planner(args.planner)
    params = planner_params_from_args(args, cls)
    declared = {p.name for p in cls.params} | {"generations", "evaluations"}  # the last two: Termination
    unused = sorted(k[6:] for k, v in vars(args).items() if k.startswith("param_") and v is not None)
    for name in (n for n in unused if n not in declared):
        note(args, f"--{name.replace('_', '-')} is not a {cls.name} parameter; ignored")
    termination = Termination(
        max_generations=_int_option(args, "generations"),
        max_evaluations=_int_option(args, "evaluations"),
        max_seconds=args.max_seconds,
    )
    session = None
    if args.sessions:
        store = SessionStore(args.sessions)
        session = (store, store.new_id(args.planner))
    out = Path(args.out)
    with problem_from_args(args) as problem:
        with PlanProgressBar(f"{args.planner} {problem.structure.name}", args.quiet) as bar:
            bar.write(f"grid: {problem.grid.count} candidate waypoints; computing the circling sweeps")
            with _CancelOnInterrupt(termination.cancel, bar.write) as interrupted:
                termination.started = time.monotonic()
                result, run_doc = execute(problem, args.planner, params, args.seed, termination, bar, session)
        write_json_atomic(out, run_doc)
    nd = int(sum(p["nondominated"] for p in run_doc["plans"]))
    where = f" session {session[1]}" if session else ""
    state = " (cancelled)" if result.cancelled else ""
    sys.stdout.write(
        f"{args.planner} on {run_doc['structure']['name']}{state}: "
        f"{len(run_doc['plans'])} plans, {nd} on the front, "
        f"{result.evaluations} evaluations, hypervolume {run_doc['hypervolume']:.4f} "
        f"(ref {run_doc['reference_point'][0]:.2f}, {run_doc['reference_point'][1]:.2f}), "
        f"{result.runtime_s:.1f} s -> {out}{where}\n"
    )
    return 130 if interrupted.fired else 0  # the run file is written either way
