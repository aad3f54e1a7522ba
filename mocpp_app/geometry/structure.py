"""Loading and validating the structure to inspect (bundled by name, or any mesh file trimesh reads)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from mocpp_app.errors import MocppError

ASSETS = Path(__file__).resolve().parents[2] / "assets"
BUNDLED = {"sphere": "sphere.ply", "ssiv": "ssiv.ply", "manifold": "manifold.ply"}
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf")
MAX_UPLOAD_BYTES = 64 * 1024 * 1024  # what a browser may send the workbench
MAX_FILE_BYTES = 2 * 1024**3  # a local mesh file (a 5M-triangle binary STL is 250 MB)

# The file's length unit, in metres: vertices are scaled to metres when the mesh is loaded.
UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "in": 0.0254, "ft": 0.3048}
# Rotations taking the file's up axis to +z (rows: the new x, y, z axes in file coordinates). All are
# proper rotations, so triangle winding (which side is outside) is kept. "y" is the glTF/CAD
# convention: (x, y, z) -> (x, -z, y).
UP_AXES = {
    "z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "-x": ((0, 1, 0), (0, 0, -1), (-1, 0, 0)),
}
# Scale rules (after --units), documented in the README: a longest side over SUSPECT_SIDE metres is
# very likely not metres (a warning names --units); over MAX_SIDE it is refused, as are coordinates
# so far from the origin (relative to the size) that 32-bit rendering and ray casting would blur the
# mesh by more than a thousandth of its size.
SUSPECT_SIDE = 500.0
MAX_SIDE = 1e6
FLOAT32_BLUR = 1e-3


def _merged_ids(vertices: np.ndarray) -> np.ndarray:
    """An id per vertex, equal for vertices that coincide to 8 decimals (trimesh's merge rule)."""
    q = np.round(vertices * 1e8).astype(np.int64)  # |coordinates| < 9e10 m: check_scale comes first
    order = np.lexsort(q.T[::-1])
    sq = q[order]
    new = np.r_[True, np.any(sq[1:] != sq[:-1], axis=1)]
    ids = np.empty(len(vertices), dtype=np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


@dataclass(frozen=True)
class _Topology:
    """What one look at the mesh's edges found (see _topology)."""

    body: np.ndarray  # (F,) body label per face
    closed: np.ndarray  # (B,) bool
    volume: np.ndarray  # (B,) signed volume
    boundary_edges: int  # edges of one face only: the rims of holes and of open scans
    boundary_loops: int  # connected rims (each hole, each open border)
    nonmanifold_edges: int  # edges of three faces or more
    misoriented_edges: int  # edges of two faces that run the same way (inconsistent winding)


def _topology(vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray | None) -> _Topology:
    """Bodies, closedness and edge counts in one sort of the undirected edges. A body is a set of
    faces connected through shared edges; it is closed when every edge of its faces is shared by
    exactly two faces running opposite ways (watertight, consistently wound, manifold). `ids` (a
    vertex id per vertex, _merged_ids) merges coincident vertices first (a triangle soup, as STL
    stores it); None takes the faces as indexed. Memory: a few arrays of 3 x faces integers."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_f = len(faces)
    idx = ids[faces] if ids is not None else faces
    n_v = np.int64(idx.max()) + 1
    a, b = idx.ravel(), np.roll(idx, -1, axis=1).ravel()  # directed edges v0v1, v1v2, v2v0
    del idx
    forward = a < b
    und = np.minimum(a, b) * n_v + np.maximum(a, b)
    del a, b
    order = np.argsort(und, kind="stable")
    su = und[order]
    del und
    same = su[1:] == su[:-1]
    start = np.flatnonzero(np.r_[True, ~same])
    size = np.diff(np.r_[start, len(su)])
    n_forward = np.add.reduceat(forward[order].astype(np.int32), start)
    del forward
    # Faces sharing an edge are one body (chained through every face of a non-manifold edge: such a
    # body is not closed, so flipping, which only touches closed bodies, is the same either way).
    pair = np.flatnonzero(same)
    del same
    f1, f2 = order[pair] // 3, order[pair + 1] // 3
    graph = coo_matrix((np.ones(len(f1), dtype=np.int8), (f1, f2)), shape=(n_f, n_f))
    del f1, f2, pair
    n_bodies, body = connected_components(graph, directed=False)
    del graph
    good = (size == 2) & (n_forward == 1)
    bad_edge = np.empty(3 * n_f, dtype=bool)
    bad_edge[order] = np.repeat(~good, size)
    del order
    bad_face = bad_edge.reshape(-1, 3).any(axis=1)
    del bad_edge
    closed = np.bincount(body, weights=bad_face, minlength=n_bodies) == 0
    rim = su[start[size == 1]]
    loops = 0
    if len(rim):  # rims: components of the graph of boundary edges over their vertices
        lo, hi = rim // n_v, rim % n_v
        verts, inverse = np.unique(np.r_[lo, hi], return_inverse=True)
        rims = coo_matrix(
            (np.ones(len(rim), dtype=np.int8), (inverse[: len(rim)], inverse[len(rim) :])),
            shape=(len(verts), len(verts)),
        )
        loops = int(connected_components(rims, directed=False)[0])
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))  # centred: better precision
    t0, t1, t2 = (vertices[faces[:, k]] - centre for k in range(3))
    signed = np.einsum("ij,ij->i", t0, np.cross(t1, t2)) / 6.0
    del t0, t1, t2
    return _Topology(
        body=body,
        closed=closed,
        volume=np.bincount(body, weights=signed, minlength=n_bodies),
        boundary_edges=int(len(rim)),
        boundary_loops=loops,
        nonmanifold_edges=int((size > 2).sum()),
        misoriented_edges=int(((size == 2) & (n_forward != 1)).sum()),
    )


def _bodies(
    vertices: np.ndarray, faces: np.ndarray, merge: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(body label per face, closed per body, signed volume per body): see _topology."""
    t = _topology(vertices, faces, _merged_ids(vertices) if merge else None)
    return t.body, t.closed, t.volume


def _passes(vertices: np.ndarray, faces: np.ndarray) -> tuple[bool, ...]:
    """The `merge` values to try: as indexed, then merged; a soup (no vertex shared by two faces, as
    STL stores meshes) has no closed body as indexed, so only merged."""
    soup = np.bincount(faces.ravel(), minlength=len(vertices)).max(initial=0) <= 1
    return (True,) if soup else (False, True)


def closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if every body of the mesh is a closed surface wound consistently with outward normals.

    Then a ray from any point outside the bodies enters one through a front face before it can meet
    a back face, so renderers may cull back faces without changing what is seen. Tried on the faces
    as indexed (bodies that touch keep their own vertices) and, failing that, with coincident
    vertices merged (a triangle soup, as STL stores it)."""
    if len(faces) == 0:
        return False
    for merge in _passes(vertices, faces):
        _, closed, volume = _bodies(vertices, faces, merge)
        if closed.all():
            return bool((volume > 0).all())
    return False


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Faces with every closed, consistently wound body of negative signed volume (inside out:
    normals pointing in) reversed, and how many bodies were flipped. Without this, points inside such
    a body count as outside it (free space), and its inner side is what the cameras are said to see.
    Open bodies have no inside and are left as they are."""
    faces, flipped, _, _ = _orient(vertices, faces)
    return faces, flipped


def _orient(
    vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray | None = None
) -> tuple[np.ndarray, int, bool, _Topology]:
    """orient_outward, plus closed_outward of the result (found on the way) and the topology of the
    last pass (merged unless every body was closed as indexed). `ids`: _merged_ids, if known."""
    faces = faces.copy()
    flipped = 0
    topo = None
    for merge in _passes(vertices, faces):
        if merge and ids is None:
            ids = _merged_ids(vertices)
        topo = _topology(vertices, faces, ids if merge else None)
        flip = topo.closed & (topo.volume < 0)
        if flip.any():
            rows = flip[topo.body]
            faces[rows] = faces[rows][:, ::-1]
            flipped += int(flip.sum())
        if topo.closed.all():  # every body settled: merging vertices would find nothing new
            return faces, flipped, bool((np.where(flip, -topo.volume, topo.volume) > 0).all()), topo
    assert topo is not None
    return faces, flipped, False, topo


def duplicate_faces(faces: np.ndarray, ids: np.ndarray) -> int:
    """How many faces have the same three corners (vertex `ids`, any order) as a lower-indexed one."""
    key = np.sort(ids[faces], axis=1)
    n = np.int64(ids.max()) + 1
    packed = np.column_stack((key[:, 0] * n + key[:, 1], key[:, 2]))  # n**2 < 2**63 for n < 3e9
    del key
    order = np.lexsort(packed.T[::-1])
    sp = packed[order]
    return int(np.all(sp[1:] == sp[:-1], axis=1).sum())


# The counts loading reports (Structure.counts), in the order `mocpp info --structure` prints them.
COUNT_LABELS = {
    "zero_area_faces": "zero-area faces (dropped)",
    "unreferenced_vertices": "unreferenced vertices (dropped)",
    "flipped_bodies": "inside-out closed bodies (flipped)",
    "duplicate_faces": "duplicate faces (kept; the lowest index is the one seen)",
    "coincident_vertices": "coincident vertices (welded for the checks, kept in the mesh)",
    "pieces": "loose pieces (bodies)",
    "open_boundary_edges": "open boundary edges",
    "open_boundaries": "open boundaries (holes and open rims)",
    "nonmanifold_edges": "non-manifold edges (three faces or more)",
    "misoriented_edges": "inconsistently wound edges",
}
FIXED = ("zero_area_faces", "unreferenced_vertices", "flipped_bodies")


def counts_line(counts: dict[str, int], label: str) -> str | None:
    """The one warning line for what loading fixed (with the rest it found), or None if it fixed
    nothing."""
    if not any(counts.get(k) for k in FIXED):
        return None
    fixed = {
        "zero_area_faces": ("dropped", "zero-area face", "zero-area faces"),
        "unreferenced_vertices": ("dropped", "unreferenced vertex", "unreferenced vertices"),
        "flipped_bodies": ("flipped", "inside-out closed body", "inside-out closed bodies"),
    }
    said = []
    for k in FIXED:
        if counts.get(k):
            verb, one, many = fixed[k]
            said.append(f"{verb} {counts[k]} {one if counts[k] == 1 else many}")
    found = [
        f"{counts[k]} {COUNT_LABELS[k].split(' (')[0]}"
        for k in ("duplicate_faces", "open_boundary_edges", "open_boundaries", "nonmanifold_edges")
        if counts.get(k)
    ]
    if counts.get("pieces", 0) > 1:
        found.insert(0, f"{counts['pieces']} loose pieces")
    tail = f" (also found: {', '.join(found)})" if found else ""
    return f"warning: {label}: {'; '.join(said)}{tail}; `mocpp info --structure` lists every count"


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Structure:
    """A validated triangle mesh (z up, metres) with the derived quantities the model uses.

    `units` and `up_axis` say how the file was read (scaled from `units` to metres, rotated so that
    its `up_axis` is +z); `sha256` stays the hash of the file's bytes. `notes` are the one-line
    messages about what loading found and did (flipped bodies, a size that looks like mm); `counts`
    what it found and fixed (COUNT_LABELS: zero-area and duplicate faces, loose pieces, holes...)."""

    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    sha256: str
    dropped_degenerate: int = 0
    source: str = ""
    units: str = "m"
    up_axis: str = "z"
    flipped_bodies: int = 0
    notes: tuple[str, ...] = ()
    counts: dict[str, int] = field(default_factory=dict)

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

    # The box is read per evaluated plan (the collision penalty): computed once, read-only.
    @cached_property
    def bounds(self) -> np.ndarray:
        return _read_only(np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)]))

    @cached_property
    def extents(self) -> np.ndarray:
        return _read_only(self.bounds[1] - self.bounds[0])

    @cached_property
    def centre(self) -> np.ndarray:
        """Centre of the bounding box: the horizontal camera faces it."""
        return _read_only(self.bounds.mean(axis=0))

    @cached_property
    def base_z(self) -> float:
        return float(self.bounds[0, 2])

    @cached_property
    def longest_side(self) -> float:
        return float(self.extents.max())

    @property
    def geometry_key(self) -> str:
        """What caches of results on this mesh must be keyed by: the file's hash alone is not enough,
        since the same file read in other units or with another up axis is another geometry."""
        if self.units == "m" and self.up_axis == "z":
            return self.sha256
        return f"{self.sha256}:{self.units}:{self.up_axis}"

    def describe(self) -> dict[str, Any]:
        """The run file's "structure" block (how the file was read: units and up axis included)."""
        return {
            "name": self.name,
            "triangles": self.triangles,
            "area": round(self.area, 4),
            "extents": [round(float(x), 4) for x in self.extents],
            "sha256": self.sha256,
            "units": self.units,
            "up_axis": self.up_axis,
        }


