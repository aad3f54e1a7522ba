"""`mocpp bench coverage`: the main engine against naive embree ray casting on the same random edges.

Both engines run in this process, one after the other, on identical views; the ratio compares
their time per frame, and agreement is the area-weighted recall and precision of the main engine's
visible sets against embree's.

`--scan N` benchmarks a photogrammetry-scale mesh of about N triangles made at bench time
(assets/make_structures.py make_scan; cached as a PLY in the temporary folder while it fits the
mesh-file size limit, built in memory above it). `--memory` prints the peak resident memory of the
steps (mesh, grid and distances, engine) and MB per million triangles; `--grid` times the grid build.
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocpp_app.commands.common import (
    add_settings_options,
    add_structure_option,
    int_at_least,
    note,
    problem_from_args,
    settings_from_args,
)
from mocpp_app.coverage.engine import ENGINE_CHOICES, make_engine
from mocpp_app.coverage.views import edge_views
from mocpp_app.errors import MocppError


def register(bsub) -> None:
    p = bsub.add_parser("coverage", help="coverage engine speed and agreement against naive embree")
    add_structure_option(p, required=False)
    p.add_argument(
        "--scan",
        type=int_at_least(1000),
        metavar="N",
        help="instead of --structure: a generated photogrammetry-scale open mesh of about N triangles",
    )
    p.add_argument("--memory", action="store_true", help="print peak memory per step and MB per M triangles")
    p.add_argument("--grid", action="store_true", help="print the grid build time")
    p.add_argument("--no-embree", action="store_true", help="time the main engine only (no ratio)")
    p.add_argument(
        "--no-limits",
        action="store_true",
        help="skip the quality-limits line (the main engine on the same views without and with limits:"
        " those given, else --max-incidence-deg 60 --max-gsd-mm 8)",
    )
    p.add_argument(
        "--limits-engines",
        type=int_at_least(1),
        default=LIMITS_ENGINES,
        metavar="N",
        help=f"engines the quality-limits ratio is measured on, each built afresh; the median is"
        f" printed (default {LIMITS_ENGINES}: the ratio varies from one engine instance to the next)",
    )
    p.add_argument(
        "--edges", type=int_at_least(1), default=20, help="random collision-free grid edges (default 20)"
    )
    p.add_argument("--main", default="raster", choices=ENGINE_CHOICES[1:], help="engine to measure")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    add_settings_options(p)
    p.set_defaults(func=run)


def random_clear_edges(problem, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n random grid edges that do not collide (colliding edges are never rendered)."""
    rng = np.random.default_rng(seed)
    pts = problem.grid.points
    a_all, b_all = [], []
    while sum(len(a) for a in a_all) < n:
        i, j = rng.integers(0, len(pts), (2, 4 * n))
        keep = (i != j) & problem.distance.segments_clear(pts[i], pts[j], problem.settings.safety_buffer)
        a_all.append(pts[i[keep]])
        b_all.append(pts[j[keep]])
    return np.concatenate(a_all)[:n], np.concatenate(b_all)[:n]


