"""`mocpp` command line. Each module in mocpp_app/commands/ adds one subcommand (`register`).

Whatever happens, a command ends with one line: bad input and failures print `mocpp: error: ...`
and exit 2; a signal (SIGINT, SIGTERM, SIGHUP) exits 128 + signum (SIGINT 130, SIGTERM 143,
SIGHUP 129). A closed terminal or pipe never ends a run: writes to a dead stdout/stderr are dropped.
Set MOCPP_DEBUG=1 to see the traceback of an unexpected error.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import pkgutil
import signal
import sys
import threading
from typing import Any, TextIO

from mocpp_app import __version__, commands
from mocpp_app.errors import MocppError


class OneLineErrorParser(argparse.ArgumentParser):
    """Usage mistakes end like every other bad input: one line on stderr, exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"mocpp: error: {one_line(message)} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(2)


def one_line(message: Any) -> str:
    """A message as one printable line (newlines and control characters escaped)."""
    text = " ".join(str(message).split("\n")).strip()
    return text if text.isprintable() else repr(text)[1:-1]


class SafeStream(io.TextIOBase):
    """stdout/stderr that survive a closed pipe or terminal (EPIPE, EIO): later writes are dropped.

    `mocpp plan ... | head -c1` or a closed terminal must not turn into a BrokenPipeError that loses
    the run; on the first failure the descriptor is pointed at /dev/null so that the interpreter's
    final flush is quiet too.
    """

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self.broken = False

    def write(self, text: str) -> int:  # type: ignore[override]
        if not self.broken:
            try:
                self._stream.write(text)
            except (OSError, ValueError):
                self._break()
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except (OSError, ValueError):
                self._break()

    def _break(self) -> None:
        self.broken = True
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)

    def isatty(self) -> bool:
        try:
            return not self.broken and self._stream.isatty()
        except (OSError, ValueError):
            return False

    def fileno(self) -> int:
        return self._stream.fileno()

    def writable(self) -> bool:
        return True

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self._stream, "encoding", "utf-8")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="mocpp", description="Multiobjective inspection planning.")
    parser.add_argument("--version", action="version", version=f"mocpp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name == "common":
            continue
        importlib.import_module(f"mocpp_app.commands.{info.name}").register(sub)
    return parser


def _error(message: Any) -> int:
    print(f"mocpp: error: {one_line(message)}", file=sys.stderr)
    return 2


def entry() -> int:
    """The console script `mocpp` (and `python -m mocpp_app`)."""
    return main(process_exit=True)


def main(argv: list[str] | None = None, process_exit: bool = False) -> int:
    """Run one command; its exit code. `process_exit` (the `mocpp` and `python -m mocpp_app` entry
    points): the process ends after this, so a late signal no longer interrupts anything but the
    exit path (the coverage workers' shutdown at exit): it is ignored there, and the command's own
    result (its file written, its exit code) stands instead of a bare "killed by SIGTERM"."""
    from mocpp_app.commands.common import CANCEL_SIGNALS, CancelOnSignal, prepare_outputs

    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = SafeStream(sys.stdout), SafeStream(sys.stderr)
    # Outside a command's own handling, SIGTERM and SIGHUP end it like Ctrl-C: context managers
    # unwind (locks released, temporary files removed) and the exit code is 128 + signum.
    signals = CancelOnSignal().__enter__()
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # a usage mistake (one line printed, 2) or --help / --version (0)
            return exc.code if isinstance(exc.code, int) else 2
        try:
            with prepare_outputs(args):
                return int(args.func(args) or 0)
        except MocppError as exc:
            return _error(exc)
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", signal.SIGINT)
            print(f"mocpp: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
            return 128 + signum
        except RecursionError:
            return _error("the input is nested too deeply")
        except MemoryError:
            return _error("out of memory")
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            return _error(f"{where}{exc.strerror or exc}")
        except Exception as exc:  # a bug: still one line (the traceback with MOCPP_DEBUG=1)
            if os.environ.get("MOCPP_DEBUG"):
                raise
            first = str(exc).splitlines()[0][:200] if str(exc) else ""
            return _error(f"unexpected {type(exc).__name__}: {first} (MOCPP_DEBUG=1 shows the traceback)")
    finally:
        if process_exit and threading.current_thread() is threading.main_thread():
            for sig in CANCEL_SIGNALS:  # never back to the default (killing) disposition
                signal.signal(sig, signal.SIG_IGN)
        else:
            signals.__exit__(None, None, None)
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        sys.stdout, sys.stderr = saved
