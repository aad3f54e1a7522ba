"""`mocpp` command line. Each module in mocpp_app/commands/ adds one subcommand (`register`)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from mocpp_app import __version__, commands
from mocpp_app.errors import MocppError


class OneLineErrorParser(argparse.ArgumentParser):
    """Usage mistakes end like every other bad input: one line on stderr, exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"mocpp: error: {message} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="mocpp", description="Multiobjective inspection planning.")
    parser.add_argument("--version", action="version", version=f"mocpp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name == "common":
            continue
        importlib.import_module(f"mocpp_app.commands.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MocppError as exc:
        print(f"mocpp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mocpp: interrupted", file=sys.stderr)
        return 130