def geometry_key_of(info: Any) -> str:
    """Structure.geometry_key from a run or plan file's "structure" block (sha256, units, up axis)."""
    sha = str((info if isinstance(info, dict) else {}).get("sha256", ""))
    reading = recorded_reading(info)
    if reading == {"units": "m", "up_axis": "z"}:
        return sha
    return f"{sha}:{reading['units']}:{reading['up_axis']}"


def recorded_reading(info: Any) -> dict[str, str]:
    """How a run or plan file says its mesh was read ({"units", "up_axis"}; metres and z up when it
    says nothing valid), so a command reloading that mesh reads it the same way."""
    info = info if isinstance(info, dict) else {}
    units, up = info.get("units"), info.get("up_axis")
    return {"units": units if units in UNITS else "m", "up_axis": up if up in UP_AXES else "z"}


def unit_hint(structure: Structure) -> str | None:
    """The unit the file is probably in when it was read as metres and looks too big for that
    (longest side over SUSPECT_SIDE m): "mm", the CAD default, when that gives a plausible size; else
    None (also when the user named a unit). For the workbench's upload panel and the CLI warning."""
    side = structure.longest_side
    if structure.units != "m" or side <= SUSPECT_SIDE:
        return None
    return "mm" if side * UNITS["mm"] <= SUSPECT_SIDE else None


