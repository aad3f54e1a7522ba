"""Flying a plan and seeing what its cameras see, in a real browser (Chromium, software WebGL) on the
real workbench (sphere, 64 px cameras), issue 16 and the workbench part of issue 23.

One server and one page for the module; the tests run in order: a circling run gives a front; the
step button picks a plan; Play moves the vehicle along it (its position changes, the snapshot
text advances, Pause stops it); the camera images appear in the panel with real content; a new
plan stops the flight; colour by best GSD recolours the mesh and says its scale in mm/px; the
screenshots show the camera view and the reachable overlay at 1400x900 and 1280x720.

The two benchmark lines issue 16 asks for (click on the front -> plan drawn, Start -> first front
update) are printed by tests/test_browser.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import start_workbench, wait
from test_browser import CHROMIUM, SHOTS, canvas_pixels, chromium_page, dismiss_notifications

pytestmark = pytest.mark.browser

# Every visible <img> of the page drawn into a canvas: [width, height, std of its grey levels].
IMAGE_STATS = """() => Array.from(document.querySelectorAll('img'))
  .filter(i => i.complete && i.naturalWidth >= 64 && i.getBoundingClientRect().width > 0)
  .map(img => {
    const c = document.createElement('canvas');
    c.width = img.naturalWidth; c.height = img.naturalHeight;
    const x = c.getContext('2d');
    x.drawImage(img, 0, 0);
    const d = x.getImageData(0, 0, c.width, c.height).data;
    let s = 0, s2 = 0, n = 0;
    for (let i = 0; i < d.length; i += 4) {
      const g = (d[i] + d[i + 1] + d[i + 2]) / 3; s += g; s2 += g * g; n += 1;
    }
    const m = s / n;
    return [c.width, c.height, Math.sqrt(Math.max(0, s2 / n - m * m))];
  })"""


# Scroll the panel so the first camera image (shaded | coloured, 516 x 256) sits in the middle.
SCROLL_TO_IMAGES = """() => {
  const img = Array.from(document.querySelectorAll('img')).find(i => i.naturalWidth === 516);
  if (img) img.scrollIntoView({block: 'center'});
}"""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    t0 = time.perf_counter()
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    wb = start_workbench(tmp_path_factory.mktemp("sessions"))
    entry = wb.state.start_run("circling", {}, seed=0)
    wait(lambda: not entry.active, timeout=120)
    assert entry.status == "finished", entry.error
    print(f"\nworkbench and circling run ready in {time.perf_counter() - t0:.1f} s")
    yield wb
    wb.stop()


@pytest.fixture(scope="module")
def page(bench, tmp_path_factory):
    with chromium_page(tmp_path_factory, timeout_ms=60000) as pg:
        pg.goto(bench.url())
        pg.wait_for_selector("canvas")
        pg.get_by_text("waypoints", exact=False).first.wait_for()
        time.sleep(1.0)  # let the software renderer draw the mesh
        yield pg


def shown_seq(bench) -> int:
    sel = bench.state.selection
    return sel.seq if sel is not None and bench.inspect_panel.drawn_seq == sel.seq else -1


def step_to_next_plan(page, bench) -> None:
    before = shown_seq(bench)
    t0 = time.perf_counter()
    page.get_by_role("button", name="higher energy ▶").click(force=True)
    t1 = time.perf_counter()
    wait(lambda: shown_seq(bench) > before, timeout=30)
    print(f"\nstep click {t1 - t0:.1f} s, plan drawn {time.perf_counter() - t1:.1f} s after")


def test_play_moves_the_vehicle_with_its_cameras(page, bench):
    t_step = time.perf_counter()
    step_to_next_plan(page, bench)
    print(f"\nstep -> plan shown in {time.perf_counter() - t_step:.1f} s")
    ip = bench.inspect_panel
    track = ip.track
    assert track is not None and len(track) >= 3
    # the slider's positions are the engine's snapshot poses of the shown plan
    cams = bench.state.problem.settings.cameras()
    assert len(track.cameras) == len(cams) and ip.playback.scrub.max == max(len(track), 2)
    wait(lambda: bench.scene.vehicle_position is not None, timeout=10)
    start = bench.scene.vehicle_position.copy()
    assert np.allclose(start, track.eyes[0])
    assert len(bench.scene._frusta) == len(cams) and all(h.visible for h in bench.scene._frusta)
    page.get_by_text("snapshot 1 of", exact=False).first.wait_for()
    ip.playback.play_seconds = 60.0  # a slow flight: a loaded machine's page still pauses it mid-way
    t0 = time.perf_counter()
    page.get_by_role("button", name="Play", exact=True).click(force=True)
    wait(lambda: ip.playback.index >= 2, timeout=30)
    moved = float(np.linalg.norm(bench.scene.vehicle_position - start))
    flown = float(track.arc[ip.playback.index])
    elapsed = time.perf_counter() - t0
    assert moved > 0.5 and flown > 0
    page.wait_for_function(  # the page follows: its snapshot line has moved on from the first one
        "() => /snapshot ([2-9]|\\d\\d+) of/.test(document.body.innerText)", timeout=20000
    )
    # steady speed: the distance flown grows with time at about length / play_seconds
    speed = track.length / ip.playback.play_seconds
    assert flown <= speed * (time.perf_counter() - t0 + 0.5) + 1e-6
    page.get_by_role("button", name="Pause", exact=True).click(force=True)
    wait(lambda: not ip.playback.playing, timeout=30)
    assert ip.playback.index < len(track) - 1, "paused mid-way"
    ip.playback.play_seconds = 20.0
    here = bench.scene.vehicle_position.copy()
    time.sleep(0.6)
    assert np.allclose(bench.scene.vehicle_position, here), "paused: the vehicle stays"
    print(f"\nplayback: {moved:.1f} m from the start after {elapsed:.1f} s ({speed:.2f} m/s planned)")


def test_camera_images_appear_in_the_panel(page, bench):
    ip = bench.inspect_panel
    wait(lambda: ip.camera.rendered >= 1, timeout=20)
    page.get_by_text("what the cameras see", exact=False).first.scroll_into_view_if_needed()
    page.wait_for_function(f"({IMAGE_STATS})().length >= 1", timeout=20000)
    # side by side: shaded and coloured, 256 px high, with the structure in view
    stats = [s for s in page.evaluate(IMAGE_STATS) if s[0] == 2 * s[1] + 4 and s[1] == 256]
    assert len(stats) >= 1, page.evaluate(IMAGE_STATS)
    assert max(s for _, _, s in stats) > 10, f"uniform camera images: {stats}"
    print(f"\ncamera images: {stats}; last render {ip.camera.last_ms:.0f} ms")


def test_a_new_plan_stops_the_flight(page, bench):
    ip = bench.inspect_panel
    page.get_by_role("button", name="Play", exact=True).click(force=True)
    wait(lambda: ip.playback.playing and ip.playback.index >= 1, timeout=30)
    step_to_next_plan(page, bench)
    wait(lambda: not ip.playback.playing, timeout=10)
    assert ip.playback.index == 0
    assert np.allclose(bench.scene.vehicle_position, ip.track.eyes[0])
    page.get_by_role("button", name="Play", exact=True).wait_for()


def test_colour_by_best_gsd_recolours_the_mesh(page, bench):
    ip = bench.inspect_panel
    dismiss_notifications(page)
    time.sleep(0.5)
    before = canvas_pixels(page)
    label = page.get_by_text("colour by", exact=True).first
    label.locator("xpath=ancestor::div[.//input][1]//input").first.click(force=True)
    page.get_by_role("option", name="best GSD").click(force=True)
    wait(lambda: bench.scene.gsd_shown, timeout=60)
    page.get_by_text("best GSD (mm/px)", exact=False).first.wait_for()
    scale = ip._gsd[1]
    covered = bench.state.selection.covered
    assert ((scale.index >= 0) == covered).all(), "every covered triangle has a GSD colour, no other"
    assert scale.bins >= 2 and scale.edges[0] > 0
    time.sleep(1.5)
    after = canvas_pixels(page)
    changed = np.abs(after - before).sum(axis=2) > 30
    assert changed.mean() > 0.002, "the GSD colours did not change the 3D view"
    page.wait_for_function(  # the scale's range in mm/px is said in the panel
        "(t) => document.body.innerText.includes(t)", arg=f"{scale.edges[0]:.3g}–{scale.edges[1]:.3g}"
    )
    print(f"\nbest GSD median {scale.median_mm:.1f} mm/px, bins {np.round(scale.edges, 1).tolist()}")
    label.locator("xpath=ancestor::div[.//input][1]//input").first.click(force=True)
    page.get_by_role("option", name="covered").click(force=True)
    wait(lambda: not bench.scene.gsd_shown, timeout=20)


def test_structure_change_stops_the_flight_then_screenshots(page, bench):
    """Another structure: the flight stops and its vehicle, images and controls go; on the ssiv
    (part of it is not reachable from the grid) a plan's camera view and the reachable overlay are
    the screenshots."""
    ip = bench.inspect_panel
    page.get_by_role("button", name="Play", exact=True).click(force=True)
    wait(lambda: ip.playback.playing, timeout=30)
    page.get_by_role("tab", name="Structure").click(force=True)
    label = page.get_by_text("structure", exact=True).first
    label.locator("xpath=ancestor::div[.//input][1]//input").first.click(force=True)
    page.get_by_role("option", name="ssiv").click(force=True)
    wait(lambda: bench.state.structure.name == "ssiv", timeout=60)
    wait(lambda: not ip.playback.playing and ip.track is None, timeout=10)
    assert bench.scene.vehicle_position is None and ip.playback.play_btn.disabled
    # the flight's last frame may still be landing when it stops: its images go a moment later
    wait(lambda: not any(h.visible for h in ip.camera.images), timeout=10)
    page.wait_for_function(  # the page says no snapshot any more
        "() => !/snapshot \\d+ of/.test(document.body.innerText)", timeout=30000
    )
    wait(lambda: bench.state.problem is not None and bench.state.structure.name == "ssiv", timeout=60)
    entry = bench.state.start_run("circling", {}, seed=0)
    wait(lambda: not entry.active, timeout=120)
    assert entry.status == "finished", entry.error
    wait(lambda: bench.state.reachable_mask() is not None, timeout=180)
    unreachable = int((~bench.state.reachable_mask()).sum())
    assert unreachable > 0
    step_to_next_plan(page, bench)
    bench.grid_cb.value = False
    from mocpp_app.coverage.camera_image import CameraImager

    # the snapshot where the cameras see most of the structure makes the clearest picture
    imager = CameraImager(bench.state.structure.vertices, bench.state.structure.faces)
    track = ip.track
    views = [track.views(i) for i in range(len(track))]
    filled = [sum((imager.render(v, 0, 48).ids >= 0).mean() for v in vs) for vs in views]
    n = ip.camera.rendered
    ip.playback.seek(int(np.argmax(filled)))
    wait(lambda: ip.camera.rendered > n, timeout=20)
    page.get_by_text("not reachable from the grid", exact=False).first.wait_for()
    # seen from a little below the base: the base plate's underside is what no waypoint sees
    structure = bench.state.structure
    centre = np.asarray(structure.centre, float)
    look = np.array([0.55, -0.65, -0.3]) / np.linalg.norm([0.55, -0.65, -0.3])
    for client in bench.server.get_clients().values():
        client.camera.position = tuple(centre + look * 2.4 * structure.longest_side)
        client.camera.look_at = tuple(centre)
    SHOTS.mkdir(parents=True, exist_ok=True)
    for name, width, height in (
        ("workbench-camera.png", 1400, 900),
        ("workbench-camera-1280x720.png", 1280, 720),
    ):
        page.set_viewport_size({"width": width, "height": height})
        time.sleep(2.0)
        page.evaluate(SCROLL_TO_IMAGES)
        dismiss_notifications(page)  # the software-WebGL notice comes back with the new structure
        time.sleep(1.5)
        page.screenshot(path=str(SHOTS / name))
    page.set_viewport_size({"width": 1400, "height": 900})
    frac = bench.state.reachable["fraction"]
    print(f"\nssiv: reachable from the grid {100 * frac:.1f} % ({unreachable} triangles not)")
    print(f"screenshots in {SHOTS}")
