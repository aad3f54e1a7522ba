"""Build the test structures for the inspection planner and write them as binary PLY.

Run with ``python assets/make_structures.py [NAME ...]`` (all of them without names). The script is
fully deterministic (no randomness, but for make_photoscan's seeded noise).
Units are metres, z is up, every structure stands on z = 0 and is centred at x = y = 0.

* ``sphere.ply``   - UV sphere, radius 10 m, exactly 960 triangles.
* ``ssiv.ply``     - subsea isolation valve stand-in, about 4 x 3.2 x 2.6 m.
* ``manifold.ply`` - subsea manifold, about 117 x 17 x 11 m.
* ``statue.ply``   - dense, compact, open statue-like relief, about 2.6 x 2.6 x 3.2 m, 80,128 triangles.
* ``make_scan(n)`` - a photogrammetry-scale open scan (>= 2M triangles), not written here: the
  benchmarks build it when they need it (``mocpp bench coverage --scan N``).
* ``make_photoscan(n)`` - a photogrammetry-like scan (y up, noisy, holes, many pieces), not written
  here either (``mocpp bench dense``); its noise comes from a seeded generator.

Parts are simply concatenated (no booleans), so they overlap and touch each other. That is on purpose:
the planner must cope with surfaces no outside camera can see (plate undersides on the seabed, pipe
bores, faces pressed against each other).
"""

from pathlib import Path

import numpy as np
import trimesh

OUT_DIR = Path(__file__).resolve().parent
X, Y, Z = np.eye(3)


# ----------------------------------------------------------------------------------------------------------
# primitive parts
# ----------------------------------------------------------------------------------------------------------
def box(lo, hi):
    """Axis-aligned box between the corners ``lo`` and ``hi``."""
    return trimesh.creation.box(bounds=[lo, hi])