def time_engine(engine, views_per_edge) -> tuple[list[np.ndarray], float]:
    t0 = time.perf_counter()
    sets = [engine.visible(v) for v in views_per_edge]
    return sets, time.perf_counter() - t0


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident memory of this process in MB (Linux /proc; zeros elsewhere)."""
    out = {"VmRSS": 0.0, "VmHWM": 0.0}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key = line.split(":")[0]
            if key in out:
                out[key] = float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out["VmRSS"], out["VmHWM"]


def generated_scan(n: int):
    """A Structure of make_scan(n): from a PLY cached in the temporary folder when the file fits
    the mesh-file limit (so `mocpp grid --structure <that file>` can use it), else in memory."""
    from mocpp_app.geometry.structure import ASSETS, MAX_FILE_BYTES, Structure, load_structure

    spec = importlib.util.spec_from_file_location("make_structures", ASSETS / "make_structures.py")
    if spec is None or spec.loader is None:
        raise MocppError(f"cannot load {ASSETS / 'make_structures.py'} (it makes the scan)")
    path = Path(tempfile.gettempdir()) / "mocpp-bench" / f"scan-{n}.ply"
    if path.is_file():
        return load_structure(path), path
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    mesh = module.make_scan(n)
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    if 12 * len(v) + 13 * len(f) + 1024 < MAX_FILE_BYTES:  # binary PLY: float32 xyz, uchar + 3 int32
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.ply")
        mesh.export(tmp, file_type="ply")
        tmp.replace(path)
        return load_structure(path), path
    digest = hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()
    return Structure(f"scan-{n}", v, f, digest, source="generated"), None


def run(args) -> int:
    from mocpp_app.problem import InspectionProblem

    if (args.scan is None) == (args.structure is None):
        raise MocppError("give either --structure S or --scan N")
    steps: list[tuple[str, float, float]] = [("start", *rss_mb())]
    t0 = time.perf_counter()
    if args.scan is not None:
        structure, path = generated_scan(args.scan)
        note(args, f"generated scan: {structure.triangles} triangles" + (f" in {path}" if path else ""))
        problem = InspectionProblem(structure, settings_from_args(args), engine=args.engine, workers=1)
    else:
        problem = problem_from_args(args, workers=1)
        structure = problem.structure
    t_load = time.perf_counter() - t0
    steps.append(("mesh loaded", *rss_mb()))
    s = problem.settings
    t0 = time.perf_counter()
    count = problem.grid.count
    t_grid = time.perf_counter() - t0
    steps.append(("grid and distances", *rss_mb()))
    a, b = random_clear_edges(problem, args.edges, args.seed)
    views = [edge_views(p, q, s.cameras(), structure.centre, s.snapshot_spacing) for p, q in zip(a, b)]
    frames = sum(len(g) for v in views for g in v)
    t0 = time.perf_counter()
    main = make_engine(args.main, structure.vertices, structure.faces)
    t_engine = time.perf_counter() - t0
    main.visible(views[0])  # warm up: shader compilation, buffers
    main_sets, t_main = time_engine(main, views)
    steps.append((f"{args.main} engine built and rendering", *rss_mb()))
    n = len(views)
    print(f"structure: {structure.name} ({structure.triangles} triangles)")
    print(f"edges: {n}, frames: {frames} at {s.resolution}x{s.resolution}")
    if args.grid:
        print(f"mesh load s: {t_load:.1f}")
        print(f"grid build s: {t_grid:.1f} ({count} candidate waypoints)")
        print(f"{args.main} engine build s: {t_engine:.1f}")
    if not args.no_embree:
        if not args.quiet:
            print(
                f"main engine done ({t_main:.1f} s); running naive embree on the same views...",
                file=sys.stderr,
            )
        ref_sets, t_ref = time_engine(make_engine("embree", structure.vertices, structure.faces), views)
        recall, precision = agreement(structure.face_areas, main_sets, ref_sets)
        print(f"embree ms/frame: {1000 * t_ref / frames:.2f}")
        print(f"embree ms/edge: {1000 * t_ref / n:.1f}")
    print(f"{args.main} ms/frame: {1000 * t_main / frames:.2f}")
    print(f"{args.main} ms/edge: {1000 * t_main / n:.1f}")
    if not args.no_embree:
        print(f"speed ratio (embree / {args.main}): {t_ref / t_main:.1f}")
        print(f"area-weighted recall: {recall:.4f}")
        print(f"area-weighted precision: {precision:.4f}")
    if not args.no_limits:
        limits = s.limits if s.has_limits else BENCH_LIMITS
        costs = []
        for k in range(args.limits_engines):
            engine = main if k == 0 else make_engine(args.main, structure.vertices, structure.faces)
            costs.append(limits_cost(engine, a, b, s.cameras(), structure.centre, s.snapshot_spacing, limits))
            if engine is not main and hasattr(engine, "close"):
                engine.close()
        costs.sort(key=lambda c: c[1] / c[0])
        off, on = costs[len(costs) // 2]  # the median engine's own times
        ratios = [c[1] / c[0] for c in costs]
        each = (
            f" (median of {len(ratios)} engines: {' '.join(f'{r:.3f}' for r in ratios)})"
            if len(ratios) > 1
            else ""
        )
        print(
            f"{args.main} quality limits ms/frame (CPU; --max-incidence-deg {limits[0]:g}"
            f" --max-gsd-mm {limits[1]:g}): without {1000 * off / frames:.2f},"
            f" with {1000 * on / frames:.2f}, ratio {on / off:.3f}{each}"
        )
    if args.memory:
        per_m = 1e6 / max(structure.triangles, 1)
        for (name, cur, peak), (_, prev, prev_peak) in zip(steps[1:], steps[:-1]):
            grew = max(peak - prev_peak, cur - prev, 0.0)
            print(
                f"memory {name}: rss {cur:.0f} MB, peak {peak:.0f} MB,"
                f" +{grew:.0f} MB ({grew * per_m:.0f} MB/M tri)"
            )
        total = steps[-1][2] - steps[0][1]
        print(f"memory peak over start: {total:.0f} MB ({total * per_m:.0f} MB per million triangles)")
    problem.close()
    return 0


# The limits the quality line uses when none are given (issue 23's example: 60 deg, 8 mm).
BENCH_LIMITS = (60.0, 8.0)
# Engines the limits' ratio is measured on. Two engines of the same code in one process, timed
# interleaved edge by edge, gave 1.101 and 1.171 on the manifold (then 1.137 and 1.092 in another
# process): the ratio is a property of the engine instance as well as of the shaders (the cause is
# not known; where its buffers land in memory is one guess), so one engine's figure is one draw.
LIMITS_ENGINES = 3


def limits_cost(engine, a, b, cameras, centre, spacing: float, limits, reps: int = 3) -> tuple[float, float]:
    """CPU seconds of the engine on the same edges' views without and with the quality limits,
    interleaved edge by edge, each the sum over edges of the fastest of `reps` (a ratio that holds
    on a loaded machine: other processes' time is not counted, and a host that slows down slows
    both alike). What still varies is the engine instance: see LIMITS_ENGINES."""
    pairs = [
        tuple(edge_views(p, q, cameras, centre, spacing, lim) for lim in ((0.0, 0.0), tuple(limits)))
        for p, q in zip(a, b)
    ]
    engine.visible(pairs[0][1])  # warm up the limited programs
    best = np.full((2, len(pairs)), np.inf)
    for _ in range(reps):
        for i, pair in enumerate(pairs):
            for k, views in enumerate(pair):
                t0 = time.process_time()
                engine.visible(views)
                best[k, i] = min(best[k, i], time.process_time() - t0)
    off, on = best.sum(axis=1)
    return float(off), float(on)


def agreement(areas: np.ndarray, main_sets, ref_sets) -> tuple[float, float]:
    """Area-weighted recall and precision of the main engine's sets against the reference's."""
    both = only_main = only_ref = 0.0
    for m, r in zip(main_sets, ref_sets):
        inter = np.intersect1d(m, r, assume_unique=True)
        both += areas[inter].sum()
        only_main += areas[np.setdiff1d(m, r, assume_unique=True)].sum()
        only_ref += areas[np.setdiff1d(r, m, assume_unique=True)].sum()
    recall = both / (both + only_ref) if both + only_ref else 1.0
    precision = both / (both + only_main) if both + only_main else 1.0
    return recall, precision
