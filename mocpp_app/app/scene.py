"""The 3D scene: structure mesh, covered-triangle overlay, candidate grid, bounding box, selected plan,
the best-GSD colouring of its triangles, and the vehicle flying it with its cameras' frusta.

Nodes are created once per structure and then updated by assigning handle properties (viser sends
only the changed props), never removed and re-added per selection.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from mocpp_app.geometry.structure import Structure

NEUTRAL = (185, 188, 196)
UNCOVERED = (222, 110, 84)
COVERED = (72, 178, 104)
UNREACHABLE = (128, 96, 200)  # no candidate waypoint sees it: no plan on this grid can
GRID = (90, 140, 230)
PATH = (30, 60, 200)
COLLIDING = (230, 30, 30)
HEADING = (250, 170, 20)
BOX = (120, 120, 120)
VEHICLE = (250, 200, 40)
FRUSTA = ((240, 140, 20), (20, 170, 230), (230, 60, 160), (120, 200, 60))  # camera 1, 2, ...


def camera_wxyz(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """viser's orientation (w, x, y, z) of a camera looking along `forward` with image-up `up`:
    viser's frusta look along their local +z with +y pointing down the image (OpenCV)."""
    from viser import transforms as tf

    f = np.asarray(forward, float) / np.linalg.norm(forward)
    u = np.asarray(up, float) / np.linalg.norm(up)
    right = np.cross(f, u)
    return tf.SO3.from_matrix(np.stack([right, -u, f], axis=1)).wxyz


