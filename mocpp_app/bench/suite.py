"""`mocpp bench suite`: every benchmark docs/benchmarks.md holds, in one command.

Each benchmark runs in its own process (so peak memory and GL state are its own) with `--record`
passed on, so `mocpp bench suite --record` regenerates docs/benchmarks.md on the current commit.
The default set takes minutes; `--full` adds the planner runs (an hour or more on two cores).
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time

QUICK = [
    ["coverage", "--structure", "sphere"],
    ["coverage", "--structure", "ssiv"],
    ["coverage", "--structure", "manifold"],
    ["coverage", "--structure", "ssiv", "--main", "raster:readback"],
    ["coverage", "--structure", "assets/statue.ply"],
    ["grid"],
]
FULL = [
    ["plan", "--structure", "sphere", "--beside-published", "--repeats", "3"],  # issue 17: the time ratio
    ["plan", "--structure", "ssiv"],
    ["plan", "--structure", "manifold"],
    ["sampling", "--structure", "sphere"],
    ["sampling", "--structure", "ssiv", "--f-max", "0.78"],
    ["sampling", "--structure", "manifold", "--f-max", "0.84"],
    ["dense"],  # issue 19: a full NSGA-II run on a 2M-triangle scan's proxy, re-scored on the full mesh
    ["dense", "--triangles", "5000000", "--no-run"],  # and the 5M-triangle memory check
]


def register(bsub) -> None:
    p = bsub.add_parser("suite", help="every benchmark of docs/benchmarks.md, one process each")
    p.add_argument("--full", action="store_true", help="also the planner runs (an hour or more)")
    p.add_argument("--only", metavar="NAME", help="only the benchmarks whose command line contains NAME")
    p.add_argument(
        "--extra",
        default="",
        metavar="ARGS",
        help='options added to every benchmark, e.g. --extra="--resolution 64" for a quick smoke run',
    )
    p.add_argument("--list", action="store_true", help="print the command lines and run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run)


def commands(full: bool = False, only: str | None = None, extra: str = "") -> list[list[str]]:
    """The benchmark command lines (after `mocpp bench`) the suite runs."""
    chosen = QUICK + (FULL if full else [])
    return [c + shlex.split(extra) for c in chosen if only is None or only in " ".join(c)]


def run(args) -> int:
    from mocpp_app.bench._record import PROJECT
    from mocpp_app.errors import MocppError

    todo = commands(args.full, args.only, args.extra)
    if not todo:
        raise MocppError(f"no benchmark matches --only {args.only!r}")
    failed = 0
    for cmd in todo:
        line = "mocpp bench " + " ".join(cmd)
        if args.list:
            print(line)
            continue
        extra = ["--record", args.record] if args.record else []
        if not args.quiet:
            print(f"running: {line}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "mocpp_app", "bench", *cmd, "--quiet", *extra],
            cwd=PROJECT,
            stdout=subprocess.DEVNULL,
        )
        failed += done.returncode != 0
        state = "ok" if done.returncode == 0 else f"failed (exit {done.returncode})"
        print(f"{state} {time.perf_counter() - t0:.1f} s {line}", flush=True)
    if failed:
        raise MocppError(f"{failed} of {len(todo)} benchmarks failed (their sections were not updated)")
    return 0
