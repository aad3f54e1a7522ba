"""`mocpp plan`: a headless planner run; writes a run file and prints a one-line summary.

Every registered planner is offered, and every parameter any planner declares becomes an option.
`--generations`/`--evaluations` also set the run's Termination. Ctrl-C, SIGTERM and SIGHUP set the
cancel event: the planner stops after the generation in progress, the run file is still written
(with "cancelled": true) and the exit code is 128 + signum (SIGINT 130, SIGTERM 143, SIGHUP 129); a
second signal interrupts for real. The output is checked and locked before the run starts
(cli.main / common.prepare_outputs); if the final write still fails the run is kept in
`<out>.partial`, the session folder or the temp folder, and the error says where.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from mocpp_app.commands.common import (
    CancelOnSignal,
    add_planner_params,
    add_settings_options,
    add_structure_option,
    finite_float,
    int_at_least,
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
    p.add_argument(
        "--seed", type=int_at_least(0), default=0, help="random seed (same seed, same result; default 0)"
    )
    p.add_argument("--out", default="run.json", help="run file to write (default run.json)")
    p.add_argument("--sessions", metavar="DIR", help="also keep DIR/<id>/run.json updated during the run")
    p.add_argument(
        "--max-seconds",
        type=finite_float(0.0, low_open=True),
        default=None,
        help="stop after this much wall time",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="sampling planner: run the starts as tasks on this Dask scheduler (e.g. tcp://host:8786)",
    )
    add_settings_options(p)
    add_planner_params(p, planners)
    p.set_defaults(func=run, use_proxy=True)  # plans on a proxy above the triangle budget


def _int_option(args, name: str) -> int | None:
    value = getattr(args, f"param_{name}", None)
    if value is None:
        return None
    try:
        n = int(str(value).strip())
    except ValueError:
        raise MocppError(f"--{name} must be an integer, got {value!r}") from None
    if n < 0:
        raise MocppError(f"--{name} must be at least 0, got {n}")
    return n


def run(args) -> int:
    """Run the planner; SIGINT, SIGTERM or SIGHUP finish the generation, write the run file and
    exit 128 + signum (130, 143, 129); the run file is written (or kept elsewhere) in every case."""
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.coverage.about import engine_summary, warn_slow_engine_once
    from mocpp_app.planners import get_planner, load_planners
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.runner import execute
    from mocpp_app.runs import SessionStore, show_path, write_json_with_fallback

    cls = get_planner(args.planner)
    if args.dask is not None and cls.name != "sampling":
        raise MocppError(
            "--dask runs the sampling planner's starts; for other planners use mocpp experiment --dask"
        )
    params = planner_params_from_args(args, cls)
    declared = {p.name for p in cls.params} | {"generations", "evaluations"}  # the last two: Termination
    unused = sorted(k[6:] for k, v in vars(args).items() if k.startswith("param_") and v is not None)
    others = {p.name: p for other in load_planners().values() for p in other.params}
    for name in (n for n in unused if n not in declared):
        others[name].parse(getattr(args, f"param_{name}"))  # a bad value is refused even if unused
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
    say = [lambda message: note(args, message)]

    def on_signal(signum: int) -> None:
        termination.cancel.set()
        name = signal.Signals(signum).name
        say[0](f"{name}: finishing the current generation and writing the run file (again to stop now)")

    # Signals are caught from the start: one during the grid build ends the run as soon as it starts.
    with CancelOnSignal(on_signal) as interrupted, problem_from_args(args) as problem:
        with PlanProgressBar(f"{args.planner} {problem.structure.name}", args.quiet) as bar:
            say[0] = bar.write
            bar.write(engine_summary(args.engine, problem.visibility.workers))
            warn_slow_engine_once(args.engine)  # shown even with --quiet: it explains a slow run
            bar.write(f"grid: {problem.grid.count} candidate waypoints; computing the circling sweeps")
            termination.started = time.monotonic()

            def warn(message: str) -> None:  # shown even with --quiet: something was not kept
                if args.quiet:
                    print(f"mocpp: warning: {message}", file=sys.stderr)
                else:
                    bar.write(f"mocpp: warning: {message}")

            from mocpp_app.planners.sampling_dask import use_dask

            with use_dask(args.dask):
                result, run_doc = execute(
                    problem, args.planner, params, args.seed, termination, bar, session, warn=warn
                )
        also = [session[0].root / session[1]] if session else []
        written, error = write_json_with_fallback(out, run_doc, also)
    where = f" session {session[1]}" if session else ""
    if error:
        print(
            f"mocpp: error: {error}; the run is kept in {show_path(written)}",
            file=sys.stderr,
        )
        return 2
    nd = int(sum(p["nondominated"] for p in run_doc["plans"]))
    state = " (cancelled)" if result.cancelled else ""
    sys.stdout.write(
        f"{args.planner} on {run_doc['structure']['name']}{state}: "
        f"{len(run_doc['plans'])} plans, {nd} on the front, "
        f"{result.evaluations} evaluations, hypervolume {run_doc['hypervolume']:.4f} "
        f"(ref {run_doc['reference_point'][0]:.2f}, {run_doc['reference_point'][1]:.2f}), "
        f"{result.runtime_s:.1f} s -> {out}{where}\n"
    )
    sys.stdout.flush()
    stopped_by = result.extra.get("stopped_by")
    if stopped_by:  # the run file holds the front found before the failure
        print(
            f"mocpp: error: the run ended early ({stopped_by}); {out} keeps the front found so far",
            file=sys.stderr,
        )
        return 2
    return interrupted.exit_code if interrupted.fired else 0  # the run file is written either way
