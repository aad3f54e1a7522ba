"""Options shared by commands: structure, model settings, planner parameters, output, progress."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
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


def add_settings_options(parser: argparse.ArgumentParser) -> None:
    """One option per ModelSettings field (--pad, --buffer, --volume-scaling, ...), from its metadata."""
    group = parser.add_argument_group("model settings")
    for f in dataclasses.fields(ModelSettings):
        flag = "--" + f.name.replace("_", "-")
        unit = f.metadata.get("unit")
        help_ = f"{f.metadata['help']} (default {f.default}{' ' + unit if unit else ''})"
        if f.type in ("bool", bool):
            group.add_argument(flag, dest=f"set_{f.name}", action=argparse.BooleanOptionalAction, help=help_)
        else:
            kind = int if f.type in ("int", int) else float
            group.add_argument(flag, dest=f"set_{f.name}", type=kind, metavar="X", help=help_)
    group.add_argument(
        "--engine",
        default="auto",
        choices=ENGINE_CHOICES,
        help="coverage engine: raster (OpenGL ID buffers; raster:MODE fixes how frames are marked) or"
        " embree (ray casting)",
    )
    group.add_argument(
        "--workers",
        type=int,
        default=None,
        help="coverage worker processes (default: one per core for embree and for GL on the CPU, each"
        " rendering with one thread; 1 on a GPU)",
    )


def settings_from_args(args: argparse.Namespace) -> ModelSettings:
    given = {
        f.name: getattr(args, f"set_{f.name}")
        for f in dataclasses.fields(ModelSettings)
        if getattr(args, f"set_{f.name}", None) is not None
    }
    return ModelSettings(**given)


def problem_from_args(args: argparse.Namespace, workers: int | None = None):
    """The InspectionProblem the options describe (bundled name or mesh path, settings, engine)."""
    from mocpp_app.coverage.service import default_workers
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem

    structure = load_structure(args.structure)
    if structure.dropped_degenerate:
        note(args, f"dropped {structure.dropped_degenerate} zero-area triangles from {args.structure}")
    n = workers if workers is not None else (args.workers or default_workers(args.engine))
    if n < 1:
        raise MocppError(f"--workers must be at least 1, got {n}")
    return InspectionProblem(structure, settings_from_args(args), engine=args.engine, workers=n)


def add_planner_params(parser: argparse.ArgumentParser, planners: dict[str, type]) -> None:
    """Options from every planner's declared parameters (--pop-size, --generations, ...).

    Parameters with the same name are shared; each option says which planners use it.
    """
    seen: dict[str, tuple[Any, list[str]]] = {}
    for pname, cls in planners.items():
        for p in cls.params:
            seen.setdefault(p.name, (p, []))[1].append(pname)
    group = parser.add_argument_group("planner parameters (declared by each planner)")
    for name, (p, users) in seen.items():
        flag = "--" + name.replace("_", "-")
        rng = f" [{p.low}, {p.high}]" if p.low is not None or p.high is not None else ""
        help_ = f"{p.help}{rng}; default {p.default} ({', '.join(users)})"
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
    """Print JSON to stdout, or write it (atomically) to --out when given."""
    out = getattr(args, "out", None)
    if out:
        from mocpp_app.runs import write_json_atomic

        write_json_atomic(Path(out), data)
    else:
        json.dump(data, sys.stdout)
        sys.stdout.write("\n")


def note(args: argparse.Namespace, message: str) -> None:
    """A line of progress or information on stderr, unless --quiet."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr)