def _scale_note(structure: Structure, label: str) -> str | None:
    side = structure.longest_side
    if structure.units != "m" or side <= SUSPECT_SIDE:
        return None
    hint = unit_hint(structure)
    if hint is None:
        return f"warning: {label}: longest side {side:.6g} m; if the file is not in metres give --units"
    return (
        f"warning: {label}: longest side {side:.6g} m is very likely not metres; if the file is in"
        f" millimetres give --units {hint} ({side * UNITS[hint]:.6g} m; cm, in and ft also work)"
    )


def check_units(units: str, up_axis: str) -> None:
    if units not in UNITS:
        raise MocppError(f"unknown units {units!r}; use one of {', '.join(UNITS)}")
    if up_axis not in UP_AXES:
        raise MocppError(f"unknown up axis {up_axis!r}; use one of {', '.join(UP_AXES)}")


def check_scale(vertices: np.ndarray, label: str) -> None:
    """Refuse sizes no inspection plan makes sense for (see MAX_SIDE and FLOAT32_BLUR), in one line."""
    side = float(np.ptp(vertices, axis=0).max())
    if side > MAX_SIDE:
        raise MocppError(
            f"{label}: longest side {side:.3g} m is over {MAX_SIDE:.0f} m; if the file is not in metres"
            " give its unit with --units (mm, cm, in, ft)"
        )
    reach = float(np.abs(vertices).max())
    blur = reach * 2.0**-23  # spacing of 32-bit floats at the farthest coordinate
    if blur > FLOAT32_BLUR * side:
        raise MocppError(
            f"{label}: coordinates reach {reach:.3g} m from the origin, {reach / side:.3g} times the"
            f" structure's size, so 32-bit rendering would blur it by {blur:.3g} m; move the mesh near"
            " the origin"
        )


