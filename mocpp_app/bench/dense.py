"""`mocpp bench dense`: a photogrammetry-scale mesh end to end (issue 19's targets).

The mesh is assets/make_structures.py make_photoscan (y up, noisy, holes, many pieces; about N
triangles, made at bench time and cached as a binary PLY in the temporary folder, never committed).
The bench prints:

* `mocpp grid` on the file, in a fresh process: seconds and peak RSS (wait4);
* a workbench-style upload (structure_from_bytes of the file's bytes, then the grid), in a fresh
  process: seconds and peak RSS (skipped, with the reason, above the upload size limit);
* in this process, step by step (peak RSS per step, the kernel's high-water mark reset before each):
  load, decimation to the planning proxy, grid and distances, the proxy's area weights and its
  calibration, a full default NSGA-II run (pop 40, 400 generations) on the proxy (with the refits
  of its area model on the front, planners/proxy_fit.py), and the re-scoring of its final plans on
  the full mesh, with the per-plan coverage-score differences proxy vs full (worst and median),
  the front size, and the wall time split (proxy build, grid, search, rescore) for the 10-minute
  target.

`--no-run` stops after the grid (the memory check for a 5M-triangle mesh: `--triangles 5000000`).
"""

from __future__ import annotations

import importlib.util
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocpp_app.bench._host import cpu_share_line, cpu_times, run_child
from mocpp_app.commands.common import add_settings_options, finite_float, int_at_least, settings_from_args
from mocpp_app.errors import MocppError


