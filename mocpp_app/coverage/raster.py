"""Main coverage engine: offscreen OpenGL renders of triangle IDs mark a per-triangle bitset on the GPU.

The bitset stays on the GPU across all views of an edge, so only n_faces/8 bytes are read back per
edge. Faces are sorted into spatial chunks (sized for about CHUNK_PIECES pieces each, at most 2.5 m:
a quarter of the default far plane); a view draws only the chunks that can intersect its frustum
between the near and far planes. When every body of the mesh is closed and faces outward (the
bundled structures are), only front faces are drawn: seen from outside, a back face is always behind
a front face (measured 1.5x faster per frame on ssiv and manifold). Otherwise (open meshes: scans,
CAD surfaces) both sides are drawn in one pass with no culling, the nearest fragment wins whatever
its side, as the first hit of a ray does (no depth bias: back faces seen inside folds and hollows of
dense open meshes are real first hits; a bias that let front faces win near-ties cost 0.5 % of the
area agreement with embree on the statue). Duplicate faces follow coverage/ties.py (the lowest
index wins), as in the embree engine. Ways to mark a frame, chosen per mesh (all exact up to depth
ties):

- ``single`` (geometry-heavy meshes): one pass writes gl_PrimitiveID into an R32UI buffer, then a
  compute shader scans the pixel rectangle the drawn chunks can reach and sets the bits.
- ``culled``: the same ID buffer, drawing both sides as two culled passes (front faces, then back
  faces: at an exact depth tie the front face wins). With front faces only it is ``single``.
- ``prepass`` (light meshes, where the frame is pixel-bound): a depth-only pass, then the same
  geometry again with depth test EQUAL and early fragment tests, where each visible fragment sets its
  triangle's bit directly; no ID buffer and no scan (1.6x faster per frame on the sphere), but it
  draws the geometry twice, which costs more than the scan once a frame draws thousands of
  triangles.
- ``readback`` (OpenGL 3.3 core: macOS, old drivers): the ``single`` pass into an integer colour
  attachment (16-bit IDs when they fit), then only the pixel rectangle the drawn chunks can reach is
  read back and numpy marks the IDs found in it. No compute shaders or shader storage; the same
  passes, so back faces, depth ties and the near/far clip behave exactly as in ``single``.

Quality limits (coverage/views.py: max incidence, max GSD) are applied per fragment in every mode, by
programs made on first use (the unlimited programs stay as they are): the vertex shader passes, flat,
the piece's view-space normal scaled by its counting ball's radius over its plane distance (the normal
is a per-vertex attribute: the vertex buffer is a triangle soup); the fragment shader intersects its
pixel's ray with that plane (QUALITY_RULE). ``single``,
``culled`` and ``readback`` write ID 0 (nothing) where the nearest fragment does not count, but its
depth always (it still hides what is behind it); ``prepass`` marks only counting fragments, and
pays for the rule only on pieces the counting ball cuts (SPLIT_VERTEX_SHADER: pieces wholly inside
it are marked by the unlimited shader, pieces wholly outside not at all).
`best_gsd` (compute modes) is the prepass with an atomicMin of the GSD's float bits (positive floats
order as their bits) into a per-piece buffer.

`auto` uses ``prepass`` or ``single`` where OpenGL 4.3 exists and ``readback`` otherwise
(coverage/platform.py decides). moderngl holds the GIL: use one engine per process to use several cores.
"""

from __future__ import annotations

import numpy as np

from mocpp_app.coverage import platform
from mocpp_app.coverage.platform import COMPUTE_GL, READBACK_GL
from mocpp_app.coverage.ties import duplicate_winner
from mocpp_app.coverage.views import CameraViews
from mocpp_app.errors import MocppError

# `invariant`: the depth pre-pass and the marking pass must compute bit-identical depths.
VERTEX_SHADER = """
#version 430
in vec3 in_position;
uniform mat4 mvp;
invariant gl_Position;
void main() { gl_Position = mvp * vec4(in_position, 1.0); }
"""

# The fragment depth is never written: early depth tests keep hidden fragments cheap.
ID_FRAGMENT_SHADER = """
#version 430
uniform uint id_offset;
out uint face_id;
void main() { face_id = uint(gl_PrimitiveID) + id_offset + 1u; }
"""

DEPTH_FRAGMENT_SHADER = """
#version 430
void main() { }
"""

# Runs only for fragments that pass the EQUAL depth test; reading the word first keeps atomics rare.
MARK_FRAGMENT_SHADER = """
#version 430
layout(early_fragment_tests) in;
uniform uint id_offset;
layout(std430, binding = 1) buffer Seen { uint bits[]; };
void main() {
    uint j = uint(gl_PrimitiveID) + id_offset;
    uint m = 1u << (j & 31u);
    if ((bits[j >> 5] & m) == 0u) atomicOr(bits[j >> 5], m);
}
"""