def bundled_names() -> list[str]:
    return list(BUNDLED)


def load_structure(
    name_or_path: str | Path,
    units: str = "m",
    up_axis: str = "z",
    warn: Callable[[str], None] | None = None,
) -> Structure:
    """A bundled structure by name, or a mesh file by path; MocppError with one line on bad input.
    `units` is the file's length unit and `up_axis` its up direction; `warn` receives each note."""
    key = str(name_or_path)
    check_units(units, up_axis)
    if key in BUNDLED:
        path = ASSETS / BUNDLED[key]
        if not path.is_file():
            raise MocppError(f"bundled structure {key!r} is missing its mesh file {path}")
        s = structure_from_bytes(path.read_bytes(), path.name, key, str(path), units, up_axis)
    else:
        path = Path(key)
        if path.suffix.lower() not in MESH_SUFFIXES:
            if not path.exists():
                known = ", ".join(BUNDLED)
                raise MocppError(f"unknown structure {key!r}: give one of {known} or a mesh file path")
            raise MocppError(f"{key}: unsupported mesh type; use one of {', '.join(MESH_SUFFIXES)}")
        if not path.is_file():
            raise MocppError(f"{key}: no such mesh file")
        try:
            size = path.stat().st_size
            if size > MAX_FILE_BYTES:
                raise MocppError(
                    f"{key}: {size} bytes is over the {MAX_FILE_BYTES} byte limit for mesh files"
                )
            data = path.read_bytes()
        except OSError as exc:
            raise MocppError(f"{key}: cannot read mesh file ({exc.strerror})") from None
        s = structure_from_bytes(data, path.name, path.stem, str(path), units, up_axis, MAX_FILE_BYTES)
    for line in s.notes if warn is not None else ():
        warn(line)
    return s


