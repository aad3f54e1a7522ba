"""Options shared by commands: structure, model settings, planner parameters, output, progress."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import fcntl
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mocpp_app.coverage.engine import ENGINE_CHOICES
from mocpp_app.errors import MocppError
from mocpp_app.settings import ModelSettings


def add_structure_option(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument(
        "--structure",
        required=required,
        metavar="S",
        help="bundled structure (sphere, ssiv, manifold) or a mesh file (STL, OBJ, PLY, OFF, GLB/GLTF)",
    )
    from mocpp_app.geometry.structure import UNITS, UP_AXES

    parser.add_argument(
        "--units",
        default=None,
        choices=list(UNITS),
        help="the mesh file's length unit, scaled to metres when loaded (default m; CAD files are often mm)",
    )
    parser.add_argument(
        "--up-axis",
        default=None,
        choices=list(UP_AXES),
        metavar="{" + ",".join(UP_AXES) + "}",
        help="the mesh file's up axis, rotated to +z when loaded (default z; glTF, many CAD and"
        " photogrammetry meshes are y; write negative ones as --up-axis=-y)",
    )


def argparse_text(text: str) -> str:
    """Declared help text as argparse help: argparse %-formats it, so a literal % is doubled."""
    return text.replace("%", "%%")


def add_settings_options(parser: argparse.ArgumentParser) -> None:
    """One option per ModelSettings field (--pad, --buffer, --volume-scaling, ...), from its metadata."""
    group = parser.add_argument_group("model settings")
    for f in dataclasses.fields(ModelSettings):
        flag = "--" + f.name.replace("_", "-")
        unit = f.metadata.get("unit")
        help_ = argparse_text(f"{f.metadata['help']} (default {f.default}{' ' + unit if unit else ''})")
        if f.type in ("bool", bool):
            group.add_argument(flag, dest=f"set_{f.name}", action=argparse.BooleanOptionalAction, help=help_)
        else:
            kind = int if f.type in ("int", int) else float
            group.add_argument(flag, dest=f"set_{f.name}", type=kind, metavar="X", help=help_)
    group.add_argument(
        "--cameras",
        dest="cameras_file",
        metavar="FILE",
        default=None,
        help="the robot's own camera rig: a JSON list (or TOML [[cameras]]) of cameras with name,"
        " pitch_deg, yaw_offset_deg, fov_h_deg, fov_v_deg, resolution_x, resolution_y, near, far"
        " (default: the reference model's horizontal and down cameras; a run or plan file's recorded"
        " rig is reused)",
    )
    group.add_argument(
        "--engine",
        default="auto",
        choices=ENGINE_CHOICES,
        help="coverage engine: raster (OpenGL ID buffers; raster:MODE fixes how frames are marked) or"
        " embree (ray casting)",
    )
    # The planning proxy (geometry/proxy.py); scores written to files are always the full mesh's.
    group.add_argument(
        "--decimate",
        type=int_at_least(100),
        default=None,
        metavar="N",
        help="plan on a decimated proxy of about N triangles, scored on the full mesh at the end"
        " (default: a 100000-triangle proxy for meshes over 200000 triangles)",
    )
    group.add_argument("--no-decimate", action="store_true", help="plan on the full mesh whatever its size")
    group.add_argument(
        "--workers",
        type=int_at_least(1),
        default=None,
        help="coverage worker processes (default: one per core for embree and for GL on the CPU, each"
        " rendering with one thread; 1 on a GPU)",
    )


def settings_from_args(args: argparse.Namespace, base: dict[str, Any] | None = None) -> ModelSettings:
    """The options given on the command line, over `base` (e.g. a plan file's recorded settings),
    over the defaults. Unknown or missing keys in `base` are ignored (older or newer files)."""
    from mocpp_app.settings import load_cameras, recorded_rig

    names = {f.name for f in dataclasses.fields(ModelSettings)}
    start = {k: v for k, v in (base or {}).items() if k in names}
    given = {
        f.name: getattr(args, f"set_{f.name}")
        for f in dataclasses.fields(ModelSettings)
        if getattr(args, f"set_{f.name}", None) is not None
    }
    settings = ModelSettings(**{**start, **given})
    if getattr(args, "cameras_file", None):
        return settings.with_rig(load_cameras(args.cameras_file))
    if base:  # a rig the file records (cameras other than those its own numbers make) is kept
        return settings.with_rig(recorded_rig(base, ModelSettings(**start)))
    return settings


def given_settings(args: argparse.Namespace) -> list[str]:
    """The model-setting options given on the command line (their field names; "cameras" for --cameras)."""
    names = [
        f.name for f in dataclasses.fields(ModelSettings) if getattr(args, f"set_{f.name}", None) is not None
    ]
    return names + (["cameras"] if getattr(args, "cameras_file", None) else [])


def problem_from_args(
    args: argparse.Namespace, workers: int | None = None, base_settings: dict[str, Any] | None = None
):
    """The InspectionProblem the options describe (bundled name or mesh path, settings, engine).

    `base_settings` (a file's recorded settings) fill in what the command line does not give.
    """
    from mocpp_app.coverage.service import default_workers
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem

    structure = load_structure(
        args.structure,
        getattr(args, "units", None) or "m",  # None: not given (a file's recorded unit may fill it)
        getattr(args, "up_axis", None) or "z",
        lambda m: note(args, m),
    )
    n = workers if workers is not None else (args.workers or default_workers(args.engine))
    if n < 1:
        raise MocppError(f"--workers must be at least 1, got {n}")
    settings = settings_from_args(args, base_settings)
    proxy = None
    if getattr(args, "use_proxy", False):  # commands that plan set this (set_defaults(use_proxy=True))
        from mocpp_app.geometry.proxy import planning_proxy

        proxy, message = planning_proxy(
            structure, getattr(args, "decimate", None), getattr(args, "no_decimate", False)
        )
        if message:
            note(args, message)
    return InspectionProblem(
        structure, settings, engine=args.engine, workers=n, proxy=proxy, on_note=lambda m: note(args, m)
    )


def add_planner_params(parser: argparse.ArgumentParser, planners: dict[str, type]) -> None:
    """Options from every planner's declared parameters (--pop-size, --generations, ...).

    Parameters with the same name are shared. `--help` lists them under one heading per planner
    (the planner's own parameters), after one heading for those several planners share.
    """
    seen: dict[str, tuple[Any, list[str]]] = {}
    for pname, cls in planners.items():
        for p in cls.params:
            seen.setdefault(p.name, (p, []))[1].append(pname)
    shared = parser.add_argument_group("planner parameters shared by several planners")
    own = {
        pname: parser.add_argument_group(f"{getattr(cls, 'label', pname)} (--planner {pname}) parameters")
        for pname, cls in planners.items()
    }
    for name, (p, users) in seen.items():
        group = own[users[0]] if len(users) == 1 else shared
        flag = "--" + name.replace("_", "-")
        rng = f" [{p.low}, {p.high}]" if p.low is not None or p.high is not None else ""
        who = f" ({', '.join(users)})" if len(users) > 1 else ""
        help_ = argparse_text(f"{p.help}{rng}; default {p.default}{who}")
        if p.kind is bool:
            group.add_argument(flag, dest=f"param_{name}", action=argparse.BooleanOptionalAction, help=help_)
        elif p.choices is not None:
            choices = [str(c) for c in p.choices]
            group.add_argument(flag, dest=f"param_{name}", choices=choices, help=help_)
        else:
            group.add_argument(flag, dest=f"param_{name}", metavar="X", help=help_)


def planner_params_from_args(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    given = {}
    for p in cls.params:
        value = getattr(args, f"param_{p.name}", None)
        if value is not None:
            given[p.name] = value
    return cls.resolve_params(given)


def emit_json(args: argparse.Namespace, data: Any) -> None:
    """Print JSON to stdout, or write it (atomically) to --out when given; NaN/inf are refused."""
    from mocpp_app.runs import dumps_finite, write_json_atomic

    out = getattr(args, "out", None)
    if out:
        write_json_atomic(Path(out), data)
    else:
        text = dumps_finite(data, None, separators=(", ", ": "))
        sys.stdout.write(text + "\n")
        with contextlib.suppress(OSError):
            sys.stdout.flush()


def note(args: argparse.Namespace, message: str) -> None:
    """A line of progress or information on stderr, unless --quiet."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr)


# -- argparse value types: every number checked finite and in range when parsed ------------------------


def finite_float(low: float | None = None, high: float | None = None, low_open: bool = False) -> Callable:
    """argparse type: a finite float (NaN and inf refused) within [low, high] (or (low, high])."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (value <= low if low_open else value < low):
            bound = "above" if low_open else "at least"
            raise argparse.ArgumentTypeError(f"must be {bound} {low:g}, got {text}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high:g}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def int_at_least(low: int, high: int | None = None) -> Callable:
    """argparse type: an integer (no "4.5", no "nan") of at least `low` (and at most `high`)."""

    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


# -- output locations: checked before any work, locked for the whole command ---------------------------


def check_output_path(path: str | Path, label: str = "--out", kind: str = "file") -> Path:
    """Refuse (one-line MocppError) an output location that could not be written at the end.

    kind "file": not a folder or special file, its folder exists or can be made, and is writable.
    kind "dir": not a file, can be made, writable. Every command with --out/--sessions calls this
    (through `prepare_outputs`) before it starts.
    """
    from mocpp_app.runs import check_output_dir, check_output_file

    return check_output_dir(path, label) if kind == "dir" else check_output_file(path, label)


class OutputLock:
    """An exclusive flock on `<out>.lock` (or `<dir>/.mocpp.lock`) held for the whole command.

    A second mocpp writing the same output refuses at start, naming the pid holding the lock. The
    lock file holds that pid; it is removed when the lock is released (a stale file left by a killed
    run holds no lock, so it never blocks).
    """

    def __init__(self, out: str | Path, kind: str = "file") -> None:
        out = Path(out)
        self.path = out / ".mocpp.lock" if kind == "dir" else out.with_name(out.name + ".lock")
        self.out = out
        self.fd: int | None = None
        self._made: list[Path] = []

    def acquire(self) -> None:
        from mocpp_app.runs import show_path

        self._made = []  # folders made for the lock, removed again if still empty at release
        folder = self.path.parent
        while not folder.exists() and folder.parent != folder:
            self._made.append(folder)
            folder = folder.parent
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MocppError(f"cannot create {show_path(self.path.parent)} ({exc.strerror or exc})") from None
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise MocppError(f"cannot lock {show_path(self.path)} ({exc.strerror or exc})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_pid(fd)
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    who = f"pid {holder}" if holder else "another process"
                    raise MocppError(
                        f"{show_path(self.out)} is being written by another mocpp run ({who}); "
                        "wait for it or choose another --out"
                    ) from None
                raise MocppError(f"cannot lock {show_path(self.path)} ({exc.strerror or exc})") from None
            # The file may have been removed by the previous holder between open and flock.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except OSError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.path)
        with contextlib.suppress(OSError):
            os.close(self.fd)
        self.fd = None
        for folder in self._made:  # innermost first; a folder holding the output stays
            try:
                folder.rmdir()
            except OSError:
                break

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        return int(text) if text.isdigit() else None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def prepare_outputs(args: argparse.Namespace) -> Iterator[None]:
    """Check `--out` and `--sessions` before the command runs and hold `--out`'s lock throughout.

    Commands say what their --out is with `set_defaults(out_kind="dir")` (default "file");
    `out_lock=False` skips the lock.
    """
    out = getattr(args, "out", None)
    kind = getattr(args, "out_kind", "file")
    sessions = getattr(args, "sessions", None)
    if out is not None:
        check_output_path(out, "--out", kind)
    if sessions is not None:
        check_output_path(sessions, "--sessions", "dir")
    if out is None or not getattr(args, "out_lock", True):
        yield
        return
    with OutputLock(out, kind):
        yield


# -- signals: SIGTERM and SIGHUP are handled like Ctrl-C -----------------------------------------------

CANCEL_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupted(KeyboardInterrupt):
    """A signal that ends the command; the exit code is 128 + signum (SIGINT 130)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class CancelOnSignal:
    """While active, the first SIGINT/SIGTERM/SIGHUP calls `on_first` (e.g. set a cancel event);
    a second one raises Interrupted (interrupts for real). Without `on_first` the first signal
    raises Interrupted, like Ctrl-C does by default. `signum` is the first signal received.
    """

    def __init__(self, on_first: Callable[[int], None] | None = None) -> None:
        self.on_first = on_first
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    @property
    def fired(self) -> bool:
        return self.signum is not None

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signum is not None or self.on_first is None:
            self.signum = self.signum or signum
            raise Interrupted(signum)
        self.signum = signum
        self.on_first(signum)

    def __enter__(self) -> CancelOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in CANCEL_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