# One invocation scans a 16-pixel row strip and sets a bit only where the ID changes: atomics on the
# same word from every pixel of a large triangle serialise badly (4x slower on llvmpipe). Only the
# pixel rectangle origin..stop that the drawn chunks can reach is scanned (the rest is background).
MARK_SHADER = """
#version 430
layout(local_size_x = 8, local_size_y = 32) in;
layout(r32ui, binding = 0) readonly uniform uimage2D ids;
layout(std430, binding = 1) buffer Seen { uint bits[]; };
uniform ivec2 origin;
uniform ivec2 stop;
void main() {
    int y = origin.y + int(gl_GlobalInvocationID.y);
    int x0 = origin.x + int(gl_GlobalInvocationID.x) * 16;
    if (y >= stop.y) return;
    uint last = 0u;
    for (int x = x0; x < min(x0 + 16, stop.x); ++x) {
        uint id = imageLoad(ids, ivec2(x, y)).r;
        if (id != last && id != 0u) { uint j = id - 1u; atomicOr(bits[j >> 5], 1u << (j & 31u)); }
        last = id;
    }
}
"""
# Quality (coverage/views.py `counts`). On a triangle's plane, at distance d from the eye, a point at
# distance r counts when cos(incidence) = d / r >= cos_max and r x gsd_scale / cos <= max_gsd, i.e.
# r^2 <= d^2 / cos_max^2 and r^2 <= max_gsd x d / gsd_scale: a ball around the eye whose radius rho
# is constant per triangle. The vertex shaders compute rho^2 from the piece's normal (one flat float);
# a fragment gets r^2 from its window position and gl_FragCoord.w = 1 / w (w: the hit point's depth
# along the view axis, which the rasterizer interpolates anyway): the ray through the pixel is
# (s, -1) in view space, so r^2 = w^2 (1 + |s|^2) and the rule is 1 + |s|^2 <= rho^2 (1 / w)^2, no
# division (QUALITY_RULE). Measured on llvmpipe, limits' extra cost per frame, engines alternated in
# one process, median of 4: the view-space normal scaled by rho / d as a flat vec3 and the plane's
# slope in the fragment, 1.166 / 1.153 / 1.157 on the statue / manifold / ssiv; this rule 1.131 /
# 1.147 / 1.134 (same covered sets: tests/test_quality.py). Before that: five flat floats 1.189 /
# 1.156 / 1.164; the window depth 1.14-1.19x on the manifold; interpolating the world position cost
# 30-60 % per frame on the sphere. Applying the rule in the ID-buffer modes' compute scan instead
# (once per pixel, on the unlimited ID pass's winner, the piece's plane from a buffer) cost 1.8-2.6x
# per frame on llvmpipe (ssiv, manifold): per-invocation work there is far dearer than per-fragment.
# inv_cos2 = 1 / cos_max^2 (0: no incidence limit); gsd_ratio = max_gsd / gsd_scale (0: no GSD
# limit); gsd_scale = 1000 x the pixel angle (mm per m); pix_tan = 2 tan(fov/2) / pixels per axis.
# An eye in the plane (d = 0) gets rho = 0 and sees nothing. best_gsd's GSD, r^2 x gsd_scale / d, is
# gsd_scale (1 + |s|^2) / (d (1 / w)^2), with d a second flat float (dropped by the linker from
# every program but best_gsd's).
QUALITY_BALL = """
uniform vec3 eye;
uniform float inv_cos2;
uniform float gsd_ratio;
flat out float rule_r2;
flat out float gsd_d;
float ball(float d) {
    float r2 = 3.0e38;
    if (inv_cos2 > 0.0) r2 = d * d * inv_cos2;
    if (gsd_ratio > 0.0) r2 = min(r2, gsd_ratio * d);
    return r2;
}
void set_rule(float d) {
    rule_r2 = ball(d);
    gsd_d = d;
}
"""
QUALITY_VERTEX_SHADER = (
    """
#version 430
in vec3 in_position;
in vec3 in_normal;
uniform mat4 mvp;
invariant gl_Position;
"""
    + QUALITY_BALL
    + """
void main() {
    set_rule(abs(dot(in_position - eye, in_normal)));
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""
)
# s: the pixel's view-space slope. counts() is the rule; gsd() the pixel's GSD in mm (best_gsd).
QUALITY_RULE = """
uniform vec2 pix_tan;
uniform vec2 tan_half;
uniform float gsd_scale;
flat in float rule_r2;
flat in float gsd_d;
vec2 slope() { return gl_FragCoord.xy * pix_tan - tan_half; }
bool counts() {
    vec2 s = slope();
    float iw = gl_FragCoord.w;
    return 1.0 + dot(s, s) <= rule_r2 * iw * iw;
}
float gsd() {
    vec2 s = slope();
    float iw = gl_FragCoord.w;
    return gsd_scale * (1.0 + dot(s, s)) / max(gsd_d * iw * iw, 1e-30);
}
"""
QUALITY_ID_FRAGMENT_SHADER = (
    """
#version 430
uniform uint id_offset;
out uint face_id;
"""
    + QUALITY_RULE
    + """
void main() { face_id = counts() ? uint(gl_PrimitiveID) + id_offset + 1u : 0u; }
"""
)
QUALITY_MARK_FRAGMENT_SHADER = (
    """
#version 430
layout(early_fragment_tests) in;
uniform uint id_offset;
uniform int want_gsd;
layout(std430, binding = 1) buffer Seen { uint bits[]; };
layout(std430, binding = 2) buffer Best { uint best[]; };
"""
    + QUALITY_RULE
    + """
void main() {
    if (!counts()) return;
    uint j = uint(gl_PrimitiveID) + id_offset;
    uint m = 1u << (j & 31u);
    if ((bits[j >> 5] & m) == 0u) atomicOr(bits[j >> 5], m);
    if (want_gsd != 0) {
        uint g = floatBitsToUint(min(gsd(), 1e30));
        if (g < best[j]) atomicMin(best[j], g);
    }
}
"""
)
# The coverage marking pass of prepass with limits: the rule, no best-GSD buffer (a masked branch is
# still executed on llvmpipe: keeping best_gsd's atomicMin out of it saves 15 % per frame on the sphere).
COUNT_MARK_FRAGMENT_SHADER = (
    """
#version 430
layout(early_fragment_tests) in;
uniform uint id_offset;
layout(std430, binding = 1) buffer Seen { uint bits[]; };
"""
    + QUALITY_RULE
    + """
void main() {
    if (!counts()) return;
    uint j = uint(gl_PrimitiveID) + id_offset;
    uint m = 1u << (j & 31u);
    if ((bits[j >> 5] & m) == 0u) atomicOr(bits[j >> 5], m);
}
"""
)
# The split (RasterEngine quality_split, prepass): per frame every piece falls in one class, from its
# bounding ball (centre c, radius R) against the counting ball (the same rho2 as above, with the plane
# distance taken at c so the three vertices agree): 0, every point counts ((|c - eye| + R)^2 below
# rho2 by a margin); 2, no point counts ((|c - eye| - R)^2 above it by a margin); 1, the rest. The
# marking pass is drawn twice, each draw keeping one class (the others collapse to a point outside
# the clip volume): class 0 with the unlimited marking shader, class 1 with the rule; class 2 is not
# marked (the depth pass drew it: it still hides). Marking is a union, so draw order cannot matter.
# The margin (1e-3 of r^2) is far above the rule's float error (float32 plane distance and slope:
# about 1e-6 of r^2), so the covered set is the per-fragment rule's (tests/test_quality.py
# checks they are identical). Measured on llvmpipe, sphere: +78 % per frame -> +7 %.
# The ID-buffer modes keep the rule on every fragment: splitting their one pass into three draws
# changes which fragment wins an exact depth tie (13 faces on 20 ssiv edges), and a veto pass after
# the unlimited ID pass (EQUAL depth, the winner clears its ID) cost more than it saved (+47 % vs +14 %).
SPLIT_VERTEX_SHADER = (
    """
#version 430
in vec3 in_position;
in vec3 in_normal;
in vec4 in_ball;
uniform mat4 mvp;
uniform int keep;
invariant gl_Position;
"""
    + QUALITY_BALL
    + """
void main() {
    set_rule(abs(dot(in_position - eye, in_normal)));
    float rc = ball(abs(dot(in_ball.xyz - eye, in_normal)));
    float c = distance(in_ball.xyz, eye);
    float hi = c + in_ball.w;
    float lo = c - in_ball.w;
    int cls = hi * hi <= 0.999 * rc ? 0 : ((lo > 0.0 && lo * lo >= 1.001 * rc) ? 2 : 1);
    vec4 p = mvp * vec4(in_position, 1.0);
    gl_Position = (keep & (1 << cls)) != 0 ? p : vec4(2.0, 2.0, 2.0, 1.0);
}
"""
)
QUALITY_VERTEX_SHADER_330 = QUALITY_VERTEX_SHADER.replace("#version 430", "#version 330 core")
QUALITY_ID_FRAGMENT_SHADER_330 = QUALITY_ID_FRAGMENT_SHADER.replace("#version 430", "#version 330 core")
# Meshes with at most this many drawn pieces use the depth pre-pass (measured: sphere, 1344 pieces,
# 7.0 -> 4.4 ms per frame, plan benchmark 99 -> 52 s; ssiv, 25884 pieces, 8.6 -> 10.2 ms with it).
PREPASS_MAX_PIECES = 8192
MODES = ("auto", "single", "culled", "prepass", "readback")
# The readback mode's shaders: the single pass's, as GLSL 3.30 (everything they use exists there).
VERTEX_SHADER_330 = VERTEX_SHADER.replace("#version 430", "#version 330 core")
ID_FRAGMENT_SHADER_330 = ID_FRAGMENT_SHADER.replace("#version 430", "#version 330 core")
# Draw passes as (face culled, polygon offset): front faces, then back faces (culled); every face in
# one pass (single, readback, prepass); or, for closed outward meshes, front faces only (every mode).
SIDES = (("back", (0.0, 0.0)), ("front", (0.0, 0.0)))
BOTH_SIDES = ((None, (0.0, 0.0)),)
FRONT_ONLY = SIDES[:1]
# Chunks hold about this many pieces (measured on the statue, 80k faces: ...).
CHUNK_PIECES = 2048
MAX_CHUNK = 2.5


def create_context(require: int = COMPUTE_GL):
    """A headless OpenGL context (EGL on Linux, WGL on Windows, CGL on macOS; the GPU where there is
    one), at least `require`: 4.3 for the compute modes, 3.3 core for readback."""
    return platform.create_context(require)


def gl_renderer() -> str | None:
    """Name of the GL renderer (e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)' or a GPU's); None without GL."""
    return platform.probe().renderer or None


def gl_available() -> bool:
    """Some raster mode works here (OpenGL 3.3 core or newer)."""
    return platform.probe().version >= READBACK_GL


def software_gl() -> bool:
    """True when GL runs on the CPU (Mesa's llvmpipe/softpipe): then one render thread per process."""
    return platform.probe().software


def perspective(tan_half: float, near: float, far: float, tan_half_v: float | None = None) -> np.ndarray:
    """`tan_half` horizontal; `tan_half_v` vertical (None: the same, a square image)."""
    m = np.zeros((4, 4))
    m[0, 0] = m[1, 1] = 1.0 / tan_half
    if tan_half_v is not None:
        m[1, 1] = 1.0 / tan_half_v
    m[2, 2] = -(far + near) / (far - near)
    m[2, 3] = -2.0 * far * near / (far - near)
    m[3, 2] = -1.0
    return m


def look_at(eye: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    right = np.cross(forward, up)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = right, up, -forward
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def chunk_side(pieces: np.ndarray, longest_side: float) -> float:
    """Side of the cubic chunks: about CHUNK_PIECES pieces each on a surface of the mesh's density
    (a chunk holds about side^2 of surface), at most MAX_CHUNK (a quarter of the default far plane;
    the bundled structures get 2.5 m), at least 1/256 of the longest side (bounded chunk count)."""
    a = 0.5 * np.linalg.norm(np.cross(pieces[:, 1] - pieces[:, 0], pieces[:, 2] - pieces[:, 0]), axis=1)
    side = np.sqrt(max(float(a.sum()), 1e-12) * CHUNK_PIECES / max(len(pieces), 1))
    return float(np.clip(side, float(longest_side) / 256.0, max(MAX_CHUNK, float(longest_side) / 64.0)))


def spatial_chunks(centroids: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Face order grouped by cubic cell of side `size`, and the start offsets of each group."""
    cells = np.floor((centroids - centroids.min(axis=0)) / size).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(inverse.ravel()[order]) != 0])
    return order, starts


class RasterEngine:
    name = "raster"

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        chunk_size: float | None = None,
        max_edge: float = 2.5,
        mode: str = "auto",
        cull_back: bool | None = None,
        quality_split: bool = True,
    ) -> None:
        """`cull_back` None: cull back faces when every body is closed and outward (closed_outward).
        `quality_split` False applies the quality rule on every fragment (the reference the split,
        which gives the same covered sets faster, is tested against)."""
        from mocpp_app.geometry.distance import bisect_to_size
        from mocpp_app.geometry.structure import closed_outward

        if mode not in MODES:
            raise MocppError(f"unknown raster mode {mode!r}; use one of {', '.join(MODES)}")
        if mode == "auto" and platform.probe().version < COMPUTE_GL:
            mode = "readback"  # no compute shaders here (raises below if there is no GL at all)
        self.ctx = create_context(READBACK_GL if mode == "readback" else COMPUTE_GL)
        self.n_faces = len(faces)
        # Long slivers are drawn as pieces of at most `max_edge`: chunks stay compact (culling works)
        # and huge triangles reaching far outside the frustum are not left to the clipper's precision.
        pieces, parent = bisect_to_size(np.asarray(vertices, dtype=np.float64)[faces], max_edge)
        size = chunk_size or chunk_side(pieces, np.ptp(vertices, axis=0).max())
        order, starts = spatial_chunks(pieces.mean(axis=1), size)
        winner = duplicate_winner(vertices, faces)  # the tie rule for duplicate faces (ties.py)
        self.duplicates = 0 if winner is None else int((winner != np.arange(len(faces))).sum())
        # drawing order -> the original triangle ID it counts for
        self.face_of_piece = parent[order] if winner is None else winner[parent[order]]
        self.n_pieces = len(pieces)
        if mode == "auto":
            mode = "prepass" if self.n_pieces <= PREPASS_MAX_PIECES else "single"
        self.mode = mode
        self.cull_back = closed_outward(vertices, faces) if cull_back is None else bool(cull_back)
        if self.cull_back:
            self._passes = FRONT_ONLY
        else:
            self._passes = SIDES if mode == "culled" else BOTH_SIDES
        ends = np.r_[starts[1:], len(pieces)]
        self.chunk_start, self.chunk_count = starts, ends - starts
        sorted_tri = pieces[order]
        chunk_of = np.repeat(np.arange(len(starts)), self.chunk_count)
        lo = np.full((len(starts), 3), np.inf)
        hi = np.full((len(starts), 3), -np.inf)
        np.minimum.at(lo, chunk_of, sorted_tri.min(axis=1))
        np.maximum.at(hi, chunk_of, sorted_tri.max(axis=1))
        self.chunk_centre = 0.5 * (lo + hi)
        self.chunk_radius = 0.5 * np.linalg.norm(hi - lo, axis=1)

        self._vbo = self.ctx.buffer(sorted_tri.astype("f4").tobytes())
        self._sorted_faces = (np.asarray(vertices, dtype=np.float64), np.asarray(faces), parent[order])
        self.quality_split = bool(quality_split)
        self._quality: dict[str, tuple] = {}  # the limited programs, made on first use
        # Readback: 16-bit IDs (half the bytes to read) while piece IDs + 1 fit, else 32-bit.
        self._id_dtype = "u2" if self.n_pieces < 0xFFFF else "u4"
        if self.mode == "readback":
            self._id = self._program(ID_FRAGMENT_SHADER_330, VERTEX_SHADER_330)
            self._seen = np.zeros(self.n_pieces + 1, dtype=bool)  # index 0: background
        elif self.mode != "prepass":
            self._id = self._program(ID_FRAGMENT_SHADER)
            self._mark = self.ctx.compute_shader(MARK_SHADER)
        else:
            self._depth = self._program(DEPTH_FRAGMENT_SHADER)
            self._marking = self._program(MARK_FRAGMENT_SHADER)
        self._bits = self.ctx.buffer(reserve=4 * ((self.n_pieces + 31) // 32 + 1))
        self._targets: dict[tuple[int, int], tuple] = {}  # size -> (ID texture or None, framebuffer)
        self.frames_rendered = 0

    def _program(self, fragment_shader: str, vertex_shader: str = VERTEX_SHADER):
        prog = self.ctx.program(vertex_shader=vertex_shader, fragment_shader=fragment_shader)
        return prog, self.ctx.vertex_array(prog, [(self._vbo, "3f", "in_position")])

    def _quality_attributes(self):
        """Per-vertex buffers the limited programs read (made on first use): each piece's unit face
        normal, and its bounding ball (centre, radius) for the split."""
        if "attributes" not in self._quality:
            vertices, faces, face_of = self._sorted_faces
            tri = vertices[faces[face_of]]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            pieces = np.frombuffer(self._vbo.read(), dtype="f4").reshape(-1, 3, 3).astype(np.float64)
            centre = pieces.mean(axis=1)
            radius = np.linalg.norm(pieces - centre[:, None, :], axis=2).max(axis=1)
            ball = np.c_[centre, radius * (1.0 + 1e-6) + 1e-6]  # float32 rounding stays inside
            self._quality["attributes"] = tuple(
                self.ctx.buffer(np.repeat(a, 3, axis=0).astype("f4").tobytes()) for a in (n, ball)
            )
        return self._quality["attributes"]

    def _quality_program(self, kind: str):
        """A limited program, made on first use: "id" (single, culled, readback) and "mark" (prepass)
        apply the rule on every fragment, "gsd" is best_gsd's marking pass; "split-mark" is the
        prepass's pair of programs for classes 0 and 1 (see SPLIT_VERTEX_SHADER)."""
        if kind in self._quality:
            return self._quality[kind]
        nbo, bbo = self._quality_attributes()
        legacy = self.mode == "readback"
        if kind.startswith("split-"):
            # (fragment shader, the classes it draws as a bit mask): class 2 is never marked
            shaders = ((MARK_FRAGMENT_SHADER, 0b001), (COUNT_MARK_FRAGMENT_SHADER, 0b010))
            out = []
            for fs, keep in shaders:
                prog = self.ctx.program(vertex_shader=SPLIT_VERTEX_SHADER, fragment_shader=fs)
                prog["keep"].value = keep
                attrs = [(self._vbo, "3f", "in_position"), (nbo, "3f", "in_normal"), (bbo, "4f", "in_ball")]
                out.append((prog, self.ctx.vertex_array(prog, attrs)))
            self._quality[kind] = out
        else:
            fs = {"id": QUALITY_ID_FRAGMENT_SHADER, "mark": COUNT_MARK_FRAGMENT_SHADER}.get(
                kind, QUALITY_MARK_FRAGMENT_SHADER
            )
            vs = QUALITY_VERTEX_SHADER
            if legacy:
                vs, fs = QUALITY_VERTEX_SHADER_330, QUALITY_ID_FRAGMENT_SHADER_330
            prog = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
            vao = self.ctx.vertex_array(prog, [(self._vbo, "3f", "in_position"), (nbo, "3f", "in_normal")])
            self._quality[kind] = (prog, vao)
        if kind in ("mark", "gsd", "split-mark") and not hasattr(self, "_depth"):
            self._depth = self._program(DEPTH_FRAGMENT_SHADER)
        return self._quality[kind]

    def _limited_programs(self, group: CameraViews) -> list:
        """The programs that draw (or mark) a limited frame, in order, with the group's uniforms set."""
        marking = self.mode == "prepass"
        if self.quality_split and marking:
            programs = self._quality_program("split-mark")
        else:
            programs = [self._quality_program("mark" if marking else "id")]
        for program in programs:
            self._set_quality(program, group)
        return programs

    @staticmethod
    def _set_quality(program, views: CameraViews, want_gsd: bool = False) -> None:
        """The uniforms of a limited program that stay the same for every pose of `views` (the eye and
        the view rotation are set per frame: _set_pose)."""
        prog = program[0]
        max_inc, max_gsd = views.limits
        scale = 1000.0 * views.camera.pixel_angle
        w, h = views.camera.size
        t = (views.camera.tan_half_fov, views.camera.tan_half_v)
        values = {
            "inv_cos2": float(np.cos(np.radians(max_inc))) ** -2 if max_inc > 0 else 0.0,
            "gsd_ratio": float(max_gsd) / scale,
            "pix_tan": (2.0 * t[0] / w, 2.0 * t[1] / h),
            "tan_half": t,
            "gsd_scale": scale,
            "want_gsd": int(want_gsd),
        }
        for name, value in values.items():
            if name in prog:
                prog[name].value = value

    @staticmethod
    def _set_pose(programs, group: CameraViews, k: int) -> None:
        """The per-frame uniform of limited programs: the eye (the planes' distances from it)."""
        eye = tuple(float(v) for v in group.eyes[k])
        for prog, _ in programs:
            prog["eye"].value = eye

    def _target(self, size: int | tuple[int, int]):
        """Depth (and ID) targets of an image `size` (width, height), or n for n x n."""
        size = (size, size) if isinstance(size, int | np.integer) else tuple(int(v) for v in size)
        if size not in self._targets:
            depth = self.ctx.depth_texture(size)
            if self.mode != "prepass":
                ids = self.ctx.texture(size, 1, dtype=self._id_dtype if self.mode == "readback" else "u4")
                fbo = self.ctx.framebuffer(color_attachments=[ids], depth_attachment=depth)
                self._targets[size] = (ids, fbo)
            else:
                self._targets[size] = (None, self.ctx.framebuffer(depth_attachment=depth))
        return self._targets[size]

    def _depth_target(self, size: tuple[int, int]):
        """A depth-only framebuffer (best_gsd in the ID-buffer modes)."""
        key = ("depth", *size)
        if key not in self._targets:
            self._targets[key] = (None, self.ctx.framebuffer(depth_attachment=self.ctx.depth_texture(size)))
        return self._targets[key]

    def _cull(self, views: CameraViews) -> tuple[np.ndarray, np.ndarray]:
        """For all K poses at once: which chunks can intersect each frustum (K, C) bool, and a pixel
        rectangle (x0, y0, x1, y1) per pose (K, 4) that holds every fragment those chunks can make.

        A chunk is a sphere (centre c, radius r); at view depth z' in [max(z - r, near), min(z + r,
        far)] its points have x' in [x - r, x + r], which bounds x'/z' (and y'/z') from the sphere."""
        cam = views.camera
        v = self.chunk_centre[None, :, :] - views.eyes[:, None, :]  # (K, C, 3)
        r = self.chunk_radius[None, :]
        z = np.einsum("kcj,kj->kc", v, views.forward)
        ok = (z > cam.near - r) & (z < cam.far + r)
        z_lo = np.maximum(z - r, cam.near)
        z_hi = np.maximum(np.minimum(z + r, cam.far), z_lo)
        across = [np.einsum("kcj,kj->kc", v, axis) for axis in (views.right, views.up)]
        axes = ((cam.tan_half_fov, cam.size[0]), (cam.tan_half_v, cam.size[1]))  # (tan half FOV, pixels)
        for u, (t, _) in zip(across, axes):
            ok &= np.abs(u) <= z * t + r * np.sqrt(1.0 + t * t)
        rect = np.empty((len(views), 4), dtype=np.int64)
        for u, (lo_col, hi_col), (t, n) in zip(across, ((0, 2), (1, 3)), axes):
            hi = np.where(u + r >= 0, (u + r) / z_lo, (u + r) / z_hi)
            lo = np.where(u - r <= 0, (u - r) / z_lo, (u - r) / z_hi)
            hi = np.where(ok, hi, -np.inf).max(axis=1, initial=-np.inf)
            lo = np.where(ok, lo, np.inf).min(axis=1, initial=np.inf)
            # NDC -> window pixels, one pixel of margin for rounding (GL computes in float32).
            rect[:, lo_col] = np.clip(np.floor((np.maximum(lo / t, -1.0) + 1.0) * 0.5 * n) - 1, 0, n)
            rect[:, hi_col] = np.clip(np.ceil((np.minimum(hi / t, 1.0) + 1.0) * 0.5 * n) + 1, 0, n)
        return ok, rect

    def visible(self, views: list[CameraViews]) -> np.ndarray:
        # Several engines (contexts) can live in one process: make ours current first.
        with self.ctx:
            return self._visible(views)

    def _visible(self, views: list[CameraViews]) -> np.ndarray:
        import moderngl

        if self.mode == "readback":
            return self._visible_readback(views)
        ctx = self.ctx
        self._bits.clear()
        ctx.enable(moderngl.DEPTH_TEST)
        for group in views:
            cam = group.camera
            ids, fbo = self._target(cam.size)
            proj = perspective(cam.tan_half_fov, cam.near, cam.far, cam.tan_half_v)
            in_view, rects = self._cull(group)
            if group.limited:
                programs = self._limited_programs(group)
            else:
                programs = [self._marking if self.mode == "prepass" else self._id]
            for k, mvp, runs in self._frames(group, proj, in_view):
                fbo.use()
                self._bits.bind_to_storage_buffer(1)
                if group.limited:
                    self._set_pose(programs, group, k)
                if self.mode == "prepass":
                    fbo.clear(depth=1.0)
                    self._draw(self._depth, mvp, runs, self._passes)
                    ctx.depth_func = "=="
                    # Marking is a union over the fragments at the final depth: any order gives the
                    # same set, and storage order joins the chunks in view into fewer draws.
                    self._draw_all(programs, mvp, self._runs(np.flatnonzero(in_view[k])))
                    ctx.depth_func = "<"
                else:
                    fbo.clear(color=(0, 0, 0, 0), depth=1.0)  # ID 0 = background
                    self._draw_all(programs, mvp, runs)
                    ids.bind_to_image(0, read=True, write=False)
                    x0, y0, x1, y1 = (int(c) for c in rects[k])
                    self._mark["origin"].value = (x0, y0)
                    self._mark["stop"].value = (x1, y1)
                    self._mark.run((x1 - x0 + 127) // 128, (y1 - y0 + 31) // 32, 1)
        ctx.memory_barrier()
        bits = np.frombuffer(self._bits.read(), dtype="<u4")
        seen = np.unpackbits(bits.view(np.uint8), bitorder="little")[: self.n_pieces].astype(bool)
        return np.unique(self.face_of_piece[seen]).astype(np.uint32)

    def _visible_readback(self, views: list[CameraViews]) -> np.ndarray:
        """The single pass per frame, then the reachable pixel rectangle read back and its IDs marked
        in a boolean array (a scatter: no sort, no Python loop over pixels). Measured on ssiv at
        1024 px: 0.1 ms to read a 340k-pixel rectangle, 0.14 ms to mark it, 2.5 ms to draw."""
        import moderngl

        seen = self._seen
        seen[:] = False
        self.ctx.enable(moderngl.DEPTH_TEST)
        for group in views:
            cam = group.camera
            _, fbo = self._target(cam.size)
            proj = perspective(cam.tan_half_fov, cam.near, cam.far, cam.tan_half_v)
            in_view, rects = self._cull(group)
            programs = self._limited_programs(group) if group.limited else [self._id]
            for k, mvp, runs in self._frames(group, proj, in_view):
                x0, y0, x1, y1 = (int(c) for c in rects[k])
                if x1 <= x0 or y1 <= y0:
                    continue
                fbo.use()
                fbo.clear(color=(0, 0, 0, 0), depth=1.0)  # ID 0 = background
                if group.limited:
                    self._set_pose(programs, group, k)
                self._draw_all(programs, mvp, runs)
                raw = fbo.read(viewport=(x0, y0, x1 - x0, y1 - y0), components=1, dtype=self._id_dtype)
                image = np.frombuffer(raw, dtype=self._id_dtype)  # native order, as GL writes
                # Only where the ID changes along the rows (as the compute scan): 4x fewer stores.
                seen[image[np.flatnonzero(image[1:] != image[:-1]) + 1]] = True
                seen[image[0]] = True
        return np.unique(self.face_of_piece[seen[1:]]).astype(np.uint32)

    def best_gsd(self, views: list[CameraViews]) -> np.ndarray:
        """(F,) float64: per triangle the smallest GSD (mm) of a counting pixel, inf where none (the
        compute modes: a depth pass, then the counting fragments' atomicMin per piece)."""
        if self.mode == "readback":
            raise MocppError("best_gsd needs OpenGL 4.3 (the raster readback mode has no shader storage)")
        with self.ctx:
            return self._best_gsd(views)

    def _best_gsd(self, views: list[CameraViews]) -> np.ndarray:
        import moderngl

        ctx = self.ctx
        mark = self._quality_program("gsd")
        best = ctx.buffer(np.full(self.n_pieces + 1, 0x7F800000, dtype="<u4").tobytes())  # +inf bits
        passes = FRONT_ONLY if self.cull_back else BOTH_SIDES
        self._bits.clear()
        ctx.enable(moderngl.DEPTH_TEST)
        for group in views:
            cam = group.camera
            _, fbo = self._depth_target(cam.size)
            proj = perspective(cam.tan_half_fov, cam.near, cam.far, cam.tan_half_v)
            in_view, _ = self._cull(group)
            self._set_quality(mark, group, want_gsd=True)
            for k, mvp, runs in self._frames(group, proj, in_view):
                fbo.use()
                self._bits.bind_to_storage_buffer(1)
                best.bind_to_storage_buffer(2)
                self._set_pose([mark], group, k)
                fbo.clear(depth=1.0)
                self._draw(self._depth, mvp, runs, passes)
                ctx.depth_func = "=="
                self._draw(mark, mvp, runs, passes)
                ctx.depth_func = "<"
        ctx.memory_barrier()
        per_piece = np.frombuffer(best.read(), dtype="<u4").view(np.float32)[: self.n_pieces]
        best.release()
        out = np.full(self.n_faces, np.inf)
        np.minimum.at(out, self.face_of_piece, per_piece.astype(np.float64))
        return out

    def _draw_all(self, programs, mvp: bytes, runs) -> None:
        """Each side's pass with every program in turn (one, or the split's classes)."""
        if len(programs) == 1:
            self._draw(programs[0], mvp, runs, self._passes)
            return
        for side in self._passes:
            for program in programs:
                self._draw(program, mvp, runs, (side,))

    def _draw(self, program, mvp: bytes, runs, sides) -> None:
        """Draw the chunk runs once per (culled side, polygon offset); side None culls nothing."""
        import moderngl

        prog, vao = program
        prog["mvp"].write(mvp)
        has_offset = "id_offset" in prog
        for side, offset in sides:
            if side is None:
                self.ctx.disable(moderngl.CULL_FACE)
            else:
                self.ctx.enable(moderngl.CULL_FACE)
                self.ctx.cull_face = side
            self.ctx.polygon_offset = offset
            for start, count in runs:
                if has_offset:
                    prog["id_offset"].value = int(start)
                vao.render(moderngl.TRIANGLES, vertices=3 * int(count), first=3 * int(start))
        self.ctx.polygon_offset = (0.0, 0.0)

    def _frames(self, group: CameraViews, proj: np.ndarray, in_view: np.ndarray):
        """Every pose of `group` counts as a rendered frame; those with chunks in view yield (pose
        index, its MVP matrix as bytes, the draw ranges of those chunks, nearest chunk first).

        Front to back: the early depth test then rejects most hidden fragments before their fragment
        shader runs (measured on llvmpipe, manifold: 4 % less per frame without quality limits, and
        the limits' extra cost per frame 16 % -> 12 %). At an exact depth tie the chunk drawn first
        wins, as before; only which one that is changed (ties have no right answer: coverage/ties.py)."""
        for k in range(len(group)):
            chunks = np.flatnonzero(in_view[k])
            self.frames_rendered += 1
            if len(chunks) == 0:
                continue
            mvp = (proj @ look_at(group.eyes[k], group.forward[k], group.up[k])).T.astype("f4").tobytes()
            centre, radius = self.chunk_centre[chunks], self.chunk_radius[chunks]
            gap = np.linalg.norm(centre - group.eyes[k], axis=1) - radius
            yield k, mvp, self._runs(chunks[np.argsort(gap, kind="stable")])

    def _runs(self, chunks: np.ndarray) -> list[tuple[int, int]]:
        """Draw ranges (start face, face count) of the chunks in the given order, where a chunk that
        directly follows the previous one in storage joins its range."""
        starts = self.chunk_start[chunks]
        counts = self.chunk_count[chunks]
        first = np.r_[0, np.flatnonzero(starts[1:] != starts[:-1] + counts[:-1]) + 1]
        return list(zip(starts[first].tolist(), np.add.reduceat(counts, first).tolist()))

    def close(self) -> None:
        self.ctx.release()
