"""Shared fixtures: real bundled structures and small-resolution problems (fast, real engines)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
import trimesh

from mocpp_app.geometry.structure import Structure, load_structure, structure_from_bytes
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings


@pytest.fixture(scope="session")
def sphere() -> Structure:
    return load_structure("sphere")


@pytest.fixture(scope="session")
def sphere_problem(sphere) -> InspectionProblem:
    """The sphere at 64x64 px: every model rule as at reference, images small enough for tests."""
    problem = InspectionProblem(sphere, ModelSettings(resolution=64), engine="raster")
    yield problem
    problem.close()


def mesh_structure(mesh: trimesh.Trimesh, name: str = "test") -> Structure:
    """A Structure from an in-memory trimesh, through the same validation as files."""
    return structure_from_bytes(mesh.export(file_type="ply"), f"{name}.ply", name=name)


def plane_mesh(x: float, size: float, cells: int, centre=(0.0, 0.0)) -> trimesh.Trimesh:
    """A square plane at constant x, facing -x, split into cells x cells squares (2 triangles each)."""
    s = np.linspace(-size / 2, size / 2, cells + 1)
    yy, zz = np.meshgrid(s + centre[0], s + centre[1], indexing="ij")
    verts = np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], axis=1)
    idx = np.arange(yy.size).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(verts, faces, process=False)


def wait(cond, timeout: float = 60.0, step: float = 0.02) -> None:
    """Poll `cond` until it holds; fail the test after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(step)
    raise AssertionError("timed out")


@pytest.fixture(autouse=True, scope="module")
def only_the_builtin_planners(request):
    """Planners registered by a test module (test_experiment's tiny planner registers on import, at
    collection) are seen only by that module's tests: every other module, the workbench's planner
    list included, sees mocpp's own planners and nothing else."""
    from mocpp_app.planners import load_planners
    from mocpp_app.planners.base import PLANNERS

    load_planners()
    saved = dict(PLANNERS)
    module = request.module.__name__
    PLANNERS.clear()
    PLANNERS.update(
        {k: v for k, v in saved.items() if v.__module__.startswith("mocpp_app.") or v.__module__ == module}
    )
    yield
    PLANNERS.clear()
    PLANNERS.update(saved)


def free_port() -> int:
    """A TCP port nothing listens on now (for a test's own server)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_workbench(sessions, **options):
    """A real workbench on the sphere at 64 px on a free port, its grid built (tests stop it)."""
    from mocpp_app.app.server import Workbench

    options = {"settings": ModelSettings(resolution=64), "verbose": False, **options}
    wb = Workbench("sphere", port=free_port(), sessions=sessions, **options)
    wait(lambda: wb.state.problem is not None)
    return wb
