"""The workbench's words in a real browser (issue 16, "Operator wording"): labels in plain words with
units, help on hover, plain planner names (the planner still gets its registered name), a line
instead of an empty parameters box, percent and time left while running, "cancelled at generation
G of N" (never 100 %) when stopped, the sessions list naming structure and planner, and the
reachable coverage's percent and time left in the Structure tab.

One server (sphere, 64 px cameras, reachable coverage not cached on disk so it is computed while
the page watches) and one Chromium page for the module; the tests run in order.
"""

from __future__ import annotations

import os
import re
import shutil
import time

import pytest
from conftest import start_workbench, wait
from test_browser import chromium_page

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")

# Every distinct text of the page's markdown blocks that matches a pattern, recorded every 50 ms.
RECORD_TEXTS = """(pattern) => {
  window.__texts = [];
  const re = new RegExp(pattern);
  setInterval(() => {
    for (const el of document.querySelectorAll('p, div')) {
      if (el.children.length > 3) continue;
      const t = el.innerText || '';
      if (re.test(t) && !window.__texts.includes(t)) window.__texts.push(t);
    }
  }, 50);
}"""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("Debian chromium is not installed (apt-get install chromium)")
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    saved = os.environ.get("MOCPP_CACHE_DIR")
    os.environ["MOCPP_CACHE_DIR"] = "off"  # the reachable coverage is computed, not read from disk
    wb = start_workbench(tmp_path_factory.mktemp("sessions"))
    yield wb
    wb.stop()
    if saved is None:
        os.environ.pop("MOCPP_CACHE_DIR", None)
    else:
        os.environ["MOCPP_CACHE_DIR"] = saved


@pytest.fixture(scope="module")
def page(bench, tmp_path_factory):
    with chromium_page(tmp_path_factory, timeout_ms=60000) as pg:
        pg.goto(bench.url())
        pg.wait_for_selector("canvas")
        pg.get_by_text("waypoints", exact=False).first.wait_for()
        yield pg


def tooltip_of(pg, label: str, expect: str) -> str:
    """Hover the input labelled `label` and return the help viser shows for it (the tooltip that
    says `expect`: one shown before may still be fading out)."""
    pg.get_by_label(label, exact=True).first.hover()
    tip = pg.get_by_role("tooltip").filter(has_text=expect).first
    tip.wait_for(timeout=20000)
    text = tip.inner_text()
    pg.mouse.move(5, 890)  # away, so the tooltip closes
    return text


def page_says(pg, *texts: str) -> None:
    """Wait until the page's text contains every one of `texts` (one check for all of them)."""
    pg.wait_for_function("(ts) => ts.every(t => document.body.innerText.includes(t))", arg=list(texts))


def progress_value(pg) -> float:
    return float(pg.locator("[role=progressbar]").first.get_attribute("aria-valuenow"))


def test_every_control_has_units_in_its_label_and_help_on_hover(page, bench):
    import dataclasses

    from mocpp_app.settings import ModelSettings

    # Python side: every generated control and every control of the structure, run and sessions
    # panels carries help (viser's hint), and every setting with a unit says it in its label.
    handles = [*bench.settings_controls.handles.values()]
    handles += [h for hs in bench.planner_controls.handles.values() for h in hs.values()]
    rp, sp = bench.run_panel, bench.structure_panel
    handles += [rp.planner_dd, rp.seed_in, rp.start_btn, rp.stop_btn, sp.structure_dd, sp.upload]
    handles += [sp.units_dd, sp.up_dd, sp.grid_cb, bench.sessions_dd, bench.compare_panel.zoom_bg]
    missing = [h.label for h in handles if not (h.hint or "").strip()]
    assert not missing, f"controls without hover help: {missing}"
    for f in dataclasses.fields(ModelSettings):
        unit = f.metadata.get("unit")
        if unit:
            assert f"({unit}" in bench.settings_controls.handles[f.name].label, f.name
    # The page: labels with units, and the help shows on hover.
    page.get_by_role("tab", name="Structure").click()
    page.get_by_text("Model settings").first.click()
    page_says(
        page,
        "grid padding (m)",
        "camera image width (px)",
        "camera field of view (deg)",
        "max. ground sample distance (mm/px)",
        "photo spacing along path (m)",
    )
    tip = tooltip_of(page, "grid padding (m)", "CLI: --pad")
    assert "padding" in tip and "CLI: --pad" in tip and "Range 0…50 m" in tip
    page.get_by_text("Model settings").first.click()  # folded again


