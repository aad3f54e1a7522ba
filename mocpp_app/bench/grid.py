"""`mocpp bench grid`: seconds and peak memory of `mocpp grid` on meshes whose units or size used to
blow it up, and on the bundled manifold.

Each case runs `python -m mocpp_app grid` in a fresh subprocess under an address-space cap and a
timeout, so one case's memory cannot hide another's; the peak RSS is the child's own (wait4). The
4000 mm cube (12 triangles, as CAD exports it) is written here as a binary STL and read with
`--units mm`, as metres (refused: the grid would be absurd) and as metres with the finest lattice
allowed (a 4 km cube that must still build in bounded memory).
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from mocpp_app.bench._host import cpu_share_line, cpu_times, run_child
from mocpp_app.commands.common import finite_float


def register(bsub) -> None:
    p = bsub.add_parser("grid", help="mocpp grid: seconds and peak RSS on a millimetre cube and the manifold")
    p.add_argument(
        "--timeout",
        type=finite_float(0.0, low_open=True),
        default=300.0,
        help="seconds allowed per case (default 300)",
    )
    p.add_argument(
        "--memory-gb",
        type=finite_float(0.0, low_open=True),
        default=4.0,
        help="address-space cap per case, GB (default 4)",
    )
    p.add_argument(
        "--code",
        default=None,
        help="run the cases against another checkout of mocpp (its folder is put first on PYTHONPATH)",
    )
    p.add_argument("--cases", default="all", help="comma-separated case names (default all)")
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run)


def write_mm_cube(path: Path) -> Path:
    """A 4000 mm cube standing on z = 0, 12 triangles, binary STL (684 bytes)."""
    box = trimesh.creation.box(extents=[4000.0, 4000.0, 4000.0])
    box.apply_translation([0.0, 0.0, 2000.0])
    path.write_bytes(box.export(file_type="stl"))
    return path


def cases(cube: Path) -> list[tuple[str, list[str]]]:
    return [
        ("cube-4000mm --units mm", ["--structure", str(cube), "--units", "mm"]),
        ("cube-4000mm as metres", ["--structure", str(cube)]),
        (
            "cube-4000mm as metres --volume-scaling 100000",
            ["--structure", str(cube), "--volume-scaling", "100000"],
        ),
        ("manifold", ["--structure", "manifold"]),
    ]


_RUN_OTHER_CHECKOUT = """
import runpy, sys
sys.meta_path = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
sys.path.insert(0, sys.argv[1])
sys.argv = ["mocpp"] + sys.argv[2:]
runpy.run_module("mocpp_app", run_name="__main__")
"""


def run_case(argv: list[str], timeout: float, memory_bytes: int, code: str | None) -> dict:
    """One `mocpp grid` in a fresh process: exit status, seconds, the child's peak RSS, its output."""
    env = dict(os.environ)
    command = [sys.executable, "-m", "mocpp_app"]
    if code:  # an editable install's finder comes before sys.path: drop it, then run that checkout
        command = [sys.executable, "-c", _RUN_OTHER_CHECKOUT, str(Path(code).resolve())]

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))

    r = run_child([*command, "grid", "--quiet", *argv], timeout, env=env, preexec_fn=limit)
    count = None
    with contextlib.suppress(ValueError, KeyError, TypeError):
        count = json.loads(r.stdout)["count"]
    return {
        "exit": r.returncode,
        "timed_out": r.timed_out,
        "seconds": r.seconds,
        "peak_rss_mb": r.peak_rss_mb,
        "count": count,
        "last_error": r.last_error,
    }


def run(args) -> int:
    from mocpp_app.errors import MocppError

    if not (np.isfinite(args.timeout) and args.timeout > 0):
        raise MocppError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    if not (np.isfinite(args.memory_gb) and args.memory_gb > 0):
        raise MocppError(f"--memory-gb must be a positive number, got {args.memory_gb}")
    memory = int(args.memory_gb * 1024**3)
    cpu0 = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        cube = write_mm_cube(Path(tmp) / "cube-4000mm.stl")
        chosen = cases(cube)
        if args.cases != "all":
            wanted = [c.strip() for c in args.cases.split(",")]
            chosen = [c for c in chosen if c[0] in wanted or c[0].split()[0] in wanted]
            if not chosen:
                raise MocppError(f"no case matches --cases {args.cases!r}")
        print(
            f"bench grid: {cube.stat().st_size}-byte STL cube;"
            f" cap {args.memory_gb:g} GB and {args.timeout:g} s a case"
        )
        for name, argv in chosen:
            r = run_case(argv, args.timeout, memory, args.code)
            if r["timed_out"]:
                outcome = f"killed at the {args.timeout:g} s timeout"
            elif r["exit"] == 0:
                outcome = f"count {r['count']}"
            else:
                outcome = f"exit {r['exit']}: {r['last_error']}"
            print(
                f"grid {name}: {r['seconds']:.2f} s, peak RSS {r['peak_rss_mb']:.0f} MB, {outcome}",
                flush=True,
            )
    print(cpu_share_line(cpu0, cpu_times()) + " (steal: time the hypervisor gave to others)")
    return 0
