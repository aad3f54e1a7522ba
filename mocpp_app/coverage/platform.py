"""Which OpenGL this machine offers and which coverage engine `auto` therefore uses.

The raster engine's compute modes need OpenGL 4.3 (compute shaders, shader storage); `raster:readback`
needs only 3.3 core, which macOS (4.1 through CGL) and old drivers give. Contexts come from
moderngl's own backends: EGL on Linux (headless; GLX as a second try when a display is set), WGL on
Windows, CGL on macOS. Without any 3.3 context only embree (ray casting, 20-37x slower per frame)
is left, and the operator must be told why and how to fix it.

The choice itself (`choose_engine`) is a pure function of the platform and what the GL answered, so
every platform's answer can be tested on any machine; `probe()` asks the real GL once per process.
"""

from __future__ import annotations

import os
import platform as _platform
from dataclasses import dataclass

from mocpp_app.errors import MocppError

COMPUTE_GL = 430  # compute shaders and shader storage: raster modes single, culled, prepass
READBACK_GL = 330  # integer colour attachments, gl_PrimitiveID: raster:readback
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software", "gdi generic")
EXTRA_EGL_DEVICES = 3  # after a software default device, EGL devices 1..3 are tried for a GPU


@dataclass(frozen=True)
class GLInfo:
    """What the best context this process can make answered; version 0 means no usable GL."""

    system: str  # "linux", "windows", "darwin" or another platform.system() in lower case
    backend: str = ""  # "EGL", "GLX", "WGL", "CGL"; "" without GL
    version: int = 0  # e.g. 450 for 4.5
    version_text: str = ""  # GL_VERSION, e.g. "4.5 (Core Profile) Mesa 22.3.6"
    renderer: str = ""  # GL_RENDERER, e.g. "llvmpipe (LLVM 15.0.6, 256 bits)"
    device_index: int | None = None  # EGL device, when not the default one
    error: str = ""  # why there is no GL, or why no 4.3 context

    @property
    def software(self) -> bool:
        """GL running on the CPU (Mesa llvmpipe, Windows' GDI 1.1): workers then use every core."""
        name = self.renderer.lower()
        return self.version > 0 and any(s in name for s in SOFTWARE_RENDERERS)

    @property
    def version_str(self) -> str:
        return f"{self.version // 100}.{self.version % 100 // 10}" if self.version else "none"


@dataclass(frozen=True)
class EngineChoice:
    """The engine `auto` resolves to, why, and (for the slow engine) how to get a fast one."""

    engine: str  # "raster" (compute modes), "raster:readback" or "embree"
    reason: str
    fix: str = ""

    @property
    def slow(self) -> bool:
        return self.engine == "embree"


def system_name(system: str | None = None) -> str:
    """platform.system() normalised: "linux", "windows", "darwin" (others kept in lower case)."""
    name = (system or _platform.system()).lower()
    for known in ("linux", "windows", "darwin"):
        if name.startswith(known):
            return known
    return name


def context_backends(system: str, has_display: bool = False) -> list[tuple[str, str | None]]:
    """(label, moderngl `backend` argument) to try in order; None is glcontext's platform default
    (WGL on Windows, CGL on macOS, GLX on Linux, which needs an X display)."""
    if system == "windows":
        return [("WGL", None)]
    if system == "darwin":
        return [("CGL", None)]
    return [("EGL", "egl")] + ([("GLX", None)] if has_display else [])


def fix_hint(system: str) -> str:
    """How to get a GL context where none could be made."""
    if system == "windows":
        return (
            "install the GPU vendor's driver (Intel, AMD, NVIDIA); in a VM or over Remote Desktop, where"
            " Windows offers only OpenGL 1.1, point GLCONTEXT_WIN_LIBGL at Mesa's opengl32.dll"
            " (github.com/pal1000/mesa-dist-win), which gives OpenGL 4.5 on the CPU"
        )
    if system == "darwin":
        return "macOS offers OpenGL 4.1 through CGL: run mocpp in a logged-in user session (not a sandbox)"
    return (
        "install Mesa's EGL and drivers: apt-get install libegl1 libgl1-mesa-dri"
        " (Fedora: dnf install mesa-libEGL mesa-dri-drivers), or the GPU vendor's driver"
    )


