"""`mocpp info`: what this machine gives mocpp (platform, Python, OpenGL, the coverage engine `auto`
chooses and why, workers, caches), so a slow run can be explained before it starts; with
`--structure`, what loading a mesh found and fixed (geometry/structure.py COUNT_LABELS)."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

from mocpp_app import __version__
from mocpp_app.commands.common import add_structure_option
from mocpp_app.coverage.about import gl_line, resolve_engine, slow_engine_warning, workers_line
from mocpp_app.coverage.engine import ENGINE_CHOICES
from mocpp_app.coverage.platform import probe


def register(sub) -> None:
    p = sub.add_parser("info", help="platform, OpenGL, the coverage engine auto chooses and why, workers")
    p.add_argument("--engine", default="auto", choices=ENGINE_CHOICES, help="engine to explain (auto)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    add_structure_option(p, required=False)
    for action in p._actions:
        if action.dest == "structure":
            action.help = "also load this mesh and say what was found and fixed (counts) " + action.help
    p.set_defaults(func=run)


def structure_info(args) -> tuple[dict, list[str]] | None:
    """(the JSON block, the lines) of --structure: the mesh as loaded and its counts; None without it."""
    from mocpp_app.geometry.structure import COUNT_LABELS, load_structure

    if not getattr(args, "structure", None):
        return None
    s = load_structure(args.structure, args.units or "m", args.up_axis or "z")
    block = {**s.describe(), "vertices": len(s.vertices), "closed_outward": s.closed_outward}
    block["counts"] = dict(s.counts)
    block["notes"] = list(s.notes)
    ext = " x ".join(f"{x:.4g}" for x in s.extents)
    lines = [
        f"structure: {s.name}: {s.triangles} triangles, {len(s.vertices)} vertices, {ext} m,"
        f" area {s.area:.6g} m2, {'closed and outward' if s.closed_outward else 'open (drawn two-sided)'}"
    ]
    lines += [f"  {label}: {s.counts.get(key, 0)}" for key, label in COUNT_LABELS.items()]
    lines += [f"  {n}" for n in s.notes]
    return block, lines


def _cache_line() -> tuple[str | None, str]:
    from mocpp_app.coverage.reachable import cache_dir

    folder = cache_dir()
    if folder is None:
        return None, "off (MOCPP_CACHE_DIR is empty or off)"
    files = [f for f in folder.rglob("*") if f.is_file()] if folder.is_dir() else []
    size = sum(f.stat().st_size for f in files) / 1e6
    plural = "" if len(files) == 1 else "s"
    state = f"{len(files)} file{plural}, {size:.1f} MB" if folder.is_dir() else "not created yet"
    return str(folder), f"{folder} (reachable coverage; {state}; MOCPP_CACHE_DIR moves it, off disables it)"


def run(args) -> int:
    mesh = structure_info(args)  # first: a bad mesh is one error line before anything else
    info = probe()
    resolved, why = resolve_engine(args.engine)
    workers = workers_line(args.engine)
    cache_path, cache = _cache_line()
    warning = slow_engine_warning(args.engine)
    system = f"{platform.system()} {platform.release()} ({platform.machine()})"
    python = f"{platform.python_version()} ({Path(sys.executable)})"
    if args.json:
        out = {
            "mocpp": __version__,
            "platform": system,
            "python": platform.python_version(),
            "gl": {
                "backend": info.backend or None,
                "version": info.version_str if info.version else None,
                "version_text": info.version_text or None,
                "renderer": info.renderer or None,
                "software": info.software,
                "device_index": info.device_index,
                "error": info.error or None,
            },
            "engine": {"requested": args.engine, "uses": resolved, "why": why},
            "workers": int(workers.split()[0]),
            "cache_dir": cache_path,
            "warning": warning,
        }
        if mesh is not None:
            out["structure"] = mesh[0]
        print(json.dumps(out, indent=2))
        return 0
    shown = f"{args.engine} -> {resolved}" if resolved != args.engine else resolved
    print(f"mocpp: {__version__}")
    print(f"platform: {system}")
    print(f"python: {python}")
    print(f"opengl: {gl_line()}")
    print(f"engine: {shown}: {why}")
    print(f"workers: {workers}")
    print(f"cache: {cache}")
    print("edge memo: in memory, per problem, up to 2 GiB")
    if warning:
        print(f"warning: {warning}")
    for line in mesh[1] if mesh is not None else ():
        print(line)
    return 0
