"""`mocpp bench NAME`: benchmarks; each module in mocpp_app/bench/ adds one (`register`)."""

from __future__ import annotations

import importlib
import pkgutil

from mocpp_app import bench


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: figures and ratios measured in one run")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"mocpp_app.bench.{info.name}").register(bsub)