def box_segments(bounds: np.ndarray) -> np.ndarray:
    """The 12 edges of an axis-aligned box as (12, 2, 3) line segments."""
    lo, hi = np.asarray(bounds, dtype=float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    return np.array([[corners[i], corners[j]] for i, j in pairs])


def path_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive waypoints as (E, 2, 3) segments."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    return np.stack([points[:-1], points[1:]], axis=1)


def heading_arrows(points: np.ndarray, yaw_deg: np.ndarray, length: float) -> np.ndarray:
    """One arrow per edge from its midpoint along the horizontal camera's heading: (E, 2, 3)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    mid = 0.5 * (points[:-1] + points[1:])
    yaw = np.radians(np.asarray(yaw_deg, dtype=float))
    d = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1) * length
    return np.stack([mid, mid + d], axis=1)


class SceneView:
    """Owns the scene nodes of the workbench; every method is safe to call from any thread."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._lock = threading.Lock()
        self._structure: Structure | None = None
        self._mesh = self._overlay = self._grid = self._box = self._unreachable = None
        self._edges = self._waypoints = self._arrows = None
        self._offset_vertices: np.ndarray | None = None
        self._gsd: list = []  # one overlay per best-GSD bin (made when first needed)
        self._covered_shown = False
        self._vehicle = None
        self._frusta: list = []
        self._frusta_key: tuple = ()
        self.vehicle_position: np.ndarray | None = None  # where the vehicle is drawn (tests read it)
        self.rendered_selection: int = 0  # id of the last selection drawn (for tests and latency)
        server.scene.set_up_direction("+z")

    # -- structure and grid ---------------------------------------------------------------------
    def set_structure(self, structure: Structure) -> None:
        """Show a (new) structure: its mesh, an empty covered overlay and its bounding box."""
        with self._lock:
            self._structure = structure
            v = structure.vertices.astype(np.float32)
            f = structure.faces.astype(np.uint32)
            normals = np.asarray(structure.mesh.vertex_normals, dtype=np.float32)
            self._offset_vertices = v + normals * np.float32(1e-3 * max(structure.longest_side, 1e-6))
            self.server.scene.reset()
            self._edges = self._waypoints = self._arrows = self._grid = None
            self._gsd, self._vehicle, self._frusta, self._frusta_key = [], None, [], ()
            self.vehicle_position = None
            self._mesh = self.server.scene.add_mesh_simple(
                "/structure/mesh", v, f, color=NEUTRAL, flat_shading=True, side="double"
            )
            self._overlay = self.server.scene.add_mesh_simple(
                "/structure/covered",
                self._offset_vertices,
                f[:1],
                color=COVERED,
                flat_shading=True,
                side="double",
                visible=False,
            )
            self._unreachable = self.server.scene.add_mesh_simple(
                "/structure/unreachable",
                v + normals * np.float32(2e-3 * max(structure.longest_side, 1e-6)),
                f[:1],
                color=UNREACHABLE,
                flat_shading=True,
                side="double",
                visible=False,
            )
            self._box = self.server.scene.add_line_segments(
                "/structure/bbox",
                box_segments(structure.bounds),
                BOX,
                thickness=1.5,
                thickness_units="screen",
            )

    def set_unreachable(self, reachable: np.ndarray | None) -> None:
        """Colour the triangles no candidate waypoint can see (the third colour), or hide it."""
        with self._lock:
            if self._structure is None or self._unreachable is None:
                return
            mask = None if reachable is None else ~np.asarray(reachable, bool)
            if mask is None or len(mask) != self._structure.triangles or not mask.any():
                self._unreachable.visible = False
                return
            self._unreachable.faces = self._structure.faces[mask].astype(np.uint32)
            self._unreachable.visible = True

    def set_grid(self, points: np.ndarray, spacing: float, visible: bool) -> None:
        with self._lock:
            pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
            if len(pts) == 0:
                pts = np.zeros((1, 3), np.float32)
                visible = False
            size = float(max(spacing, 1e-3) * 0.08)
            if self._grid is None:
                self._grid = self.server.scene.add_point_cloud(
                    "/grid", pts, GRID, point_size=size, point_shape="circle", visible=visible
                )
            else:
                with self.server.atomic():
                    self._grid.points = pts
                    self._grid.colors = np.tile(np.array(GRID, np.uint8), (len(pts), 1))
                    self._grid.point_size = size
                    self._grid.visible = visible

    def set_grid_visible(self, visible: bool) -> None:
        with self._lock:
            if self._grid is not None:
                self._grid.visible = visible

    # -- selected plan ------------------------------------------------------------------------------
    def show_plan(
        self,
        points: np.ndarray,
        yaw_deg: np.ndarray,
        covered: np.ndarray | None,
        edge_collides: np.ndarray | None,
        arrow_length: float,
        selection_id: int = 0,
    ) -> None:
        """Draw a plan's path (edges, waypoints, heading arrows) and colour covered/uncovered faces."""
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        with self._lock:
            if self._structure is None or self._mesh is None:
                return
            with self.server.atomic():
                self._draw_path(pts, np.asarray(yaw_deg, float), edge_collides, arrow_length)
                self._draw_coverage(covered)
            self.server.flush()
            self.rendered_selection = selection_id

    def clear_plan(self) -> None:
        with self._lock, self.server.atomic():
            for h in (self._edges, self._waypoints, self._arrows, self._overlay, *self._gsd):
                if h is not None:
                    h.visible = False
            self._covered_shown = False
            if self._mesh is not None:
                self._mesh.color = NEUTRAL

    def _draw_path(self, pts: np.ndarray, yaw: np.ndarray, collides, arrow_length: float) -> None:
        scene = self.server.scene
        if len(pts) < 2:
            for h in (self._edges, self._arrows):
                if h is not None:
                    h.visible = False
        else:
            segs = path_segments(pts).astype(np.float32)
            colours = np.tile(np.array(PATH, np.uint8), (len(segs), 1))
            if collides is not None and len(collides) == len(segs):
                colours[np.asarray(collides, bool)] = COLLIDING
            seg_colours = np.repeat(colours[:, None, :], 2, axis=1)
            if self._edges is None:
                self._edges = scene.add_line_segments(
                    "/plan/edges", segs, seg_colours, thickness=4.0, thickness_units="screen"
                )
            else:
                self._edges.points = segs
                self._edges.colors = seg_colours
                self._edges.visible = True
            arrows = heading_arrows(pts, yaw, arrow_length).astype(np.float32)
            r = float(arrow_length)
            if self._arrows is None:
                self._arrows = scene.add_arrows(
                    "/plan/headings",
                    arrows,
                    HEADING,
                    shaft_radius=0.06 * r,
                    head_radius=0.2 * r,
                    head_length=0.35 * r,
                )
            else:
                self._arrows.points = arrows
                self._arrows.colors = np.tile(np.array(HEADING, np.uint8), (len(arrows), 1))
                self._arrows.visible = True
        wp_colours = np.tile(np.array((70, 70, 80), np.uint8), (max(len(pts), 1), 1))
        if len(pts):
            wp_colours[0] = (40, 200, 40)
            wp_colours[-1] = (200, 40, 200)
        wps = pts if len(pts) else np.zeros((1, 3), np.float32)
        size = float(arrow_length * 0.35)
        if self._waypoints is None:
            self._waypoints = scene.add_point_cloud(
                "/plan/waypoints", wps, wp_colours, point_size=size, point_shape="circle"
            )
        else:
            self._waypoints.points = wps
            self._waypoints.colors = wp_colours
            self._waypoints.point_size = size
        self._waypoints.visible = bool(len(pts))

    def _draw_coverage(self, covered: np.ndarray | None) -> None:
        assert self._structure is not None and self._mesh is not None and self._overlay is not None
        for h in self._gsd:  # a new plan: its GSD colouring (if asked) comes when measured
            h.visible = False
        if covered is None:
            self._mesh.color = NEUTRAL
            self._overlay.visible = self._covered_shown = False
            return
        mask = np.asarray(covered, bool)
        self._mesh.color = UNCOVERED
        if mask.any():
            self._overlay.faces = self._structure.faces[mask].astype(np.uint32)
            self._overlay.visible = self._covered_shown = True
        else:
            self._overlay.visible = self._covered_shown = False

    # -- best GSD colouring -----------------------------------------------------------------------------
    def show_gsd(self, masks: list[np.ndarray], colours: list[tuple[int, int, int]]) -> None:
        """Colour the covered triangles by GSD bin (one overlay per bin, in place of the covered one)."""
        with self._lock:
            if self._structure is None or self._overlay is None:
                return
            faces = self._structure.faces.astype(np.uint32)
            with self.server.atomic():
                while len(self._gsd) < len(masks):
                    self._gsd.append(
                        self.server.scene.add_mesh_simple(
                            f"/structure/gsd/{len(self._gsd)}",
                            self._offset_vertices,
                            faces[:1],
                            color=COVERED,
                            flat_shading=True,
                            side="double",
                            visible=False,
                        )
                    )
                for i, h in enumerate(self._gsd):
                    mask = masks[i] if i < len(masks) else None
                    if mask is None or len(mask) != len(faces) or not mask.any():
                        h.visible = False
                        continue
                    h.faces = faces[np.asarray(mask, bool)]
                    h.color = tuple(int(c) for c in colours[i])
                    h.visible = True
                self._overlay.visible = False
            self.server.flush()

    def hide_gsd(self) -> None:
        """Back to covered / missed colouring."""
        with self._lock, self.server.atomic():
            for h in self._gsd:
                h.visible = False
            if self._overlay is not None:
                self._overlay.visible = self._covered_shown

    @property
    def gsd_shown(self) -> bool:
        return any(h.visible for h in self._gsd)

    # -- the vehicle --------------------------------------------------------------------------------------
    def show_vehicle(
        self,
        position: np.ndarray,
        orientations: list[np.ndarray],
        lenses: list[tuple[float, float]],
        size: float,
    ) -> None:
        """The vehicle at `position` with one frustum per camera: `orientations` (w, x, y, z) and
        `lenses` (vertical FOV in radians, aspect width / height) per camera; `size` (m) scales both."""
        pos = np.asarray(position, dtype=np.float64)
        key = (tuple((round(f, 6), round(a, 6)) for f, a in lenses), round(float(size), 6))
        with self._lock:
            if self._structure is None:
                return
            scene = self.server.scene
            with self.server.atomic():
                if self._vehicle is None:
                    self._vehicle = scene.add_icosphere(
                        "/vehicle/body", radius=1.0, color=VEHICLE, subdivisions=2, scale=0.35 * size
                    )
                if key != self._frusta_key:
                    for h in self._frusta:
                        h.remove()
                    self._frusta = [
                        scene.add_camera_frustum(
                            f"/vehicle/camera{i}",
                            fov=float(fov),
                            aspect=float(aspect),
                            scale=1.6 * size,
                            thickness=2.5,
                            thickness_units="screen",
                            color=FRUSTA[i % len(FRUSTA)],
                            cast_shadow=False,
                            receive_shadow=False,
                        )
                        for i, (fov, aspect) in enumerate(lenses)
                    ]
                    self._vehicle.scale = 0.35 * size
                    self._frusta_key = key
                self._vehicle.position = tuple(pos)
                self._vehicle.visible = True
                for h, q in zip(self._frusta, orientations):
                    h.position = tuple(pos)
                    h.wxyz = tuple(np.asarray(q, float))
                    h.visible = True
            self.vehicle_position = pos
            self.server.flush()

    def hide_vehicle(self) -> None:
        with self._lock, self.server.atomic():
            for h in (self._vehicle, *self._frusta):
                if h is not None:
                    h.visible = False
            self.vehicle_position = None


def frame_camera(client: viser.ClientHandle, structure: Structure) -> None:
    """Look at the structure from above one corner, at the distance where its bounding sphere
    just fits the narrower of the view's two angles (so it fills the 3D view)."""
    centre = np.asarray(structure.centre, float)
    radius = float(np.linalg.norm(structure.vertices - centre, axis=1).max()) or 1.0
    cam = client.camera
    try:
        vfov, aspect = float(cam.fov), float(cam.aspect)
    except Exception:  # noqa: BLE001 - a client that has not reported its camera yet
        vfov, aspect = np.radians(50.0), 1.0
    # The reported aspect may predate the docked panels' layout: never assume a wider view
    # than the one left between the front panel and the controls.
    aspect = min(aspect, 0.62)
    half = min(vfov / 2, np.arctan(np.tan(vfov / 2) * max(aspect, 0.1)))
    distance = 1.08 * radius / np.sin(max(half, 0.05))
    direction = np.array([0.55, -0.65, 0.5]) / np.linalg.norm([0.55, -0.65, 0.5])
    cam.up_direction = (0.0, 0.0, 1.0)
    cam.position = tuple(centre + direction * distance)
    cam.look_at = tuple(centre)