def choose_engine(info: GLInfo) -> EngineChoice:
    """The engine `auto` uses for what the GL answered: compute modes from 4.3, readback from 3.3,
    embree below (with the reason and the fix)."""
    v = f"OpenGL {info.version_str}"
    if info.version >= COMPUTE_GL:
        return EngineChoice("raster", f"{v} >= 4.3: compute shaders")
    if info.version >= READBACK_GL:
        why = " (macOS stops at 4.1)" if info.system == "darwin" else ""
        return EngineChoice("raster:readback", f"{v} < 4.3{why}: no compute shaders, ID images read back")
    if info.version:
        return EngineChoice(
            "embree", f"{v} ({info.renderer}) < 3.3, which the raster engine needs", fix_hint(info.system)
        )
    why = f"no OpenGL context ({info.error or 'unknown reason'})"
    return EngineChoice("embree", why, fix_hint(info.system))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:160]


def _open(backend: str | None, require: int, device_index: int | None = None):
    import moderngl

    kwargs = {} if device_index is None else {"device_index": device_index}
    if backend is None:
        return moderngl.create_standalone_context(require=require, **kwargs)
    return moderngl.create_standalone_context(backend=backend, require=require, **kwargs)


def _describe(ctx) -> tuple[int, str, str]:
    info = ctx.info
    return int(ctx.version_code), str(info.get("GL_VERSION", "")), str(info.get("GL_RENDERER", "unknown"))


def probe_gl(system: str | None = None) -> GLInfo:
    """Ask the real GL: for each backend, a 4.3 context, else a 3.3 core one; on Linux EGL, a GPU
    device where the default device is Mesa's software renderer. Makes and releases contexts."""
    system = system_name(system)
    errors: list[str] = []
    best: GLInfo | None = None
    for label, backend in context_backends(system, bool(os.environ.get("DISPLAY"))):
        failed: dict[str, list[str]] = {}  # error text -> versions that failed with it
        for require in (COMPUTE_GL, READBACK_GL):
            try:
                ctx = _open(backend, require)
            except Exception as exc:  # moderngl/glcontext raise bare Exceptions
                failed.setdefault(_first_line(exc), []).append(f"{require // 100}.{require % 100 // 10}")
                continue
            version, text, renderer = _describe(ctx)
            ctx.release()
            why = "; ".join(errors + [f"{label} {'/'.join(v)}: {e}" for e, v in failed.items()])
            found = GLInfo(system, label, version, text, renderer, None, why)
            if best is None or found.version > best.version:
                best = found
            break
        else:
            errors += [
                f"{label}: {e}" if len(failed) == 1 else f"{label} {'/'.join(v)}: {e}"
                for e, v in failed.items()
            ]
        if best is not None and best.version >= COMPUTE_GL:
            break
    if best is None:
        return GLInfo(system, error="; ".join(errors) or "no backend")
    if best.backend == "EGL" and best.software and "GLCONTEXT_DEVICE_INDEX" not in os.environ:
        best = _gpu_device(best) or best
    return best


def _gpu_device(default: GLInfo) -> GLInfo | None:
    """An EGL device other than the default one that is not a software renderer, if any."""
    require = COMPUTE_GL if default.version >= COMPUTE_GL else READBACK_GL
    for index in range(1, 1 + EXTRA_EGL_DEVICES):
        try:
            ctx = _open("egl", require, index)
        except Exception:
            return None  # "requested device index 1, but found 1 devices": no more devices
        version, text, renderer = _describe(ctx)
        ctx.release()
        found = GLInfo(default.system, "EGL", version, text, renderer, index)
        if not found.software:
            return found
    return None


_probed: GLInfo | None = None


def probe() -> GLInfo:
    """`probe_gl()` once per process (worker processes each ask once)."""
    global _probed
    if _probed is None:
        _probed = probe_gl()
    return _probed


def auto_engine() -> EngineChoice:
    """What `--engine auto` resolves to on this machine."""
    return choose_engine(probe())


def create_context(require: int = COMPUTE_GL, purpose: str = "the raster engine"):
    """A standalone context on the backend and device the probe found, at least `require`."""
    info = probe()
    need = f"{require // 100}.{require % 100 // 10}"
    if not info.version:
        raise MocppError(f"{purpose} needs OpenGL {need}: no OpenGL context ({info.error})")
    if info.version < require:
        hint = "; use --engine raster:readback or auto" if info.version >= READBACK_GL else ""
        raise MocppError(
            f"{purpose} needs OpenGL {need}; {info.backend} gives {info.version_str} ({info.renderer}){hint}"
        )
    backend = dict(context_backends(info.system, True)).get(info.backend)
    try:
        return _open(backend, require, info.device_index)
    except Exception as exc:
        raise MocppError(f"no OpenGL {need} context through {info.backend} ({_first_line(exc)})") from None
