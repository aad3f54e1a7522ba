"""The workbench in a real browser (Debian Chromium through Playwright, software WebGL).

One server (sphere, 64 px cameras) and one browser for the module; the tests run in order: the page
renders, a short NSGA-II run streams fronts (and survives a reload), a click on a front point in the
chart renders that plan, export downloads a plan whose scores `evaluate` reproduces, a second run
overlays for comparison, a bad upload shows its error while the server keeps serving.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import start_workbench, wait

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
# Screenshots go to a temporary folder; MOCPP_SCREENSHOTS=docs/screenshots refreshes the README's.
SHOTS = Path(os.environ.get("MOCPP_SCREENSHOTS") or tempfile.mkdtemp(prefix="mocpp-shots-"))
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
NSGA = {"generations": 120, "pop_size": 12, "seeded": False}

# Records every distinct front the chart shows (x values of its first lines+markers trace).
RECORD_FRONTS = """() => {
  window.__fronts = [];
  setInterval(() => {
    const el = document.querySelector('.js-plotly-plot');
    if (!el || !el.data) return;
    const tr = el.data.find(t => t.mode === 'lines+markers');
    if (!tr || !tr.x || !tr.x.length) return;
    const key = JSON.stringify([Array.from(tr.x), Array.from(tr.y)]);
    if (window.__fronts[window.__fronts.length - 1] !== key) window.__fronts.push(key);
  }, 50);
}"""

# Screen position of point `p` of the `k`-th lines+markers trace, after scrolling the chart into view.
POINT_XY = """([k, p]) => {
  const el = document.querySelector('.js-plotly-plot');
  el.scrollIntoView({block: 'center'});
  const traces = el.data.map((t, i) => [t, i]).filter(([t]) => t.mode === 'lines+markers');
  const tr = traces[k][0];
  const fl = el._fullLayout, r = el.getBoundingClientRect();
  return [r.left + fl._size.l + fl.xaxis.l2p(tr.x[p]), r.top + fl._size.t + fl.yaxis.l2p(tr.y[p]),
          tr.x.length, tr.customdata[p]];
}"""


# Screen position of data coordinates (coverage, energy) in the chart.
DATA_XY = """([cx, cy]) => {
  const el = document.querySelector('.js-plotly-plot');
  const fl = el._fullLayout, r = el.getBoundingClientRect();
  return [r.left + fl._size.l + fl.xaxis.l2p(cx), r.top + fl._size.t + fl.yaxis.l2p(cy)];
}"""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    if CHROMIUM is None:
        if os.environ.get("CI"):  # CI installs chromium: the browser tests must run there, not skip
            pytest.fail("Debian chromium is not installed (apt-get install chromium)")
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    wb = start_workbench(tmp_path_factory.mktemp("sessions"))
    yield wb
    wb.stop()


@contextlib.contextmanager
def chromium_page(tmp_path_factory, timeout_ms: int = 90000, **context):
    """A page of a fresh headless Debian Chromium (its own profile, 1400x900 unless `context` says
    otherwise), closed on exit. Software WebGL on a shared, busy CI machine is slow: long timeouts."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            user_data_dir=str(tmp_path_factory.mktemp("chromium")),
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
            **{"viewport": {"width": 1400, "height": 900}, **context},
        )
        try:
            pg = ctx.new_page()
            pg.set_default_timeout(timeout_ms)
            yield pg
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def page(bench, tmp_path_factory):
    with chromium_page(tmp_path_factory, accept_downloads=True) as pg:
        open_page(pg, bench)
        yield pg


def open_page(pg, bench) -> None:
    pg.goto(bench.url())
    pg.wait_for_selector("canvas")
    pg.wait_for_selector(".js-plotly-plot")
    pg.get_by_text("waypoints", exact=False).first.wait_for()
    pg.evaluate(RECORD_FRONTS)
    time.sleep(1.0)  # let the software renderer draw the mesh


CHART_STATE = """() => {
  const el = document.querySelector('.js-plotly-plot');
  if (!el || !el.data || !el._fullLayout || !el._fullLayout.xaxis) return null;
  const fl = el._fullLayout;
  return JSON.stringify([el.data.map(t => [t.x, t.y]), fl.xaxis.range, fl.yaxis.range]);
}"""


