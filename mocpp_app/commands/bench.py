"""`mocpp bench NAME`: benchmarks; each module in mocpp_app/bench/ adds one (`register`), and every
benchmark takes `--record` to keep what it printed in docs/benchmarks.md (bench/_record.py)."""

from __future__ import annotations

import importlib
import pkgutil

from mocpp_app import bench
from mocpp_app.bench._record import add_record_option


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: figures and ratios measured in one run")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"mocpp_app.bench.{info.name}").register(bsub)
    for name, parser in bsub.choices.items():
        add_record_option(parser, name)
