"""`mocpp structures`: the bundled structures, one a line: name, triangles, extents, area.

The column header goes to stderr (unless --quiet), so scripts reading stdout get data lines only.
"""

from __future__ import annotations

import sys

from mocpp_app.geometry.structure import bundled_names, load_structure


def register(sub) -> None:
    p = sub.add_parser("structures", help="list the bundled structures")
    p.add_argument("--quiet", action="store_true", help="no column header on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    if not args.quiet:
        print("name triangles extent_x_m extent_y_m extent_z_m area_m2", file=sys.stderr)
    for name in bundled_names():
        s = load_structure(name)
        ext = " ".join(f"{x:.3f}" for x in s.extents)
        print(f"{name} {s.triangles} {ext} {s.area:.3f}")
    return 0
