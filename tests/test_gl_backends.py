"""Which GL each platform gives and which engine `auto` then uses; `mocpp info`.

The choice is a pure function, checked for what each platform answers (Linux with and without a GPU,
Windows, macOS's 4.1, no GL at all). On this machine the real GL is then made to answer like those
platforms in subprocesses: Mesa's MESA_GL_VERSION_OVERRIDE caps the context at 4.1 (as macOS's CGL
does), and pointing glcontext at a missing libEGL leaves no GL at all.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mocpp_app.coverage.platform import (
    GLInfo,
    choose_engine,
    context_backends,
    fix_hint,
    probe,
    system_name,
)

LLVMPIPE = "llvmpipe (LLVM 15.0.6, 256 bits)"
NO_EGL = {"GLCONTEXT_LINUX_LIBEGL": "/nonexistent/libEGL.so.1"}
MACOS_LIKE = {"MESA_GL_VERSION_OVERRIDE": "4.1"}  # what CGL gives: 4.1 core, no compute shaders


def run_python(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )


def mocpp(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocpp_app", *args],
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("info", "engine", "software", "words"),
    [
        # Linux with an NVIDIA GPU through EGL.
        (
            GLInfo("linux", "EGL", 460, "4.6.0 NVIDIA 535.54", "NVIDIA GeForce RTX 3060/PCIe/SSE2"),
            "raster",
            False,
            ["4.6"],
        ),
        # Linux without a GPU: Mesa's llvmpipe gives 4.5 on the CPU.
        (GLInfo("linux", "EGL", 450, "4.5 (Core Profile) Mesa 22.3.6", LLVMPIPE), "raster", True, ["4.5"]),
        # Windows with a vendor driver through WGL.
        (
            GLInfo("windows", "WGL", 460, "4.6.0 - Build 31.0.101.2111", "Intel(R) UHD Graphics 620"),
            "raster",
            False,
            [],
        ),
        # Windows with Mesa's opengl32.dll (a VM): llvmpipe again.
        (GLInfo("windows", "WGL", 450, "4.5 (Core Profile) Mesa 23.1", LLVMPIPE), "raster", True, []),
        # macOS: CGL stops at 4.1, on Apple silicon and on Intel Macs.
        (
            GLInfo("darwin", "CGL", 410, "4.1 Metal - 83.1", "Apple M1"),
            "raster:readback",
            False,
            ["4.1", "macOS"],
        ),
        (
            GLInfo("darwin", "CGL", 410, "4.1 INTEL-18.8.4", "Intel Iris Plus Graphics 655"),
            "raster:readback",
            False,
            [],
        ),
        # An old Linux driver with 3.3 only.
        (
            GLInfo("linux", "EGL", 330, "3.3 (Core Profile) Mesa 10.1", "Mesa DRI Intel(R) Sandybridge"),
            "raster:readback",
            False,
            ["3.3"],
        ),
    ],
)
def test_auto_uses_the_fastest_engine_the_gl_allows(info, engine, software, words):
    choice = choose_engine(info)
    assert choice.engine == engine and not choice.slow and choice.fix == ""
    assert info.software is software
    assert all(w in choice.reason for w in words)


@pytest.mark.parametrize(
    ("info", "fix_words"),
    [
        (GLInfo("linux", error="EGL: libEGL.so.1 not loaded"), ["apt-get install libegl1 libgl1-mesa-dri"]),
        (
            GLInfo("windows", error="WGL: wglCreateContextAttribsARB is missing"),
            ["GLCONTEXT_WIN_LIBGL", "mesa"],
        ),
        (GLInfo("windows", "WGL", 110, "1.1.0", "GDI Generic"), ["driver"]),  # Remote Desktop's GL
        (GLInfo("darwin", error="CGL: CGLChoosePixelFormat failed"), ["4.1", "CGL"]),
        (GLInfo("freebsd", error="EGL: libEGL.so.1 not loaded"), ["libegl1"]),
    ],
)
def test_without_gl_33_auto_falls_back_to_embree_and_says_how_to_fix_it(info, fix_words):
    choice = choose_engine(info)
    assert choice.engine == "embree" and choice.slow
    assert (info.error or "1.1") in choice.reason
    assert choice.fix == fix_hint(info.system)
    assert all(w in choice.fix for w in fix_words)


def test_each_platform_tries_its_own_backend():
    assert context_backends("linux") == [("EGL", "egl")]  # headless first
    assert context_backends("linux", has_display=True) == [("EGL", "egl"), ("GLX", None)]
    assert context_backends("windows") == [("WGL", None)]  # glcontext's default there
    assert context_backends("darwin") == [("CGL", None)]
    assert [system_name(s) for s in ("Linux", "Windows", "Darwin")] == ["linux", "windows", "darwin"]


def test_this_machine_has_gl_43_through_egl():
    """CI and this machine: Mesa's llvmpipe through EGL, so `auto` is the compute raster engine."""
    info = probe()
    assert info.backend == "EGL" and info.version >= 430 and info.renderer
    assert choose_engine(info).engine == "raster"
    assert info.software == ("llvmpipe" in info.renderer.lower())