def beam(p0, p1, width):
    """Square beam of side ``width`` whose centre line runs from ``p0`` to ``p1`` (any direction)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    transform = trimesh.geometry.align_vectors(X, axis)
    transform[:3, 3] = (p0 + p1) / 2
    return trimesh.creation.box(extents=[np.linalg.norm(axis), width, width], transform=transform)


def pipe(p0, p1, r_out, r_in, sections):
    """Hollow pipe (annulus) from ``p0`` to ``p1``; its bore is an inner surface that is hard to see."""
    return trimesh.creation.annulus(r_min=r_in, r_max=r_out, segment=[p0, p1], sections=sections)


def rod(p0, p1, radius, sections):
    """Solid cylinder from ``p0`` to ``p1``."""
    return trimesh.creation.cylinder(radius=radius, segment=[p0, p1], sections=sections)


def flange(centre, axis, thickness, r_out, r_in, sections):
    """Flange ring of the given thickness centred at ``centre`` with its normal along ``axis``."""
    centre, axis = np.asarray(centre, float), np.asarray(axis, float)
    half = axis / np.linalg.norm(axis) * thickness / 2
    return pipe(centre - half, centre + half, r_out, r_in, sections)


def ball(centre, radius, count):
    """UV sphere (trimesh ``count`` = [latitude points, longitude sections / 2])."""
    return trimesh.creation.uv_sphere(radius=radius, count=count).apply_translation(centre)


def bolt_circle(centre, axis, pitch_radius, n_bolts, length, bolt_radius, sections):
    """``n_bolts`` studs parallel to ``axis`` on a circle, e.g. through a pair of mating flanges."""
    centre, axis = np.asarray(centre, float), np.asarray(axis, float) / np.linalg.norm(axis)
    u = np.cross(axis, Z if abs(axis[2]) < 0.9 else X)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    bolts = []
    for angle in np.arange(n_bolts) * 2 * np.pi / n_bolts + np.pi / n_bolts:
        c = centre + pitch_radius * (np.cos(angle) * u + np.sin(angle) * v)
        bolts.append(rod(c - axis * length / 2, c + axis * length / 2, bolt_radius, sections))
    return bolts


def finish(parts):
    """Concatenate parts, drop degenerate faces and put the lowest point at z = 0, centred in x, y."""
    mesh = trimesh.util.concatenate(parts)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


# ----------------------------------------------------------------------------------------------------------
# sphere
# ----------------------------------------------------------------------------------------------------------
def make_sphere(radius=10.0, segments=32, rings=16):
    """UV sphere with ``segments`` x ``rings`` -> 2 * segments * (rings - 1) = 960 triangles.

    ``trimesh.creation.uv_sphere`` always uses an even number of latitude points (no equator ring), so the
    profile is revolved directly; with 17 points the equator is a vertex ring and the extents are exact.
    """
    theta = np.linspace(0.0, np.pi, rings + 1)
    profile = np.column_stack((np.sin(theta), -np.cos(theta))) * radius
    return finish([trimesh.creation.revolve(profile, sections=segments)])


# ----------------------------------------------------------------------------------------------------------
# SSIV (subsea isolation valve), about 4 x 3.2 x 2.6 m
# ----------------------------------------------------------------------------------------------------------
SSIV_SECTIONS = 128
PLATE_TOP = 0.08
PIPE_Z, PIPE_R, PIPE_BORE = 1.2, 0.2, 0.17


def ssiv_frame(half_x=2.0, half_y=1.6, top=2.6, w=0.12):
    """Base plate on the seabed plus a protective frame of box beams around the valve."""
    parts = [box([-half_x, -half_y, 0.0], [half_x, half_y, PLATE_TOP])]  # underside hidden on z = 0
    ix, iy = half_x - w, half_y - w
    for sx in (-1, 1):
        x0, x1 = sorted((sx * ix, sx * half_x))
        for sy in (-1, 1):  # corner posts standing on the plate
            y0, y1 = sorted((sy * iy, sy * half_y))
            parts.append(box([x0, y0, PLATE_TOP], [x1, y1, top]))
        for z0 in (PLATE_TOP, top - w):  # end rails (bottom and top), the pipes pass between them
            parts.append(box([x0, -iy, z0], [x1, iy, z0 + w]))
    for sy in (-1, 1):
        y0, y1 = sorted((sy * iy, sy * half_y))
        for z0 in (PLATE_TOP, 1.5, top - w):  # side rails: bottom, middle, top
            parts.append(box([-ix, y0, z0], [ix, y1, z0 + w]))
    for x0 in (-0.6, 0.6):  # lifting beams across the top
        parts.append(box([x0 - w / 2, -iy, top - w], [x0 + w / 2, iy, top]))
    return parts


def ssiv_body(radius=0.7):
    """Spherical valve body pressed into a support block standing on the base plate."""
    block = box([-0.5, -0.5, PLATE_TOP], [0.5, 0.5, PIPE_Z - radius + 0.05])
    return [block, ball([0.0, 0.0, PIPE_Z], radius, count=[40, SSIV_SECTIONS // 2])]


def ssiv_actuator(z_base=1.8):
    """Bonnet, actuator cylinder, cap and position indicator on top of the body."""
    s = SSIV_SECTIONS
    return [
        rod([0, 0, z_base], [0, 0, 2.0], 0.3, s),  # bonnet neck, partly inside the body
        rod([0, 0, 1.95], [0, 0, 2.03], 0.42, s),  # bonnet flange
        rod([0, 0, 2.03], [0, 0, 2.33], 0.35, s),  # actuator
        rod([0, 0, 2.33], [0, 0, 2.38], 0.38, s),  # cap
        rod([0, 0, 2.38], [0, 0, 2.46], 0.08, s),  # position indicator
    ]


def ssiv_spool(sign):
    """Flanged, hollow pipe spool leaving the body along +x (sign = 1) or -x (sign = -1)."""
    s = SSIV_SECTIONS
    at = lambda x: [sign * x, 0.0, PIPE_Z]  # noqa: E731
    axis = sign * X
    x0, x1 = sorted((sign * 1.1, sign * 1.3))
    parts = [
        pipe(at(0.4), at(1.56), PIPE_R, PIPE_BORE, s),  # starts inside the body
        flange(at(0.65), axis, 0.1, 0.32, PIPE_BORE, s),  # hub flange, partly buried in the body
        flange(at(1.53), axis, 0.06, 0.34, PIPE_BORE, s),  # mating flange pair, faces pressed together
        flange(at(1.59), axis, 0.06, 0.34, PIPE_BORE, s),
        pipe(at(1.56), at(1.93), PIPE_R, PIPE_BORE, s),  # short stub
        flange(at(1.91), axis, 0.08, 0.34, PIPE_BORE, s),  # end flange
        box([x0, -0.15, PLATE_TOP], [x1, 0.15, PIPE_Z - PIPE_R + 0.02]),  # pipe support, pressed against it
    ]
    parts += bolt_circle(at(1.56), axis, 0.28, 8, 0.18, 0.02, 12)
    return parts


def make_ssiv():
    return finish(ssiv_frame() + ssiv_body() + ssiv_actuator() + ssiv_spool(1) + ssiv_spool(-1))


# ----------------------------------------------------------------------------------------------------------
# manifold, about 117 x 17 x 11 m
# ----------------------------------------------------------------------------------------------------------
MUD_TOP = 0.4
HEADER_Y, HEADER_Z, HEADER_R, HEADER_BORE = (-4.0, 0.0, 4.0), 2.5, 0.5, 0.42
HEADER_SECTIONS, BRANCH_SECTIONS = 64, 40
BRANCH_R, BRANCH_BORE = 0.25, 0.2


def mudmats():
    """Three flat mudmats on the seabed; their undersides on z = 0 are hidden."""
    return [box([x0, -8.5, 0.0], [x1, 8.5, MUD_TOP]) for x0, x1 in ((-58.5, -20.5), (-19, 19), (20.5, 58.5))]


def manifold_frame(half_x=57.5, half_y=8.5, top=11.0, w=0.5, n_bays=12):
    """Protective frame: longitudinal chords, uprights, cross members, a roof beam and side diagonals."""
    stations = np.linspace(-half_x + w / 2, half_x - w / 2, n_bays + 1)
    iy = half_y - w
    parts = []
    for sy in (-1, 1):
        y0, y1 = sorted((sy * iy, sy * half_y))
        for z0 in (MUD_TOP, 5.5, top - w):  # chords along the full length
            parts.append(box([-half_x, y0, z0], [half_x, y1, z0 + w]))
        for x in stations:  # uprights standing on the mudmats
            parts.append(box([x - w / 2, y0, MUD_TOP + w], [x + w / 2, y1, top - w]))
        yc = sy * (half_y - w / 2)
        for i, (xa, xb) in enumerate(zip(stations[:-1], stations[1:])):  # alternating side diagonals
            for za, zb in ((MUD_TOP + w, 5.5), (6.0, top - w)):  # lower and upper panel
                za, zb = (za, zb) if i % 2 == 0 else (zb, za)
                parts.append(beam([xa, yc, za], [xb, yc, zb], w * 0.6))
    for x in stations:  # cross members at the bottom and at the top
        for z0 in (MUD_TOP, top - w):
            parts.append(box([x - w / 2, -iy, z0], [x + w / 2, iy, z0 + w]))
    parts.append(box([-half_x + w, -w / 2, top - w], [half_x - w, w / 2, top]))  # roof beam
    return parts


def header(y, joints=(-42.0, -14.0, 14.0, 42.0), end=56.0):
    """Hollow header along x made of spools joined by pressed-together flange pairs, on support blocks."""
    s, t = HEADER_SECTIONS, 0.15
    at = lambda x: [x, y, HEADER_Z]  # noqa: E731
    stations = [-end, *joints, end]
    parts = [pipe(at(a), at(b), HEADER_R, HEADER_BORE, s) for a, b in zip(stations[:-1], stations[1:])]
    for x in joints:
        parts += [flange(at(x + d), X, t, 0.8, HEADER_BORE, s) for d in (-t / 2, t / 2)]  # pressed pair
    parts += [flange(at(sx * (end - t / 2)), X, t, 0.8, HEADER_BORE, s) for sx in (-1, 1)]
    for x in (-52.0, -28.0, -10.0, 10.0, 28.0, 52.0):  # supports from mudmat to header
        parts.append(box([x - 0.4, y - 0.3, MUD_TOP], [x + 0.4, y + 0.3, HEADER_Z - HEADER_R + 0.05]))
    return parts


def branch(x, y, z_top, y_end):
    """Riser from a header with a valve block between two flanges, an elbow and a sideways run to a hub."""
    s = BRANCH_SECTIONS
    r, bore = BRANCH_R, BRANCH_BORE
    parts = [
        pipe([x, y, HEADER_Z], [x, y, 3.6], r, bore, s),  # tee stub starts inside the header
        flange([x, y, 3.65], Z, 0.1, 0.45, bore, s),  # flange pressed against the valve block
        box([x - 0.5, y - 0.5, 3.7], [x + 0.5, y + 0.5, 4.7]),  # valve block
        flange([x, y, 4.75], Z, 0.1, 0.45, bore, s),
        rod([x + 0.5, y, 4.2], [x + 1.0, y, 4.2], 0.3, s),  # valve actuator on the block face
        rod([x + 1.0, y, 4.2], [x + 1.08, y, 4.2], 0.35, s),  # actuator cap
        pipe([x, y, 4.8], [x, y, z_top], r, bore, s),  # upper riser
        ball([x, y, z_top], r, count=[10, 16]),  # elbow
        pipe([x, y, z_top], [x, y_end, z_top], r, bore, s),  # sideways run
        flange([x, y_end, z_top], Y, 0.15, 0.5, bore, s),  # connection hub
    ]
    return parts


def make_manifold():
    parts = mudmats() + manifold_frame()
    branch_x = (-49.0, -35.0, -21.0, -7.0, 7.0, 21.0, 35.0, 49.0)
    for k, y in enumerate(HEADER_Y):
        parts += header(y)
        z_top = 7.0 + k  # runs of different headers at different heights
        for i, x0 in enumerate(branch_x):
            side = np.sign(y) if y != 0 else (-1.0) ** i
            parts += branch(x0 + 1.5 * (k - 1), y, z_top, side * 7.2)
    return finish(parts)


# ----------------------------------------------------------------------------------------------------------
# dense, open meshes: a statue-like relief (bundled) and a photogrammetry-scale scan (made at bench time)
# ----------------------------------------------------------------------------------------------------------
def relief_dome(n_around, n_rows, radius, height, detail, seed_phase=0.0):
    """An open, dome-topped surface of revolution (no bottom: open like a scan), its radius and height
    displaced by sums of sines, so it folds over itself (overhangs, hollows that hide other parts).

    ``n_around`` x ``n_rows`` vertex grid plus one pole: 2 * n_around * (n_rows - 1) + n_around
    triangles, all vectorised (a 5M-triangle mesh builds in seconds). ``detail`` scales the bump size;
    ``seed_phase`` shifts every sine (a different but equally deterministic surface)."""
    u = np.arange(n_around) * (2 * np.pi / n_around)
    v = np.linspace(0.0, 1.0, n_rows + 1)[:-1]  # the last row (v = 1) is the pole
    uu, vv = np.meshgrid(u, v)  # (n_rows, n_around)
    ph = seed_phase
    bumps = (
        0.18 * np.sin(3 * uu + 5 * np.pi * vv + ph)
        + 0.10 * np.sin(7 * uu - 9 * np.pi * vv + 2 * ph)
        + 0.05 * np.sin(17 * uu + 23 * np.pi * vv + 3 * ph) * np.cos(11 * uu)
        + 0.025 * np.sin(41 * uu + 53 * np.pi * vv) * np.sin(29 * np.pi * vv + ph)
    ) * detail
    neck = 1.0 - 0.35 * np.exp(-(((vv - 0.62) / 0.08) ** 2))  # a waist: the part above overhangs it
    r = radius * np.sin(np.pi / 2 * (1.0 - vv) + 0.25 * vv) ** 0.6 * neck * (1.0 + bumps)
    z = height * (vv + 0.04 * np.sin(5 * uu + 13 * np.pi * vv + ph) * detail * np.sin(np.pi * vv))
    verts = np.column_stack((r.ravel() * np.cos(uu.ravel()), r.ravel() * np.sin(uu.ravel()), z.ravel()))
    verts = np.vstack((verts, [[0.0, 0.0, height]]))
    i = np.arange(n_rows - 1)[:, None] * n_around
    j = np.arange(n_around)[None, :]
    a, b = i + j, i + (j + 1) % n_around
    c, d = a + n_around, b + n_around
    quads = np.concatenate((np.stack((a, b, d), -1).reshape(-1, 3), np.stack((a, d, c), -1).reshape(-1, 3)))
    top = (n_rows - 1) * n_around
    ring = j.ravel()
    cap = np.column_stack((top + ring, top + (ring + 1) % n_around, np.full(n_around, len(verts) - 1)))
    return trimesh.Trimesh(verts, np.vstack((quads, cap)), process=False)


def make_statue():
    """Statue-like relief, about 2.6 x 2.6 x 3.2 m, 80,128 triangles, open at the bottom: dense and
    compact (every view within the far plane sees all of it), drawn on both sides."""
    return finish([relief_dome(256, 157, 1.1, 3.2, 1.0)])


def make_scan(triangles=2_000_000):
    """Photogrammetry-scale scan: a folded mound about 40 x 40 x 14 m with about `triangles` triangles
    (at least 2M for the benchmarks), open at the bottom. Not committed: made when a bench needs it."""
    n_around = int(round(np.sqrt(triangles / 2.0)))
    n_rows = max(3, int(round((triangles - n_around) / (2 * n_around))) + 1)
    return finish([relief_dome(n_around, n_rows, 20.0, 14.0, 0.6, seed_phase=0.7)])


def _noisy_rock(rng, centre, radii, subdivisions):
    """A lumpy ellipsoid (a boulder as a scan sees it): an icosphere scaled and jittered."""
    rock = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = rock.vertices * radii * (1.0 + 0.12 * rng.standard_normal((len(rock.vertices), 1)))
    return trimesh.Trimesh(v + centre, rock.faces, process=False)


def make_photoscan(triangles=2_000_000, seed=19):
    """A photogrammetry-like scan of about `triangles` triangles (at least 2M for the benchmarks), as
    RealityCapture or Metashape export one: y up (load with ``--up-axis y``), noisy (every vertex
    jittered by about 1 cm), open (no bottom, holes where the cameras saw nothing), many pieces (a
    ground patch cut around a folded mound, boulders sunk into it, small floaters above the surface).
    About 64 x 64 x 14 m. Deterministic: a seeded generator. Not committed: made when a bench needs it
    (``mocpp bench dense``)."""
    rng = np.random.default_rng(seed)
    # About 74% mound, 18% ground (22% before its cut), 8% boulders, the rest floaters.
    n_around = int(round(np.sqrt(0.76 * triangles / 2.0)))
    n_rows = max(3, int(round((0.76 * triangles - n_around) / (2 * n_around))) + 1)
    mound = relief_dome(n_around, n_rows, 20.0, 14.0, 0.6, seed_phase=0.7)
    mv, mf = np.asarray(mound.vertices), np.asarray(mound.faces)
    # Holes: faces whose centroid falls in a few discs on the mound's flanks are gone.
    centroid = mv[mf].mean(axis=1)
    holes = [(0.6, 5.0, 1.5), (2.4, 9.0, 1.0), (4.1, 3.0, 2.0), (5.3, 11.5, 0.8)]  # (angle, z, radius)
    keep = np.ones(len(mf), dtype=bool)
    for angle, z, radius in holes:
        d = ((np.arctan2(centroid[:, 1], centroid[:, 0]) - angle + np.pi) % (2 * np.pi) - np.pi) * 18.0
        keep &= np.hypot(d, centroid[:, 2] - z) > radius
    mound = trimesh.Trimesh(mv, mf[keep], process=False)
    # Ground: a gently undulating heightfield, cut inside the mound's foot (the two overlap there).
    side = int(round(np.sqrt(0.22 * triangles / 2.0)))
    g = np.linspace(-32.0, 32.0, side + 1)
    gx, gy = np.meshgrid(g, g)
    gz = 0.15 * np.sin(gx / 5.0) * np.cos(gy / 7.0) - 0.05
    gv = np.column_stack((gx.ravel(), gy.ravel(), gz.ravel()))
    i = (np.arange(side)[:, None] * (side + 1) + np.arange(side)[None, :]).ravel()
    gf = np.concatenate(
        (np.column_stack((i, i + 1, i + side + 2)), np.column_stack((i, i + side + 2, i + side + 1)))
    )
    gc = gv[gf].mean(axis=1)
    ground = trimesh.Trimesh(gv, gf[np.hypot(gc[:, 0], gc[:, 1]) > 15.0], process=False)
    # Boulders around the mound, half sunk in the ground.
    n_rocks = max(1, int(0.08 * triangles / 5120))
    angle = rng.uniform(0, 2 * np.pi, n_rocks)
    dist = rng.uniform(23.0, 30.0, n_rocks)
    rocks = [
        _noisy_rock(rng, [d * np.cos(a), d * np.sin(a), 0.0], rng.uniform(0.4, 1.5, 3), 4)
        for a, d in zip(angle, dist)
    ]
    # Floaters: small blobs hovering 0.3-1 m off the mound (reconstruction noise in the air).
    n_float = max(1, int(0.02 * triangles / 320))
    at = mound.vertices[rng.integers(0, len(mound.vertices), n_float)]
    out = at * (1.0 + rng.uniform(0.02, 0.05, (n_float, 1)))
    floaters = [_noisy_rock(rng, c, rng.uniform(0.05, 0.2, 3), 2) for c in out]
    mesh = trimesh.util.concatenate([mound, ground, *rocks, *floaters])
    v = np.asarray(mesh.vertices) + 0.01 * rng.standard_normal((len(mesh.vertices), 3))
    v[:, 2] -= v[:, 2].min()
    return trimesh.Trimesh(v[:, [0, 2, 1]] * [1.0, 1.0, -1.0], mesh.faces, process=False)  # z up -> y up


# ----------------------------------------------------------------------------------------------------------
# checks and output
# ----------------------------------------------------------------------------------------------------------
STRUCTURES = {
    # name: (builder, (min triangles, max triangles), target extents, relative extent tolerance)
    "sphere": (make_sphere, (960, 960), (20.0, 20.0, 20.0), 0.01),
    "ssiv": (make_ssiv, (20_000, 30_000), (4.0, 3.2, 2.6), 0.10),
    "manifold": (make_manifold, (80_000, 100_000), (117.0, 17.0, 11.0), 0.10),
    "statue": (make_statue, (80_128, 80_128), (2.83, 2.85, 3.2), 0.02),
}


def check(name, mesh, n_range, target, tol):
    n = len(mesh.faces)
    assert n_range[0] <= n <= n_range[1], f"{name}: {n} triangles not in {n_range}"
    assert np.allclose(mesh.extents, target, rtol=tol, atol=0), f"{name}: extents {mesh.extents} vs {target}"
    assert mesh.bounds[0][2] == 0.0, f"{name}: min z = {mesh.bounds[0][2]}"
    assert np.allclose(mesh.bounds.mean(axis=0)[:2], 0.0, atol=1e-9), f"{name}: not centred in x, y"
    assert mesh.area_faces.min() > 0.0, f"{name}: degenerate triangles"


def embree_check(meshes):
    """Optional: the meshes load into an embree scene and a downward ray hits each of them."""
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError:
        print("embreex not available, skipping embree check")
        return
    for name, mesh in meshes.items():
        scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene, mesh.triangles.astype(np.float32))
        top = mesh.bounds[1][2] + 1.0
        origins = np.array([[0.0, 0.0, top], [0.3, 0.2, top]], dtype=np.float32)
        directions = np.array([[0.0, 0.0, -1.0]] * 2, dtype=np.float32)
        hits = scene.run(origins, directions)
        assert (hits >= 0).all(), f"{name}: embree rays missed"
    print("embree check ok")


def main(names=None):
    """Build and write every structure, or only those named on the command line."""
    meshes = {}
    for name, (build, n_range, target, tol) in STRUCTURES.items():
        if names and name not in names:
            continue
        mesh = build()
        check(name, mesh, n_range, target, tol)
        path = OUT_DIR / f"{name}.ply"
        mesh.export(path, file_type="ply")  # binary PLY
        loaded = trimesh.load(path, force="mesh")
        assert len(loaded.faces) == len(mesh.faces), f"{name}: reloaded {len(loaded.faces)} faces"
        ext = " x ".join(f"{e:.3f}" for e in mesh.extents)
        print(f"{name:9s} triangles={len(mesh.faces):6d}  extents={ext} m  area={mesh.area:.2f} m^2")
        meshes[name] = mesh
    embree_check(meshes)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