def test_planners_have_plain_names_and_no_empty_boxes(page, bench):
    page.get_by_role("tab", name="Run").click()
    dd = page.get_by_label("planner", exact=True).first
    assert dd.input_value() == "Circling sweeps"
    page_says(page, "Circling sweeps has no parameters")
    assert "Circling sweeps: parameters" not in page.inner_text("body")
    dd.click()
    options = page.get_by_role("option").all_inner_texts()
    assert {"NSGA-II (evolutionary)", "MOEA/D (evolutionary)", "Sampling + tour IP"} <= set(options)
    assert not {"nsga2", "moead", "sampling", "circling"} & set(options)
    page.get_by_role("option", name="NSGA-II (evolutionary)").click()
    page_says(page, "NSGA-II (evolutionary): parameters", "refinement time limit (s)")
    wait(lambda: bench.run_panel.planner_name() == "nsga2", timeout=10)  # the planner's own name
    tip = tooltip_of(page, "mutation (probability)", "CLI: --p-mutation")
    assert "mutated" in tip and "CLI: --p-mutation" in tip


def test_progress_says_percent_and_time_left_then_where_it_was_cancelled(page, bench):
    bench.planner_dd.value = "NSGA-II (evolutionary)"  # as chosen in the page before
    controls = bench.planner_controls.handles["nsga2"]
    # a budget no run reaches here (400 generations of 12 plans take seconds on the 64 px sphere)
    for name, value in {"generations": 100000, "pop_size": 12, "seeded": False}.items():
        controls[name].value = value
    page.get_by_role("tab", name="Run").click()
    page.get_by_role("button", name="Start", exact=True).click()
    wait(lambda: bench.state.running(), timeout=15)
    entry = bench.state.running()[0]
    assert entry.planner == "nsga2"
    page.get_by_text(re.compile(r"running: \d+ % · about .* left")).first.wait_for()
    wait(lambda: entry.generation >= 3, timeout=60)
    page.wait_for_function("Number(document.querySelector('[role=progressbar]').ariaValueNow) > 0")
    stop = f"Stop {entry.key[-6:]}"  # the button names the run it stops
    wait(lambda: bench.stop_btn.label == stop and not bench.stop_btn.disabled, timeout=30)
    page.locator("button", has_text=stop).first.click()
    wait(lambda: not entry.active, timeout=60)
    assert entry.status == "cancelled"
    said = page.get_by_text(re.compile(r"cancelled at generation \d+ of 100000")).first
    said.wait_for()
    shown = int(re.search(r"cancelled at generation (\d+) of 100000", said.inner_text()).group(1))
    assert 3 <= shown == entry.generation < 100000
    bar = progress_value(page)
    assert bar == pytest.approx(100.0 * entry.generation / 100000, abs=1.0) and bar < 100
    # the sessions list names the run by date, structure and planner, not by a bare id
    page.get_by_role("tab", name="Sessions").click()
    wait(lambda: any(entry.key[-6:] in o for o in bench.sessions_dd.options), timeout=15)
    label = next(o for o in bench.sessions_dd.options if entry.key[-6:] in o)
    assert "sphere · NSGA-II" in label and re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d · ", label)
    assert bench.sessions_panel.session_id(label) == entry.key


def test_reachable_coverage_shows_percent_and_time_left(page, bench):
    page.get_by_role("tab", name="Structure").click()
    page.evaluate(RECORD_TEXTS, r"reachable coverage: computing.*\d+ % · about")
    state = bench.state
    token = state.set_settings(state.settings.replace(volume_scaling=700.0))  # a new grid: recomputed
    bench.executor.submit(bench._guarded, state.build_grid, token)
    wait(lambda: (state.reachable or {}).get("token") == token, timeout=60)
    wait(lambda: state.reachable.get("status") != "computing", timeout=120)
    assert state.reachable["status"] == "ready", state.reachable
    page.get_by_text(re.compile(r"reachable coverage: \d+\.\d %")).first.wait_for()
    seen = page.evaluate("window.__texts")
    assert seen, "no percent was shown while the reachable coverage was computed"
    pcts = [int(m) for t in seen for m in re.findall(r"(\d+) % · about", t)]
    assert pcts and all(0 < p <= 100 for p in pcts)
    time.sleep(0.1)