def settled_chart(pg, timeout: float = 20.0) -> None:
    """Wait until the chart stops changing (a selection re-sends it), so point positions are current."""
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        now = pg.evaluate(CHART_STATE)
        if now is not None and now == last:
            return
        last = now
        time.sleep(0.6)
    raise AssertionError("the chart kept changing")


def click_point(pg, x: float, y: float) -> float:
    """Hover first (plotly's click uses the hover data), then click where the point is drawn."""
    pg.mouse.move(x - 3, y - 3)
    pg.mouse.move(x, y)
    try:
        pg.wait_for_selector(".js-plotly-plot .hoverlayer .hovertext", timeout=15000)
    except Exception:  # keep going: the click itself may still land; leave evidence
        hit = pg.evaluate(f"() => document.elementFromPoint({x}, {y})?.outerHTML.slice(0, 160)")
        print(f"\nno hover label at ({x:.0f}, {y:.0f}); element there: {hit}")
        pg.screenshot(path="/tmp/mocpp-no-hover.png")
    t0 = time.perf_counter()
    pg.mouse.click(x, y)
    return t0


def dismiss_notifications(pg) -> None:
    """Close the 'software WebGL' notice so it does not cover the screenshots."""
    for button in pg.locator(".mantine-Notification-root button").all():
        with contextlib.suppress(Exception):  # already gone
            button.click(timeout=2000)


def canvas_pixels(pg) -> np.ndarray:
    from io import BytesIO

    from PIL import Image

    box = pg.locator("canvas").first.bounding_box()
    width = min(900, box["width"])
    png = pg.screenshot(clip={"x": box["x"], "y": box["y"], "width": width, "height": box["height"]})
    return np.asarray(Image.open(BytesIO(png)).convert("RGB"), dtype=np.int16)


def test_page_needs_the_token(page, bench):
    """The printed URL carries the launch token; the bare address is refused (issue 14)."""
    assert "?token=" in bench.url()
    other = page.context.new_page()  # localhost: another cookie jar than the 127.0.0.1 page's
    try:
        for url in (f"http://localhost:{bench.port}/", f"http://localhost:{bench.port}/?token=wrong"):
            response = other.goto(url)
            assert response.status == 403 and "token" in other.content()
        assert other.goto(bench.url().replace("127.0.0.1", "localhost")).status == 200
    finally:
        other.close()


def test_page_renders_canvas(page, bench):
    box = page.locator("canvas").first.bounding_box()
    assert box["width"] > 300 and box["height"] > 300
    assert page.get_by_text(f"{bench.state.problem.grid.count} waypoints").count() >= 1
    pixels = canvas_pixels(page)
    assert pixels.std() > 5  # something was drawn, not a blank canvas
    SHOTS.mkdir(parents=True, exist_ok=True)
    dismiss_notifications(page)
    time.sleep(0.5)
    page.screenshot(path=str(SHOTS / "workbench-structure.png"))


def test_run_streams_fronts_and_survives_reload(page, bench):
    bench.planner_dd.value = "nsga2"
    for name, value in NSGA.items():
        bench.planner_controls.handles["nsga2"][name].value = value
    page.get_by_role("tab", name="Run").click()
    t_start = time.perf_counter()
    page.get_by_role("button", name="Start").click()
    wait(lambda: bench.state.running(), timeout=10)
    entry = bench.state.running()[0]
    page.wait_for_function("window.__fronts.length >= 1", timeout=90000)
    first_front_ms = 1000 * (time.perf_counter() - t_start)
    print(f"\nbenchmark: Start -> first front drawn in the page: {first_front_ms:.0f} ms")
    page.get_by_text("% · about", exact=False).first.wait_for()  # percent and time left while running
    wait(lambda: entry.updates >= 3, timeout=60)
    page.wait_for_function("window.__fronts.length >= 2", timeout=90000)
    streamed = page.evaluate("window.__fronts.length")

    page.reload()  # the run lives in the server: the new page shows it still going
    open_page(page, bench)
    page.get_by_role("tab", name="Run").click()
    if entry.active:
        page.get_by_text(entry.key, exact=False).first.wait_for()
        page.get_by_text("running", exact=False).first.wait_for()
    wait(lambda: not entry.active, timeout=120)
    assert entry.status == "finished", entry.error
    page.get_by_text("finished", exact=False).first.wait_for()
    after_reload = page.evaluate("window.__fronts.length")
    print(f"\ndistinct fronts drawn in the page: {streamed} before the reload, {after_reload} after it")
    assert bench.publisher.sent >= 3


