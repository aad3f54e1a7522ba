"""`mocpp bench reachable`: the reachable coverage of each structure with the default grid, computed
the default way (two passes: every frame at 256 px, the frames in doubt again at full resolution) and
the full-resolution way (every frame at full resolution, the reference), side by side in one run.

Per structure: seconds and frames of each, both area fractions and their difference (the target:
the two-pass value within 0.002 of the area, in <= 30 s). The disk cache is not used (both are
computed); the load average is printed beside the times, which only compare within one run.
"""

from __future__ import annotations

import os
import sys
import time

from mocpp_app.bench._host import cpu_share_line, cpu_times
from mocpp_app.commands.common import add_settings_options, problem_from_args


def register(bsub) -> None:
    p = bsub.add_parser(
        "reachable", help="reachable coverage: two-pass vs full-resolution seconds and values per structure"
    )
    p.add_argument(
        "--structures",
        default="sphere,ssiv,manifold",
        help="comma-separated structures (default: the three bundled ones)",
    )
    p.add_argument("--no-full", action="store_true", help="skip the full-resolution reference")
    p.add_argument("--headings", type=int, default=8, help="headings per waypoint (default 8)")
    p.add_argument("--quiet", action="store_true", help="no notes on stderr")
    add_settings_options(p)
    p.set_defaults(func=run, structure=None)


def _load() -> str:
    try:
        return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        return "load unknown"


def run(args) -> int:
    from mocpp_app.coverage.reachable import _compute

    names = [n.strip() for n in args.structures.split(",") if n.strip()]
    say = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    lines = [
        "structure triangles waypoints fast_s fast_frames full_frames_in_doubt fast full_s full_frames"
        " full difference speedup"
    ]
    cpu0 = cpu_times()
    worst = 0.0
    parts: list[str] = []
    for name in names:
        args.structure = name
        with problem_from_args(args) as problem:
            res = problem.settings.resolution if problem.settings.rig is None else 0
            problem.grid  # noqa: B018 - the grid build is not part of the timing
            say(f"{name}: two-pass ({_load()})")
            t = time.perf_counter()
            fast = _compute(problem, args.headings, res)
            fast_s = time.perf_counter() - t
            row = (
                f"{name} {problem.structure.triangles} {len(problem.grid.points)} {fast_s:.1f}"
                f" {fast.stats['frames']} {fast.stats.get('full_frames', 0)} {fast.fraction:.5f}"
            )
            if "coarse_s" in fast.stats:
                say(
                    f"{name}: two-pass parts: 256 px pass {fast.stats['coarse_s']} s, doubt test "
                    f"{fast.stats['doubt_s']} s, full-resolution pass {fast.stats['full_s']} s"
                )
                parts.append(
                    f"{name} parts: 256px {fast.stats['coarse_s']} s, doubt test {fast.stats['doubt_s']} s,"
                    f" full-resolution frames {fast.stats['full_s']} s"
                )
            if args.no_full:
                lines.append(row + " - - - - -")
                continue
            say(f"{name}: full resolution ({_load()})")
            t = time.perf_counter()
            full = _compute(problem, args.headings, res, exact=True)
            full_s = time.perf_counter() - t
            diff = fast.fraction - full.fraction
            worst = max(worst, abs(diff))
            lines.append(
                row + f" {full_s:.1f} {full.stats['frames']} {full.fraction:.5f} {diff:+.5f}"
                f" {full_s / max(fast_s, 1e-9):.2f}x"
            )
    lines += parts
    lines.append(f"{cpu_share_line(cpu0, cpu_times())}; {_load()} at the end")
    if not args.no_full:
        lines.append(f"worst |difference| {worst:.5f} (target <= 0.002 of the area)")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0
