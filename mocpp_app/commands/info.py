"""`mocpp info`: what this machine gives mocpp (platform, Python, OpenGL, the coverage engine `auto`
chooses and why, workers, caches), so a slow run can be explained before it starts."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

from mocpp_app import __version__
from mocpp_app.coverage.about import gl_line, resolve_engine, slow_engine_warning, workers_line
from mocpp_app.coverage.engine import ENGINE_CHOICES
from mocpp_app.coverage.platform import probe


def register(sub) -> None:
    p = sub.add_parser("info", help="platform, OpenGL, the coverage engine auto chooses and why, workers")
    p.add_argument("--engine", default="auto", choices=ENGINE_CHOICES, help="engine to explain (auto)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    p.set_defaults(func=run)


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
    return 0
