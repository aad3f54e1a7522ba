"""`mocpp structures`: the bundled structures, one a line: name, triangles, extents, area."""

from __future__ import annotations

from mocpp_app.geometry.structure import bundled_names, load_structure


def register(sub) -> None:
    p = sub.add_parser("structures", help="list the bundled structures")
    p.set_defaults(func=run)


def run(args) -> int:
    for name in bundled_names():
        s = load_structure(name)
        ext = " ".join(f"{x:.3f}" for x in s.extents)
        print(f"{name} {s.triangles} {ext} {s.area:.3f}")
    return 0
