"""The workbench server under hostile or careless clients and bad files (issue 14), with a real server,
a real websocket client (the `websockets` package viser uses), real session files and real signals.

- who may connect: foreign Origin, wrong Host, missing/wrong token refused (403); the token by query
  or by the cookie the page gets is accepted; `--no-token` keeps the Origin check;
- every value is checked against what the server offered: a structure "choice" that is a path is
  refused (the same words whether the file exists or not), props other than value, NaN numbers;
- uploads: over the limit refused at the start message (nothing buffered), over-sending refused, a
  good upload kept by content hash and reopened by a new server;
- a corrupt session file never breaks the page; Start pressed twice starts one run; Stop stops the
  run named on it; `mocpp serve` ends on SIGTERM/SIGINT/SIGHUP with 0/130/0 and leaves no process;
  a taken port is refused with one line.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import trimesh
import viser
import websockets.exceptions
import websockets.sync.client
from conftest import free_port, start_workbench, wait

from mocpp_app.app.charts import front_figure
from mocpp_app.app.server import Workbench
from mocpp_app.app.state import RunEntry
from mocpp_app.errors import MocppError
from mocpp_app.settings import ModelSettings

SMALL = ModelSettings(resolution=64)
LIMIT = 2 * 2**20
PROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    wb = start_workbench(tmp_path_factory.mktemp("sessions"), max_upload_bytes=LIMIT, chart_interval=0.2)
    yield wb
    wb.stop()


class ViserClient:
    """A websocket client speaking viser's protocol like the page does: it announces its camera
    (viser registers a client, and runs its callbacks, only after that), then sends GUI messages."""

    def __init__(self, conn) -> None:
        self.conn = conn
        send(
            conn,
            type="ViewerCameraMessage",
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, 0.0, 50.0),
            fov=1.0,
            near=0.1,
            far=1000.0,
            image_height=600,
            image_width=800,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )

    def __enter__(self):
        return self.conn

    def __exit__(self, *exc) -> None:
        self.conn.close()


def client(wb, **kw) -> ViserClient:
    c = ViserClient(ws_connect(wb, **kw))
    wait(lambda: len(wb.server.get_clients()) >= 1, timeout=10)
    return c


def ws_connect(wb, origin: str | None = "own", token: str | None = "own", cookie: bool = False, host=None):
    own = f"http://127.0.0.1:{wb.port}"
    query = "" if token is None or cookie else f"/?token={wb.guard.token if token == 'own' else token}"
    headers = {}
    if cookie:
        headers["Cookie"] = f"{wb.guard.cookie_name}={wb.guard.token}"
    if host is not None:
        headers["Host"] = host
    return websockets.sync.client.connect(
        f"ws://127.0.0.1:{wb.port}{query}",
        origin=own if origin == "own" else origin,
        subprotocols=[PROTOCOL],
        additional_headers=headers,
        open_timeout=10,
        max_size=None,
    )


def refused(wb, **kw) -> str:
    with pytest.raises(websockets.exceptions.InvalidStatus) as info:
        ws_connect(wb, **kw).close()
    assert info.value.response.status_code == 403
    return info.value.response.headers.get("X-Mocpp-Refused", "")


def send(conn, **message) -> None:
    conn.send(msgspec.msgpack.encode(message))


def http_get(wb, path: str, headers: dict | None = None) -> http.client.HTTPResponse:
    c = http.client.HTTPConnection("127.0.0.1", wb.port, timeout=10)
    c.request("GET", path, headers=headers or {})
    return c.getresponse()


def update(conn, handle, value, prop: str = "value") -> None:
    send(conn, type="GuiUpdateMessage", uuid=handle._impl.uuid, updates={prop: value})


def test_foreign_origin_wrong_host_and_bad_token_are_refused(bench):
    assert refused(bench, origin="http://evil.example") == "cross-origin websocket"
    assert refused(bench, origin=f"http://localhost:{bench.port + 1}") == "cross-origin websocket"
    assert refused(bench, origin=None) == "cross-origin websocket"  # browsers always send one
    # DNS rebinding: a page of evil.example resolving to 127.0.0.1 has Host and Origin evil.example
    assert refused(bench, origin=f"http://evil.example:{bench.port}", host=f"evil.example:{bench.port}")
    assert refused(bench, token=None) == "missing or wrong token"
    assert refused(bench, token="not-the-token") == "missing or wrong token"
    with ws_connect(bench) as conn:  # own origin, token in the query
        assert conn.recv(timeout=10)  # viser replays its state: the connection is live
    with ws_connect(bench, cookie=True) as conn:  # the page's websocket carries the cookie instead
        assert conn.recv(timeout=10)

    page = http_get(bench, "/")
    assert page.status == 403 and b"token" in page.read()
    page = http_get(bench, f"/?token={bench.guard.token}")
    assert page.status == 200 and b"<html" in page.read()[:2000].lower()
    cookie = page.getheader("Set-Cookie")
    assert cookie.startswith(f"{bench.guard.cookie_name}={bench.guard.token};") and "HttpOnly" in cookie
    assert http_get(bench, "/", {"Cookie": cookie.split(";")[0]}).status == 200
    assert bench.url() == f"http://127.0.0.1:{bench.port}/?token={bench.guard.token}"


def test_no_token_keeps_the_origin_check(tmp_path):
    wb = Workbench("sphere", port=free_port(), sessions=tmp_path, settings=SMALL, verbose=False, token=None)
    try:
        assert wb.url() == f"http://127.0.0.1:{wb.port}/"
        with ws_connect(wb, token=None) as conn:
            assert conn.recv(timeout=10)
        assert refused(wb, origin="http://evil.example", token=None) == "cross-origin websocket"
    finally:
        wb.stop()


def test_values_not_offered_are_refused_and_never_used(bench, tmp_path):
    secret = tmp_path / "secret.stl"
    secret.write_bytes(trimesh.creation.box((4, 4, 4)).export(file_type="stl"))
    sha = bench.state.structure.sha256
    with client(bench) as conn:
        for value in (str(secret), str(tmp_path / "missing.stl"), "/etc/shadow"):
            n = len(bench.filter.refused)
            update(conn, bench.structure_dd, value)
            wait(lambda n=n: len(bench.filter.refused) > n, timeout=10)
            msg = bench.filter.refused[-1]
            # the same words whether the file exists or not: nothing learned about the disk
            assert msg == f"structure: {value[:40]!r} is not one of the choices offered; ignored"
        update(conn, bench.structure_dd, [str(secret)], prop="options")  # clients cannot add choices
        update(conn, bench.sessions_dd, "../../etc")
        volume = bench.settings_controls.handles["volume_scaling"]
        update(conn, volume, float("nan"))
        update(conn, volume, 1e12)
        update(conn, bench.seed_in, -5)
        update(conn, bench.stop_btn, True)  # disabled: dropped
        wait(lambda: len(bench.filter.refused) >= 8, timeout=10)
        time.sleep(0.5)
    assert bench.structure_dd.value == "sphere" and str(secret) not in bench.structure_dd.options
    assert bench.state.structure.sha256 == sha
    assert bench.sessions_dd.value == "(none)"
    assert (
        volume.value == SMALL.volume_scaling and bench.state.settings.volume_scaling == SMALL.volume_scaling
    )
    assert bench.seed_in.value == 0
    assert "only its value" in " ".join(bench.filter.refused)
    assert bench.state.error  # the operator is told, in one line
    assert "\n" not in bench.state.error


def _stl(size: float) -> bytes:
    return trimesh.creation.box((size, size, size)).export(file_type="stl")


def upload(conn, wb, name: str, data: bytes, declared: int | None = None, part: int = 512 * 1024) -> str:
    transfer = f"t-{time.monotonic_ns()}"
    parts = [data[i : i + part] for i in range(0, len(data), part)]
    send(
        conn,
        type="FileTransferStartUpload",
        source_component_uuid=wb.upload._impl.uuid,
        transfer_uuid=transfer,
        filename=name,
        mime_type="model/stl",
        part_count=len(parts),
        size_bytes=len(data) if declared is None else declared,
    )
    for i, chunk in enumerate(parts):
        send(
            conn,
            type="FileTransferPart",
            source_component_uuid=wb.upload._impl.uuid,
            transfer_uuid=transfer,
            part_index=i,
            content=chunk,
        )
    return transfer


def test_uploads_refused_early_and_kept_by_hash(bench, tmp_path):
    gui = bench.server.gui
    with client(bench) as conn:
        n = len(bench.filter.refused)
        big = os.urandom(3 * 2**20)  # over the 2 MiB limit of this server
        upload(conn, bench, "big.stl", big)
        wait(lambda: len(bench.filter.refused) > n, timeout=10)
        assert "over the 2 MiB upload limit; refused before transfer" in bench.filter.refused[-1]
        time.sleep(0.5)  # its parts have arrived and were dropped
        assert gui._current_file_upload_states == {} and bench.filter.in_flight_bytes() == 0

        n = len(bench.filter.refused)
        upload(conn, bench, "liar.stl", os.urandom(600_000), declared=1000)  # parts exceed the size
        wait(lambda: len(bench.filter.refused) > n, timeout=10)
        assert "malformed" in bench.filter.refused[-1] or "more bytes" in bench.filter.refused[-1]
        assert gui._current_file_upload_states == {}

        data = _stl(6.0)
        upload(conn, bench, "crate.stl", data)
        wait(lambda: bench.state.structure.name == "crate", timeout=30)
    sha = bench.state.structure.sha256
    kept = bench.meshes.root / f"{sha}.stl"
    assert kept.read_bytes() == data
    assert bench.structure_dd.value.startswith("upload: crate")
    assert bench.upload.value.content == b""  # the upload's bytes are not kept in the GUI state
    wait(lambda: bench.state.problem is not None and bench.state.structure.sha256 == sha, timeout=60)
    entry = bench.state.start_run("circling", {}, 0)
    wait(lambda: not entry.active, timeout=60)
    assert entry.status == "finished", entry.error
    run = json.loads((bench.state.sessions.root / entry.key / "run.json").read_text())
    assert run["structure"]["sha256"] == sha

    # a new server on the same sessions folder reopens the session on the kept mesh
    other = Workbench(
        "sphere", port=free_port(), sessions=bench.state.sessions.root, settings=SMALL, verbose=False
    )
    try:
        assert any(label.startswith("upload: crate") for label in other.structure_dd.options)
        reopened = other.state.reopen(entry.key)
        other._adopt_session_structure(reopened)
        wait(lambda: other.state.structure.sha256 == sha and other.state.problem is not None, timeout=60)
        sel = other.state.select(entry.key, reopened.front_plans()[0]["id"])
        other.state.evaluate_selection(sel)
        assert sel.evaluation["energy"] == pytest.approx(sel.plan["energy"], abs=1e-3)
    finally:
        other.stop()
    bench._load(bench._structure_by_label("sphere"))
    wait(lambda: bench.state.structure.name == "sphere" and bench.state.problem is not None, timeout=60)


def test_corrupt_session_never_breaks_the_page(bench):
    root = bench.state.sessions.root
    good = bench.state.start_run("circling", {}, 0)
    wait(lambda: not good.active, timeout=60)
    doc = json.loads((root / good.key / "run.json").read_text())
    doc["plans"][0]["id"] = "x"
    (root / "20990101-000000-bad-aaaaaa").mkdir()
    (root / "20990101-000000-bad-aaaaaa" / "run.json").write_text(json.dumps(doc))
    bench._refresh_sessions()
    assert "20990101-000000-bad-aaaaaa" not in bench.sessions_dd.options
    assert "1 unreadable" in bench.sessions_md.content and "plans[0].id" in bench.sessions_md.content
    with pytest.raises(MocppError) as info:
        bench.state.reopen("20990101-000000-bad-aaaaaa")
    assert "plans[0].id" in str(info.value) and "\n" not in str(info.value)

    # an entry that cannot be drawn (forged: it bypasses validation) is left out, the rest is drawn
    broken = RunEntry(
        "zz-broken", "nsga2", {}, 0, "#000", bench.state.structure.sha256, {}, status="reopened"
    )
    broken.front = np.array([[float("nan"), 1.0]])
    with bench.state.lock:
        bench.state.runs[broken.key] = broken
        bench.state.version += 1
    try:
        fig, keys = front_figure(bench.state)
        assert good.key in keys and broken.key not in keys and broken.error.startswith("not drawn")
        sent = bench.publisher.sent
        bench.state._bump()
        wait(lambda: bench.publisher.sent > sent, timeout=10)  # the publisher lives on
        rows, _ = bench.state.comparison_rows()
        assert good.key in {r["key"] for r in rows}
    finally:
        with bench.state.lock:
            del bench.state.runs[broken.key]
            bench.state.version += 1

    bench.state.set_error("session x: an old failure")
    bench.sessions_dd.value = good.key
    bench._on_open_session(None)
    wait(lambda: bench.state.error == "", timeout=10)  # a later success clears the old message


def test_start_twice_starts_one_run_and_stop_names_its_run(bench):
    bench.planner_dd.value = "nsga2"
    for name, value in {"generations": 100000, "pop_size": 12, "seeded": False}.items():
        bench.planner_controls.handles["nsga2"][name].value = value
    before = set(bench.state.runs)
    with client(bench) as conn:
        update(conn, bench.start_btn, True)
        update(conn, bench.start_btn, True)  # a double click
        wait(lambda: len(set(bench.state.runs) - before) >= 1, timeout=10)
        time.sleep(1.0)
        new = [bench.state.runs[k] for k in set(bench.state.runs) - before]
        assert len(new) == 1 and new[0].active
        run = new[0]
        assert run.params["pop_size"] == 12 and "pop_size 12" in run.describe()
        other = bench.state.start_run("nsga2", {"generations": 100000, "pop_size": 12}, 1)
        try:
            with bench.state.lock:
                bench.state.selection = None
            wait(lambda: bench.stop_btn.label == f"Stop {other.key[-6:]}", timeout=10)
            wait(lambda: run.updates >= 1 and len(run.live) > 0, timeout=60)
            bench.state.select_objectives(run.key, run.live[0].objectives)  # select: now it is shown
            wait(lambda: bench.stop_btn.label == f"Stop {run.key[-6:]}", timeout=10)
            update(conn, bench.stop_btn, True)
            wait(lambda: not run.active, timeout=60)
            assert run.status == "cancelled" and other.active  # only the run named on Stop
        finally:
            bench.state.stop_run(other.key)
            wait(lambda: not other.active, timeout=60)


def test_live_selection_stays_the_same_plan_after_the_run_ends(bench):
    entry = bench.state.start_run("nsga2", {"generations": 25, "pop_size": 12, "seeded": False}, 7)
    wait(lambda: entry.updates >= 2 and len(entry.live) > 2 or not entry.active, timeout=60)
    assert entry.active, "the run ended before a live selection could be made"
    rec = max(entry.live, key=lambda r: r.energy)
    sel = bench.state.select_objectives(entry.key, rec.objectives)
    waypoints = [list(p) for p in sel.plan["waypoints"]]
    assert sel.live and sel.plan_id is None
    wait(lambda: not entry.active, timeout=120)
    sel = bench.state.selection
    assert not sel.live
    if sel.gone:
        assert sel.plan_id is None and "does not hold" in sel.message
    else:
        final = next(p for p in entry.plans() if p["id"] == sel.plan_id)
        assert final["waypoints"] == waypoints == sel.plan["waypoints"]
    bench.state.evaluate_selection(sel)
    name, doc = bench.state.export_plan(expect=(entry.key, sel.uid))
    assert [[w["x"], w["y"], w["z"]] for w in doc["waypoints"]] == waypoints
    assert doc["source"] == {"run": entry.key, "plan_id": sel.plan_id, "plan_uid": sel.uid}
    assert name == (f"{entry.key}-plan{sel.plan_id}.json" if sel.plan_id is not None else name)
    with pytest.raises(MocppError, match="selection changed"):
        bench.state.export_plan(expect=(entry.key, "another-plan"))
    fig, _ = front_figure(bench.state)
    star = fig.data[-1]
    assert star.name == "selected" and (star.x[0], star.y[0]) == (
        sel.plan["coverage_score"],
        sel.plan["energy"],
    )


def _serve(tmp_path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mocpp_app",
            "serve",
            "--sessions",
            str(tmp_path / "s"),
            "--resolution",
            "64",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _address(proc: subprocess.Popen) -> str:
    line = proc.stderr.readline()
    assert line.startswith("mocpp workbench on http://127.0.0.1:"), line
    return line.split()[3]


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 0), (signal.SIGINT, 130), (signal.SIGHUP, 0)])
def test_serve_stops_cleanly_on_signals(tmp_path, sig, code):
    proc = _serve(tmp_path, "--port", "0")
    try:
        url = _address(proc)
        assert "?token=" in url
        port = int(url.split(":")[2].split("/")[0])
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # the address printed is the one bound
        proc.send_signal(sig)
        assert proc.wait(timeout=40) == code
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)  # nothing of its process group is left


def test_serve_refuses_a_taken_port_in_one_line(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _serve(tmp_path, "--port", str(port))
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.strip().splitlines() == [
        f"mocpp: error: port {port} on 127.0.0.1 is already in use; "
        "choose another with --port (0 = any free port)"
    ]
    assert not Path(tmp_path / "s").exists() or not list(Path(tmp_path / "s").iterdir())


def test_upload_units_and_up_axis(bench):
    if bench.units_dd is None:
        pytest.skip("geometry does not offer units yet")
    with client(bench) as conn:
        n = len(bench.filter.refused)
        update(conn, bench.units_dd, "furlong")
        wait(lambda: len(bench.filter.refused) > n, timeout=10)
        update(conn, bench.units_dd, "mm")
        wait(lambda: bench.units_dd.value == "mm", timeout=10)
        upload(conn, bench, "cad.stl", _stl(4000.0))  # a CAD cube in millimetres
        wait(lambda: bench.state.structure.name == "cad", timeout=30)
        assert max(bench.state.structure.extents) == pytest.approx(4.0)
        wait(lambda: "read in mm" in bench.structure_md.content, timeout=10)
        update(conn, bench.units_dd, "cm")  # re-read the kept upload with other units
        wait(lambda: max(bench.state.structure.extents) == pytest.approx(40.0), timeout=30)
        bench._load(bench._structure_by_label("sphere"))
        wait(lambda: bench.state.structure.name == "sphere", timeout=60)
        update(conn, bench.units_dd, "m")  # the sphere is bundled: nothing is re-read
        wait(lambda: bench.units_dd.value == "m", timeout=10)
    wait(lambda: bench.state.problem is not None, timeout=60)
    assert bench.state.structure.name == "sphere"
