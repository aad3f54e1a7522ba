"""Loading and validating the structure to inspect (bundled by name, or any mesh file trimesh reads)."""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from mocpp_app.errors import MocppError

ASSETS = Path(__file__).resolve().parents[2] / "assets"
BUNDLED = {"sphere": "sphere.ply", "ssiv": "ssiv.ply", "manifold": "manifold.ply"}
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf")
MAX_UPLOAD_BYTES = 64 * 1024 * 1024


def closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if every body of the mesh is a closed surface wound consistently with outward normals.

    Then a ray from any point outside the bodies enters one through a front face before it can meet
    a back face, so renderers may cull back faces without changing what is seen. Tried on the faces
    as indexed (bodies that touch keep their own vertices) and, failing that, with coincident
    vertices merged (a triangle soup, as STL stores it)."""
    for merge in (False, True):
        mesh = trimesh.Trimesh(vertices, faces, process=merge, validate=False)
        if len(mesh.faces) == 0 or not (mesh.is_watertight and mesh.is_winding_consistent):
            continue
        body = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
        tri = mesh.triangles
        signed_volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
        return bool((np.bincount(body, weights=signed_volume) > 0).all())
    return False


@dataclass(frozen=True, eq=False)
class Structure:
    """A validated triangle mesh (z up, metres) with the derived quantities the model uses."""

    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    sha256: str
    dropped_degenerate: int = 0
    source: str = ""

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @cached_property
    def closed_outward(self) -> bool:
        """Every body closed and wound outward (see closed_outward)."""
        return closed_outward(self.vertices, self.faces)

    @property
    def triangles(self) -> int:
        return len(self.faces)

    @cached_property
    def face_areas(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    @cached_property
    def area(self) -> float:
        return float(self.face_areas.sum())

    @property
    def bounds(self) -> np.ndarray:
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extents(self) -> np.ndarray:
        return np.ptp(self.vertices, axis=0)

    @property
    def centre(self) -> np.ndarray:
        """Centre of the bounding box: the horizontal camera faces it."""
        return self.bounds.mean(axis=0)

    @property
    def base_z(self) -> float:
        return float(self.vertices[:, 2].min())

    @property
    def longest_side(self) -> float:
        return float(self.extents.max())

    def describe(self) -> dict[str, Any]:
        """The run file's "structure" block."""
        return {
            "name": self.name,
            "triangles": self.triangles,
            "area": round(self.area, 4),
            "extents": [round(float(x), 4) for x in self.extents],
            "sha256": self.sha256,
        }


def bundled_names() -> list[str]:
    return list(BUNDLED)


def load_structure(name_or_path: str | Path) -> Structure:
    """A bundled structure by name, or a mesh file by path; MocppError with one line on bad input."""
    key = str(name_or_path)
    if key in BUNDLED:
        path = ASSETS / BUNDLED[key]
        if not path.is_file():
            raise MocppError(f"bundled structure {key!r} is missing its mesh file {path}")
        return structure_from_bytes(path.read_bytes(), path.name, name=key, source=str(path))
    path = Path(key)
    if path.suffix.lower() not in MESH_SUFFIXES:
        if not path.exists():
            known = ", ".join(BUNDLED)
            raise MocppError(f"unknown structure {key!r}: give one of {known} or a mesh file path")
        raise MocppError(f"{key}: unsupported mesh type; use one of {', '.join(MESH_SUFFIXES)}")
    if not path.is_file():
        raise MocppError(f"{key}: no such mesh file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MocppError(f"{key}: cannot read mesh file ({exc.strerror})") from None
    return structure_from_bytes(data, path.name, name=path.stem, source=str(path))


def structure_from_bytes(data: bytes, filename: str, name: str | None = None, source: str = "") -> Structure:
    """Parse and validate mesh bytes (a file or an upload); a multi-part scene is merged into one mesh."""
    suffix = Path(filename).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MocppError(f"{filename}: unsupported mesh type; use one of {', '.join(MESH_SUFFIXES)}")
    if len(data) == 0:
        raise MocppError(f"{filename}: the file is empty")
    if len(data) > MAX_UPLOAD_BYTES:
        raise MocppError(f"{filename}: {len(data)} bytes is over the {MAX_UPLOAD_BYTES} byte limit")
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix[1:], force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        msg = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise MocppError(f"{filename}: unreadable mesh ({msg})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise MocppError(f"{filename}: contains no triangle mesh")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0 or len(vertices) == 0:
        raise MocppError(f"{filename}: no triangles could be read (not a mesh, or a mesh without faces)")
    if not np.isfinite(vertices).all():
        raise MocppError(f"{filename}: the mesh has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MocppError(f"{filename}: faces refer to vertices that do not exist")
    tri = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = areas > 1e-12 * max(1.0, float(np.ptp(vertices, axis=0).max()) ** 2)
    faces = faces[keep]
    if len(faces) == 0:
        raise MocppError(f"{filename}: every triangle has zero area")
    return Structure(
        name=name or Path(filename).stem,
        vertices=vertices,
        faces=faces,
        sha256=hashlib.sha256(data).hexdigest(),
        dropped_degenerate=int((~keep).sum()),
        source=source or filename,
    )
