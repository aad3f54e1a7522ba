"""`mocpp bench coverage`: the main engine against naive embree ray casting on the same random edges.

Both engines run in this process, one after the other, on identical views; the ratio compares
their time per frame, and agreement is the area-weighted recall and precision of the main engine's
visible sets against embree's.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from mocpp_app.commands.common import add_settings_options, add_structure_option, problem_from_args
from mocpp_app.coverage.engine import ENGINE_CHOICES, make_engine
from mocpp_app.coverage.views import edge_views


def register(bsub) -> None:
    p = bsub.add_parser("coverage", help="coverage engine speed and agreement against naive embree")
    add_structure_option(p)
    p.add_argument("--edges", type=int, default=20, help="random collision-free grid edges (default 20)")
    p.add_argument("--main", default="raster", choices=ENGINE_CHOICES[1:], help="engine to measure")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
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


def run(args) -> int:
    problem = problem_from_args(args, workers=1)
    s, structure = problem.settings, problem.structure
    a, b = random_clear_edges(problem, args.edges, args.seed)
    views = [edge_views(p, q, s.cameras(), structure.centre, s.snapshot_spacing) for p, q in zip(a, b)]
    frames = sum(len(g) for v in views for g in v)
    main = make_engine(args.main, structure.vertices, structure.faces)
    main.visible(views[0])  # warm up: shader compilation, buffers
    main_sets, t_main = time_engine(main, views)
    if not args.quiet:
        print(
            f"main engine done ({t_main:.1f} s); running naive embree on the same views...", file=sys.stderr
        )
    ref_sets, t_ref = time_engine(make_engine("embree", structure.vertices, structure.faces), views)

    areas = structure.face_areas
    both = only_main = only_ref = 0.0
    for m, r in zip(main_sets, ref_sets):
        inter = np.intersect1d(m, r, assume_unique=True)
        both += areas[inter].sum()
        only_main += areas[np.setdiff1d(m, r, assume_unique=True)].sum()
        only_ref += areas[np.setdiff1d(r, m, assume_unique=True)].sum()
    recall = both / (both + only_ref) if both + only_ref else 1.0
    precision = both / (both + only_main) if both + only_main else 1.0
    n = len(views)
    print(f"structure: {structure.name} ({structure.triangles} triangles)")
    print(f"edges: {n}, frames: {frames} at {s.resolution}x{s.resolution}")
    print(f"embree ms/frame: {1000 * t_ref / frames:.2f}")
    print(f"embree ms/edge: {1000 * t_ref / n:.1f}")
    print(f"{args.main} ms/frame: {1000 * t_main / frames:.2f}")
    print(f"{args.main} ms/edge: {1000 * t_main / n:.1f}")
    print(f"speed ratio (embree / {args.main}): {t_ref / t_main:.1f}")
    print(f"area-weighted recall: {recall:.4f}")
    print(f"area-weighted precision: {precision:.4f}")
    return 0