CHART_BOXES = """() => {
  const el = document.querySelector('.js-plotly-plot');
  const plot = el.querySelector('.nsewdrag') || el.querySelector('.bglayer rect');
  const legend = el.querySelector('.legend');
  const xtitle = el.querySelector('.xtitle');
  const box = (n) => { if (!n) return null; const r = n.getBoundingClientRect();
                       return [r.left, r.top, r.right, r.bottom]; };
  return {chart: box(el), plot: box(plot), legend: box(legend), xtitle: box(xtitle),
          xrange: el._fullLayout.xaxis.range};
}"""


def test_front_chart_is_large_legend_clear_of_axes_and_zooms(page, bench):
    """Issue 16: the front is a large chart of its own (not a corner of the controls), its legend
    never covers the axes, and the near-complete corner is one click away."""
    settled_chart(page)
    boxes = page.evaluate(CHART_BOXES)
    left, top, right, bottom = boxes["chart"]
    assert right - left >= 420 and bottom - top >= 290, boxes["chart"]
    assert top < 300, "the chart must be visible without scrolling"
    assert boxes["legend"] is not None and boxes["legend"][3] <= boxes["plot"][1] + 1, boxes
    assert boxes["xtitle"][1] >= boxes["plot"][3] - 1
    page.get_by_role("button", name="near-complete corner").click()
    page.wait_for_function(
        "document.querySelector('.js-plotly-plot')._fullLayout.xaxis.range[1] < 0.9", timeout=20000
    )
    best = min(p["coverage_score"] for p in bench.state.latest_run().front_plans())
    lo, hi = page.evaluate(CHART_BOXES)["xrange"]
    assert lo <= best <= hi and hi - lo < 0.2
    page.get_by_role("button", name="whole front").click()
    page.wait_for_function("document.querySelector('.js-plotly-plot')._fullLayout.xaxis.range[1] > 1")


