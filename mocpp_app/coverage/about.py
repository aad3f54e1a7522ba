"""What an operator must know about the coverage engine on this machine, in one line.

`engine_summary` is the line at the top of `mocpp serve`, `mocpp plan`, every bench output and the
workbench (platform, GL, the engine used and why, workers); `slow_engine_warning` is the one
sentence to show when `auto` had to fall back to embree, with the reason and the fix: a run that
takes 30 s with the raster engine takes a quarter of an hour with embree.
"""

from __future__ import annotations

import platform as _platform
import sys
from typing import TextIO

from mocpp_app import __version__
from mocpp_app.coverage.platform import COMPUTE_GL, READBACK_GL, auto_engine, probe
from mocpp_app.errors import MocppError

EMBREE_SLOWDOWN = "20-37x slower per frame than raster"
_warned = False


def resolve_engine(engine: str = "auto") -> tuple[str, str]:
    """(the engine that `engine` becomes here, why): `auto` and `raster` follow the GL found."""
    info = probe()
    if engine == "auto":
        choice = auto_engine()
        return choice.engine, choice.reason
    if engine == "raster":
        if info.version >= COMPUTE_GL:
            return "raster", "compute modes (prepass or single per mesh)"
        if info.version >= READBACK_GL:
            return "raster:readback", f"OpenGL {info.version_str} < 4.3: no compute shaders"
        return "raster", f"no OpenGL 3.3 context ({info.error}): it will fail"
    return engine, "chosen with --engine"


def gl_line(short: bool = False) -> str:
    """The GL this process gets: version, renderer, backend (and device), or why there is none."""
    info = probe()
    if not info.version:
        return f"none ({info.error})"
    where = info.backend + (f" device {info.device_index}" if info.device_index is not None else "")
    if short:
        return f"{info.version_str} {info.renderer} ({'CPU' if info.software else 'GPU'}, {where})"
    kind = "software, on the CPU" if info.software else "hardware"
    return f"{info.version_text or info.version_str}; renderer {info.renderer} ({kind}); through {where}"


def workers_line(engine: str = "auto", workers: int | None = None) -> str:
    """How many coverage worker processes, and why that many."""
    from mocpp_app.coverage.service import default_workers

    n = default_workers(engine) if workers is None else workers
    resolved, _ = resolve_engine(engine)
    if workers is not None:
        why = "given"
    elif resolved == "embree":
        why = "one per core for ray casting"
    elif probe().software:
        why = "one per core: GL on the CPU, one render thread each"
    else:
        why = "a GPU is kept busy by one context"
    return f"{n} ({why})"


def engine_summary(engine: str = "auto", workers: int | None = None) -> str:
    """One line: platform, Python, GL renderer and version (or why none), the engine used and why,
    workers. `workers` None means what the commands default to (coverage.service.default_workers)."""
    try:
        resolved, why = resolve_engine(engine)
        shown = f"{engine} -> {resolved}" if resolved != engine else engine
        work = workers_line(engine, workers)
    except MocppError as exc:  # never let a status line stop a command
        shown, why, work = engine, str(exc), "?"
    where = f"{_platform.system()} {_platform.machine()}, Python {_platform.python_version()}"
    return (
        f"mocpp {__version__} | {where} | OpenGL {gl_line(short=True)}"
        f" | engine {shown}: {why} | workers {work}"
    )


def slow_engine_warning(engine: str = "auto") -> str | None:
    """The sentence to show when `auto` falls back to embree (None otherwise, and None when embree
    was asked for by name): the reason, and how to get the fast engine."""
    if engine != "auto":
        return None
    choice = auto_engine()
    if not choice.slow:
        return None
    return (
        f"coverage uses the slow embree engine ({EMBREE_SLOWDOWN}): {choice.reason}."
        f" To fix: {choice.fix}. `mocpp info` shows what this machine offers."
    )


def warn_slow_engine_once(engine: str = "auto", stream: TextIO | None = None) -> bool:
    """Print `mocpp: warning: ...` once per process when the slow engine is chosen; True if printed."""
    global _warned
    text = slow_engine_warning(engine)
    if text is None or _warned:
        return False
    _warned = True
    print(f"mocpp: warning: {text}", file=stream or sys.stderr)
    return True