def test_a_gl_41_context_gets_the_readback_engine():
    """Real GL capped at 4.1 (what macOS gives): no 4.3 context; `auto` and `raster` make the
    readback engine, which sees what the compute engine sees at 4.5 here; a compute mode asked for
    by name stops with one line that names the way out."""
    code = """
        import json, numpy as np
        from mocpp_app.coverage.engine import make_engine
        from mocpp_app.coverage.platform import auto_engine, probe
        from mocpp_app.coverage.views import edge_views
        from mocpp_app.errors import MocppError
        from mocpp_app.geometry.structure import load_structure
        from mocpp_app.settings import ModelSettings
        s = load_structure("sphere")
        st = ModelSettings(resolution=64)
        views = edge_views(np.array([14.0, 0, 10]), np.array([12.0, 8, 12]), st.cameras(), s.centre, 2.0)
        auto = make_engine("auto", s.vertices, s.faces)
        raster = make_engine("raster", s.vertices, s.faces)
        try:
            make_engine("raster:single", s.vertices, s.faces)
            error = None
        except MocppError as exc:
            error = str(exc)
        print(json.dumps({"version": probe().version, "choice": auto_engine().engine,
                          "modes": [auto.mode, raster.mode], "seen": auto.visible(views).tolist(),
                          "error": error}))
    """
    out = run_python(code, MACOS_LIKE)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["version"] == 410 and got["choice"] == "raster:readback"
    assert got["modes"] == ["readback", "readback"]
    assert "needs OpenGL 4.3" in got["error"] and "raster:readback" in got["error"]

    from mocpp_app.coverage.engine import make_engine
    from mocpp_app.coverage.views import edge_views
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.settings import ModelSettings

    s = load_structure("sphere")
    st = ModelSettings(resolution=64)
    views = edge_views(np.array([14.0, 0, 10]), np.array([12.0, 8, 12]), st.cameras(), s.centre, 2.0)
    expected = make_engine("raster:single", s.vertices, s.faces).visible(views)
    assert len(expected) > 20 and got["seen"] == expected.tolist()


def test_mocpp_info_prints_its_lines():
    out = mocpp("info")
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(": ", 1) for line in out.stdout.splitlines())
    assert {"mocpp", "platform", "python", "opengl", "engine", "workers", "cache"} <= set(lines)
    assert lines["engine"].startswith("auto -> raster: OpenGL")
    assert "EGL" in lines["opengl"] and probe().renderer in lines["opengl"]
    from mocpp_app.coverage.service import default_workers

    assert lines["workers"].startswith(f"{default_workers('auto')} (")
    assert "warning" not in lines and out.stderr == ""
    data = json.loads(mocpp("info", "--json").stdout)
    assert data["engine"]["uses"] == "raster" and data["gl"]["version"] == probe().version_str
    assert mocpp("info", "--engine", "raster:readback").stdout.count("engine: raster:readback") == 1


def test_mocpp_info_on_a_gl_41_machine_names_the_readback_engine():
    out = mocpp("info", env=MACOS_LIKE)
    assert out.returncode == 0, out.stderr
    assert "engine: auto -> raster:readback: OpenGL 4.1 < 4.3" in out.stdout and "warning" not in out.stdout


def test_without_gl_info_and_the_summary_say_once_why_embree_and_how_to_fix_it():
    out = mocpp("info", env=NO_EGL)
    assert out.returncode == 0, out.stderr
    assert "opengl: none (EGL: /nonexistent/libEGL.so.1" in out.stdout
    assert "engine: auto -> embree: no OpenGL context" in out.stdout
    warning = [line for line in out.stdout.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "apt-get install libegl1 libgl1-mesa-dri" in warning[0]
    code = """
        import sys
        from mocpp_app.coverage.about import engine_summary, warn_slow_engine_once, slow_engine_warning
        from mocpp_app.coverage.engine import make_engine
        from mocpp_app.geometry.structure import load_structure
        print(engine_summary())
        print(make_engine("auto", *(lambda s: (s.vertices, s.faces))(load_structure("sphere"))).name)
        print(slow_engine_warning("embree"))  # asked for by name: no warning
        print(warn_slow_engine_once(stream=sys.stdout), warn_slow_engine_once(stream=sys.stdout))
    """
    out = run_python(code, NO_EGL)
    assert out.returncode == 0, out.stderr
    summary, engine, named, *rest = out.stdout.splitlines()
    assert "| OpenGL none (EGL:" in summary and "engine auto -> embree: no OpenGL context" in summary
    assert engine == "embree" and named == "None"
    assert len(rest) == 2 and rest[0].startswith("mocpp: warning: coverage uses the slow embree engine")
    assert rest[1] == "True False"  # printed the first time only


def test_summary_is_one_line_naming_the_engine_and_workers():
    from mocpp_app.coverage.about import engine_summary

    line = engine_summary()
    assert "\n" not in line and "engine auto -> raster: OpenGL" in line and "| workers " in line
    assert "engine embree: chosen with --engine" in engine_summary("embree", workers=3)
    assert "workers 3 (given)" in engine_summary("embree", workers=3)