def test_click_front_point_renders_plan(page, bench):
    entry = bench.state.latest_run()
    page.get_by_role("tab", name="Structure").click()
    time.sleep(0.8)  # chart re-sent with the finished front
    n = page.evaluate(POINT_XY, [0, 0])[2]
    assert n >= 1
    before = canvas_pixels(page)
    latencies = []
    for p in dict.fromkeys([0, n - 1, n // 2]):  # the middle plan last: it is the screenshot
        settled_chart(page)
        x, y, _, custom = page.evaluate(POINT_XY, [0, p])
        seq = bench.state.selection.seq if bench.state.selection else 0
        t0 = click_point(page, x, y)
        wait(lambda s=seq: bench.state.selection is not None and bench.state.selection.seq > s, timeout=30)
        sel = bench.state.selection
        wait(lambda s=sel: bench.scene.rendered_selection == s.seq, timeout=30)
        server_ms = 1000 * (time.perf_counter() - t0)
        page.get_by_text(f"{sel.name} of", exact=False).first.wait_for()
        page_ms = 1000 * (time.perf_counter() - t0)
        latencies.append((server_ms, page_ms, bench.last_selection_ms))
        assert sel.run_key == entry.key and sel.plan["nondominated"]
        # plotly picks the point nearest the pointer: the plan drawn sits where we clicked
        sx, sy = page.evaluate(DATA_XY, [sel.plan["coverage_score"], sel.plan["energy"]])
        assert abs(sx - x) < 10 and abs(sy - y) < 10, (custom, sel.plan_id)
        assert sel.covered is not None
    time.sleep(1.0)
    after = canvas_pixels(page)
    bench.grid_cb.value = False  # the screenshots show the plan without the grid's points
    dismiss_notifications(page)
    time.sleep(1.0)
    changed = np.abs(after - before).sum(axis=2) > 30
    assert changed.mean() > 0.002, "the plan did not change the 3D view"
    page.screenshot(path=str(SHOTS / "workbench-inspect.png"))
    print("\nclick -> plan drawn (scene sent) / scores visible in the page / python-side share, ms:")
    for s, pg, py in latencies:
        print(f"  {s:.0f} / {pg:.0f} / {py:.0f}")
    median = np.median([s for s, _, _ in latencies])
    print(f"benchmark: click on the front -> plan drawn: median {median:.0f} ms")
    assert max(pg for _, pg, _ in latencies) < 15000  # generous: CI machines are shared


def test_export_plan_scores_match_evaluate(page, bench, tmp_path):
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.problem import InspectionProblem
    from mocpp_app.runs import waypoints_from_json
    from mocpp_app.settings import ModelSettings

    with page.expect_download() as info:
        page.get_by_role("button", name="Download plan").click()
    path = tmp_path / "plan.json"
    info.value.save_as(path)
    doc = json.loads(path.read_text())
    assert doc["format"] == "mocpp-plan/1"
    with InspectionProblem(load_structure("sphere"), ModelSettings.from_dict(doc["settings"])) as prob:
        ev = prob.evaluate(waypoints_from_json(doc))
    assert doc["coverage_score"] == pytest.approx(ev.coverage_score, abs=1e-6)
    assert doc["energy"] == pytest.approx(ev.energy, abs=1e-6)
    assert doc["collisions"] == ev.collisions

    with page.expect_download() as info:
        page.get_by_role("button", name="Download run file").click()
    run_path = tmp_path / "run.json"
    info.value.save_as(run_path)
    run = json.loads(run_path.read_text())
    assert run["format"] == "mocpp-run/1" and run["plans"]


def test_mission_download_and_refine_this_plan(page, bench, tmp_path):
    """Issue 15: the shown plan as a QGroundControl mission, summary shown, origin kept with the
    session; issue 17: Refine this plan adds a cheaper plan to the run and selects it."""
    shown = bench._shown
    page.get_by_text("Mission export", exact=True).first.click()
    label = page.get_by_text("origin lat, lon, alt", exact=True).first
    origin = label.locator("xpath=ancestor::div[.//input][1]//input").first
    origin.fill("63.4305, 10.3951, 5")
    origin.press("Enter")
    wait(lambda: bench.mission.origin_in.value.startswith("63.4305"), timeout=10)
    with page.expect_download() as info:
        page.get_by_role("button", name="Download mission").click()
    path = tmp_path / "mission.plan"
    info.value.save_as(path)
    doc = json.loads(path.read_text())
    assert doc["fileType"] == "Plan" and info.value.suggested_filename.endswith(".plan")
    nav = [it for it in doc["mission"]["items"] if it["command"] == 16]
    assert len(nav) == len(bench.state.selection.plan["waypoints"])
    page.get_by_text("mission qgc:", exact=False).first.wait_for()
    kept = json.loads((bench.state.sessions.root / shown[0] / "mission.json").read_text())
    assert kept["origin"].startswith("63.4305")
    dismiss_notifications(page)
    page.get_by_text("Download mission", exact=True).first.scroll_into_view_if_needed()
    time.sleep(0.5)
    page.screenshot(path=str(SHOTS / "workbench-mission.png"))

    entry = bench.state.runs[shown[0]]
    source = bench.state.selection.plan
    n_before = len(entry.plans())
    bench.refine_secs.value = 6.0
    page.get_by_role("button", name="Refine this plan").click()
    page.get_by_text("refined plan", exact=False).first.wait_for(timeout=60000)
    job = bench.state.refining
    assert job.status == "done", job.error
    wait(lambda: bench._shown == (entry.key, bench.state.selection.uid), timeout=30)
    sel = bench.state.selection
    assert sel.plan_id == job.plan_id and len(entry.plans()) == n_before + 1
    assert sel.plan["energy"] <= source["energy"] + 1e-9
    assert sel.plan["coverage_score"] <= source["coverage_score"] + 1e-6
    page.get_by_text(f"plan {job.plan_id} ", exact=False).first.wait_for()


def test_compare_two_runs_and_inspect_the_second(page, bench):
    first = bench.state.latest_run()
    bench.planner_dd.value = "circling"
    page.get_by_role("tab", name="Run").click()
    before = len(bench.state.runs)
    page.get_by_role("button", name="Start").dblclick()  # a double click starts one run
    wait(lambda: bench.state.latest_run() is not first, timeout=10)
    second = bench.state.latest_run()
    time.sleep(2.0)
    assert len(bench.state.runs) == before + 1
    wait(lambda: not second.active, timeout=120)
    assert second.status == "finished", second.error
    page.get_by_role("tab", name="Structure").click()
    page.wait_for_function(
        "document.querySelector('.js-plotly-plot').data.filter(t => t.mode === 'lines+markers').length >= 2"
    )
    settled_chart(page)
    x, y, _, custom = page.evaluate(POINT_XY, [1, 0])
    click_point(page, x, y)
    wait(lambda: bench.state.selection.run_key == second.key, timeout=30)
    wait(lambda: bench.scene.rendered_selection == bench.state.selection.seq, timeout=30)
    sel = bench.state.selection
    sx, sy = page.evaluate(DATA_XY, [sel.plan["coverage_score"], sel.plan["energy"]])
    assert abs(sx - x) < 10 and abs(sy - y) < 10, (custom, sel.plan_id)
    rows, _ = bench.state.comparison_rows()
    assert {r["key"] for r in rows} == {first.key, second.key}
    dismiss_notifications(page)
    page.get_by_text("hypervolume reference point", exact=False).first.scroll_into_view_if_needed()
    time.sleep(0.8)
    page.screenshot(path=str(SHOTS / "workbench-compare.png"))
    # the table fits its panel: no column cut off, no horizontal scrolling (issue 16)
    fit = page.evaluate("""() => {
      const t = Array.from(document.querySelectorAll('table')).find(t => t.innerText.includes('HV'));
      const r = t.getBoundingClientRect();
      const p = document.querySelector('.js-plotly-plot').getBoundingClientRect();
      return [t.scrollWidth, t.clientWidth, r.right, p.right + 20, t.innerText];
    }""")
    assert fit[0] <= fit[1] + 1 and fit[2] <= fit[3], fit
    assert second.key[-6:] in fit[4] and first.key[-6:] in fit[4]
    page.get_by_role("tab", name="Sessions").click()
    page.get_by_text("2 session(s)", exact=False).first.wait_for()


def test_bad_upload_shows_error_and_server_keeps_serving(page, bench, tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nthis is not an stl\n")
    page.get_by_role("tab", name="Structure").click()
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.get_by_text("broken.stl:", exact=False).first.wait_for()
    assert bench.state.structure.name == "sphere"
    page.reload()
    open_page(page, bench)
    assert page.get_by_text("broken.stl:", exact=False).count() >= 1  # the error is server state too
    assert page.get_by_text(f"{bench.state.problem.grid.count} waypoints").count() >= 1


def test_upload_over_the_limit_is_refused_at_once(page, bench, tmp_path):
    big = tmp_path / "big.stl"
    big.write_bytes(b"solid big\n" + b"x" * 200_000)
    limit = bench.filter.max_upload_bytes
    bench.filter.max_upload_bytes = 100_000  # this test's limit: the real one is 64 MiB
    try:
        page.get_by_role("tab", name="Structure").click()
        page.locator("input[type=file]").first.set_input_files(str(big))
        page.get_by_text("refused before transfer", exact=False).first.wait_for()
        assert bench.server.gui._current_file_upload_states == {}
        button = page.get_by_role("button", name="Upload mesh")
        page.wait_for_function("(b) => !b.disabled", arg=button.element_handle())  # usable again
    finally:
        bench.filter.max_upload_bytes = limit
    assert bench.state.structure.name == "sphere"


def test_reachable_coverage_engine_line_and_small_screen(page, bench):
    """Issue 16/22: the reachable coverage is said beside the structure (computed in the background),
    the engine line is in About; the front and the compare table stay whole on 1280x720."""
    wait(lambda: (bench.state.reachable or {}).get("status") in ("ready", "failed"), timeout=120)
    assert bench.state.reachable["status"] == "ready", bench.state.reachable
    page.get_by_role("tab", name="Structure").click()
    page.get_by_text("reachable coverage:", exact=False).first.wait_for()
    frac = bench.state.reachable["fraction"]
    page.get_by_text(f"{100 * frac:.1f} %", exact=False).first.wait_for()
    page.get_by_text("About this machine", exact=True).first.click()
    page.get_by_text("engine", exact=False).first.wait_for()
    print(f"\nreachable coverage of the sphere at 64 px: {100 * frac:.2f} %; {bench.engine_line}")

    page.set_viewport_size({"width": 1280, "height": 720})
    try:
        time.sleep(1.5)
        boxes = page.evaluate(CHART_BOXES)
        left, top, right, bottom = boxes["chart"]
        assert right - left >= 420 and bottom <= 720, boxes["chart"]
        dismiss_notifications(page)
        page.screenshot(path=str(SHOTS / "workbench-1280x720.png"))
    finally:
        page.set_viewport_size({"width": 1400, "height": 900})