def _single_mesh(scene: trimesh.Scene) -> Any:
    """The scene as one mesh: its only mesh itself when it has one, untransformed (a PLY, STL, OBJ
    of one part: no copy; Scene.to_mesh copies every array twice), else the parts merged."""
    nodes = scene.graph.nodes_geometry
    if len(nodes) == 1:
        transform, name = scene.graph[nodes[0]]
        mesh = scene.geometry.get(name)
        if isinstance(mesh, trimesh.Trimesh) and np.array_equal(transform, np.eye(4)):
            return mesh
    return scene.to_mesh()


def structure_from_bytes(
    data: bytes,
    filename: str,
    name: str | None = None,
    source: str = "",
    units: str = "m",
    up_axis: str = "z",
    max_bytes: int = MAX_UPLOAD_BYTES,
) -> Structure:
    """Parse and validate mesh bytes (an upload, at most `max_bytes`, or a file); a multi-part scene is
    merged into one mesh.

    Vertices are scaled from `units` to metres and rotated so `up_axis` is +z; zero-area triangles
    (and vertices no triangle uses) are dropped; closed bodies wound inside out are flipped."""
    check_units(units, up_axis)
    suffix = Path(filename).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MocppError(f"{filename}: unsupported mesh type; use one of {', '.join(MESH_SUFFIXES)}")
    if len(data) == 0:
        raise MocppError(f"{filename}: the file is empty")
    if len(data) > max_bytes:
        raise MocppError(f"{filename}: {len(data)} bytes is over the {max_bytes} byte limit")
    try:
        loaded = _single_mesh(trimesh.load_scene(io.BytesIO(data), file_type=suffix[1:], process=False))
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
    if units != "m":
        vertices = vertices * UNITS[units]
    if up_axis != "z":
        vertices = vertices @ np.array(UP_AXES[up_axis], dtype=np.float64).T
    if not np.isfinite(vertices).all():
        raise MocppError(f"{filename}: vertex coordinates overflow when scaled to metres")
    t0, t1, t2 = (vertices[faces[:, k]] for k in range(3))  # (F, 3) each: no (F, 3, 3) temporaries
    areas = 0.5 * np.linalg.norm(np.cross(t1 - t0, t2 - t0), axis=1)
    # Zero area relative to the triangle's own size: one huge needle does not make the rest "zero".
    longest_sq = np.maximum.reduce([np.einsum("ij,ij->i", e, e) for e in (t1 - t0, t2 - t1, t0 - t2)])
    del t0, t1, t2
    keep = areas > 1e-12 * np.maximum(1.0, longest_sq)
    del areas, longest_sq
    faces = faces[keep]
    if len(faces) == 0:
        raise MocppError(f"{filename}: every triangle has zero area")
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    unreferenced = int(len(used) - used.sum())
    if unreferenced:  # unused vertices would stretch the bounding box (and the grid)
        remap = np.cumsum(used) - 1
        vertices, faces = vertices[used], remap[faces]
        del remap
    del used
    check_scale(vertices, filename)
    ids = _merged_ids(vertices)
    faces, flipped, outward, topo = _orient(vertices, faces, ids)
    counts = {
        "zero_area_faces": int((~keep).sum()),
        "unreferenced_vertices": unreferenced,
        "flipped_bodies": flipped,
        "duplicate_faces": duplicate_faces(faces, ids),
        "coincident_vertices": int(len(vertices) - (ids.max() + 1)),
        "pieces": int(len(topo.closed)),
        "open_boundary_edges": topo.boundary_edges,
        "open_boundaries": topo.boundary_loops,
        "nonmanifold_edges": topo.nonmanifold_edges,
        "misoriented_edges": topo.misoriented_edges,
    }
    del ids, topo
    s = Structure(
        name=name or Path(filename).stem,
        vertices=vertices,
        faces=faces,
        sha256=hashlib.sha256(data).hexdigest(),
        dropped_degenerate=counts["zero_area_faces"],
        source=source or filename,
        units=units,
        up_axis=up_axis,
        flipped_bodies=flipped,
        counts=counts,
    )
    s.__dict__["closed_outward"] = outward  # the cached property, already known
    notes = [line for line in (counts_line(counts, filename), _scale_note(s, filename)) if line]
    if not notes:
        return s
    out = dataclasses.replace(s, notes=tuple(notes))
    out.__dict__["closed_outward"] = outward
    return out