def register(bsub) -> None:
    p = bsub.add_parser(
        "dense", help="a generated photogrammetry-scale scan: grid, upload, proxy NSGA-II run"
    )
    p.add_argument(
        "--triangles", type=int_at_least(1000), default=2_000_000, help="scan size (default 2000000)"
    )
    p.add_argument("--generations", type=int_at_least(1), default=400, help="NSGA-II generations (400)")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--no-run", action="store_true", help="stop after the grid (memory check)")
    p.add_argument("--no-children", action="store_true", help="skip the `mocpp grid` and upload processes")
    p.add_argument(
        "--timeout",
        type=finite_float(0.0, low_open=True),
        default=900.0,
        help="seconds allowed for each child process (default 900)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_settings_options(p)
    p.set_defaults(func=run)


def scan_file(triangles: int, say=lambda m: None) -> tuple[Path, float]:
    """(the cached PLY of make_photoscan(triangles), seconds spent making it now: 0 if cached)."""
    from mocpp_app.geometry.structure import ASSETS

    path = Path(tempfile.gettempdir()) / "mocpp-bench" / f"photoscan-{triangles}.ply"
    if path.is_file():
        return path, 0.0
    spec = importlib.util.spec_from_file_location("make_structures", ASSETS / "make_structures.py")
    if spec is None or spec.loader is None:
        raise MocppError(f"cannot load {ASSETS / 'make_structures.py'} (it makes the scan)")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    say(f"making a {triangles}-triangle photogrammetry-like scan in {path}...")
    t0 = time.perf_counter()
    mesh = module.make_photoscan(triangles)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.ply")
    mesh.export(tmp, file_type="ply")  # binary PLY
    tmp.replace(path)
    return path, time.perf_counter() - t0


def _reset_peak() -> bool:
    """Reset this process's peak-RSS mark (Linux: clear_refs 5), so the next reading is one step's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


_UPLOAD = """
import sys, time
from pathlib import Path
from mocpp_app.geometry.structure import MAX_UPLOAD_BYTES, structure_from_bytes
from mocpp_app.geometry.distance import MeshDistance
from mocpp_app.geometry.grid import build_grid
from mocpp_app.settings import ModelSettings
path = Path(sys.argv[1])
t0 = time.perf_counter()
s = structure_from_bytes(path.read_bytes(), path.name, up_axis="y", max_bytes=MAX_UPLOAD_BYTES)
t1 = time.perf_counter()
n = build_grid(s, ModelSettings(), MeshDistance(s)).count
print(f"{t1 - t0:.2f} {time.perf_counter() - t1:.2f} {n}")
"""


def _child(argv: list[str], timeout: float) -> dict:
    """A fresh Python process: seconds, its peak RSS, stdout, and what went wrong if it did."""
    r = run_child([sys.executable, *argv], timeout)
    if r.timed_out:
        outcome = f"killed at the {timeout:g} s timeout"
    elif r.returncode != 0:
        outcome = f"exit {r.returncode}: {r.last_error}"
    else:
        outcome = ""
    return {"seconds": r.seconds, "peak_mb": r.peak_rss_mb, "stdout": r.stdout, "failed": outcome}


def _gb(mb: float) -> str:
    return f"{mb / 1024.0:.2f} GB"


def run(args) -> int:
    from mocpp_app.geometry.proxy import planning_proxy
    from mocpp_app.geometry.structure import MAX_UPLOAD_BYTES, load_structure
    from mocpp_app.problem import InspectionProblem

    def say(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    cpu0 = cpu_times()
    path, made_s = scan_file(args.triangles, say)
    size = path.stat().st_size
    print(f"scan: {path} ({size / 1e6:.1f} MB binary PLY, y up; made in {made_s:.1f} s, 0: cached)")

    if not args.no_children:
        say("mocpp grid in a fresh process...")
        r = _child(
            ["-m", "mocpp_app", "grid", "--quiet", "--structure", str(path), "--up-axis", "y"], args.timeout
        )
        print(f"mocpp grid: {r['seconds']:.1f} s, peak RSS {_gb(r['peak_mb'])} {r['failed']}".rstrip())
        if size > MAX_UPLOAD_BYTES:
            print(f"upload: skipped ({size} bytes is over the {MAX_UPLOAD_BYTES}-byte upload limit)")
        else:
            say("workbench-style upload in a fresh process...")
            r = _child(["-c", _UPLOAD, str(path)], args.timeout)
            parts = r["stdout"].split()
            detail = f" (parse and checks {parts[0]} s, grid {parts[1]} s)" if len(parts) == 3 else ""
            print(
                f"upload (structure_from_bytes + grid): {r['seconds']:.1f} s{detail},"
                f" peak RSS {_gb(r['peak_mb'])} {r['failed']}".rstrip()
            )

    per_step = _reset_peak()
    steps: list[str] = []

    def step(name: str, seconds: float) -> None:
        peak = _peak_mb()
        steps.append(f"{name}: {seconds:.1f} s, peak RSS {_gb(peak)}")
        print(steps[-1], flush=True)
        if per_step:
            _reset_peak()

    say("loading...")
    t0 = time.perf_counter()
    structure = load_structure(path, up_axis="y")
    step("load", time.perf_counter() - t0)
    counts = ", ".join(f"{k} {v}" for k, v in structure.counts.items() if v)
    extents = np.round(structure.extents, 2).tolist()
    print(f"mesh: {structure.triangles} triangles, extents {extents} m; {counts}")
    say("decimating...")
    t0 = time.perf_counter()
    proxy, _ = planning_proxy(structure, args.decimate, args.no_decimate)
    decimate_s = time.perf_counter() - t0
    step("decimate", decimate_s)
    shown = proxy.triangles if proxy is not None else "none"
    print(f"triangles full {structure.triangles} proxy {shown}")
    settings = settings_from_args(args)
    problem = InspectionProblem(
        structure, settings, engine=args.engine, workers=args.workers or _workers(args), proxy=proxy
    )
    split = {"decimate": decimate_s}
    try:
        say("grid and distances...")
        t0 = time.perf_counter()
        count = problem.grid.count
        split["grid"] = time.perf_counter() - t0
        step(f"grid ({count} candidate waypoints)", split["grid"])
        if not args.no_run:
            if proxy is not None:
                say("proxy area weights and calibration...")
                t0 = time.perf_counter()
                _ = problem.face_areas  # cached: the run uses it
                split["weights"] = time.perf_counter() - t0
                step("proxy area weights (full-mesh area nearest each proxy triangle)", split["weights"])
                t0 = time.perf_counter()
                problem.calibrate_proxy()  # the run would do it first; timed here as proxy building
                split["calibration"] = time.perf_counter() - t0
                step("proxy calibration (random edges on both meshes)", split["calibration"])
            _plan(args, problem, step, say, split)
    finally:
        problem.close()
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    print(f"largest child process peak RSS (coverage workers, children above): {_gb(children)}")
    per_m = _largest(steps) * 1e6 / structure.triangles
    print(f"MB per million triangles (this process's largest step): {per_m:.0f}")
    print(cpu_share_line(cpu0, cpu_times()) + " (steal: time the hypervisor gave to others)")
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime
    print(
        f"CPU seconds of this bench (process + its coverage workers and children): {cpu:.0f};"
        f" on {os.cpu_count()} idle cores at least {cpu / (os.cpu_count() or 1) / 60:.1f} min of wall time"
    )
    return 0


def _workers(args) -> int:
    from mocpp_app.coverage.service import default_workers

    return default_workers(args.engine)


def _largest(steps: list[str]) -> float:
    return max(float(s.split("peak RSS ")[1].split()[0]) * 1024.0 for s in steps)


def _plan(args, problem, step, say, split: dict[str, float]) -> None:
    from mocpp_app.commands.progress import PlanProgressBar
    from mocpp_app.planners.base import Termination
    from mocpp_app.planners.proxy_fit import refit_summary
    from mocpp_app.planners.runner import execute

    params = {"generations": args.generations}
    term = Termination(max_generations=args.generations)
    t0 = time.perf_counter()
    with PlanProgressBar(f"dense nsga2 {problem.structure.name}", args.quiet) as bar:
        result, doc = execute(problem, "nsga2", params, args.seed, term, bar)
    total = time.perf_counter() - t0
    report = result.extra.get("proxy") or {}
    rescore = float(report.get("rescore_s", 0.0))
    model = report.get("model") or {}
    refit = float(model.get("refit_s", 0.0))
    step(f"run (NSGA-II pop 40, {args.generations} generations, on the proxy)", total - rescore)
    print(f"rescore on the full mesh: {rescore:.1f} s ({len(result.plans)} plans)")
    print(f"run + rescore: {total:.1f} s ({total / 60:.1f} min)")
    refits = refit_summary(model)
    if refits:
        print(refits)
        for r in model["refits"]:  # how far the model in use was off on the front, generation by generation
            print(
                f"  refit at generation {r['generation']}: front {r['plans']} plans, worst |d| before"
                f" {r['worst_abs_error_before']:.4f} after {r['worst_abs_error_after']:.4f},"
                f" {r['new_full_edges']} new full-mesh edges"
            )
    build = split["decimate"] + split.get("weights", 0.0) + split.get("calibration", 0.0)
    whole = build + split["grid"] + total
    print(
        f"wall time split: proxy build {build:.1f} s (decimate {split['decimate']:.1f}, area weights"
        f" {split.get('weights', 0.0):.1f}, calibration {split.get('calibration', 0.0):.1f}), grid"
        f" {split['grid']:.1f} s, search {total - rescore:.1f} s (of which refits on the full mesh"
        f" {refit:.1f}), rescore {rescore:.1f} s; after loading {whole:.1f} s ({whole / 60:.1f} min)"
    )
    diff = np.abs(np.asarray(report.get("coverage_score_full_minus_proxy", []), dtype=float))
    signed = np.asarray(report.get("coverage_score_full_minus_proxy", []), dtype=float)
    if len(diff):
        print(
            f"coverage score full - proxy per plan: worst |d| {diff.max():.4f},"
            f" median |d| {np.median(diff):.4f}, mean d {signed.mean():+.4f}"
        )
    else:
        print("coverage score full - proxy: no proxy (planned on the full mesh)")
    front = int(result.nondominated().sum())
    print(f"front size {front} (of {len(result.plans)} final plans); hypervolume {doc['hypervolume']:.4f}")
    vis, full = problem.visibility, problem.full().visibility
    print(f"proxy coverage: {vis.edges_computed} edges, {vis.seconds:.1f} s")
    print(f"full-mesh coverage: {full.edges_computed} edges, {full.seconds:.1f} s")
