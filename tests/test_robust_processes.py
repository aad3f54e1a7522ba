"""Coverage worker processes under faults: a killed or hung worker is replaced and its work redone
(same results), and no process outlives `mocpp plan` or a workbench, whatever stops them.

Everything is real: the GL engine in spawn-started workers, real signals, real subprocesses; psutil
reads the process tree.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import free_port

from mocpp_app.coverage.service import CoverageWorkerError, VisibilityService
from mocpp_app.errors import MocppError
from mocpp_app.settings import ModelSettings

ROOT = Path(__file__).resolve().parents[1]
PLAN_SOURCE = (ROOT / "mocpp_app" / "commands" / "plan.py").read_text()
# helper H1 makes `mocpp plan` treat SIGTERM and SIGHUP like Ctrl-C (cancel, write the run file)
PLAN_HANDLES_TERM = "SIGTERM" in PLAN_SOURCE
SETTINGS = ModelSettings(resolution=64)


# -- helpers ---------------------------------------------------------------------------------------
def workers_of(proc: psutil.Process) -> list[psutil.Process]:
    """The coverage worker processes below `proc` (spawn-started multiprocessing children)."""
    out = []
    for child in proc.children(recursive=True):
        try:
            if "spawn_main" in " ".join(child.cmdline()):
                out.append(child)
        except psutil.NoSuchProcess:
            continue
    return out


def wait_for_busy_workers(proc: psutil.Process, count: int = 2, cpu_s: float = 0.3, timeout: float = 60):
    """Wait until `count` workers have started (their parent-watch thread runs: 2+ threads) and one
    of them has since worked `cpu_s` CPU seconds (rendering)."""
    end = time.monotonic() + timeout
    started: dict[int, float] = {}
    while time.monotonic() < end:
        if not proc.is_running() or proc.status() == psutil.STATUS_ZOMBIE:
            raise AssertionError("the process ended before its workers were busy")
        ws = workers_of(proc)
        try:
            for w in ws:
                if w.pid not in started and w.num_threads() >= 2:
                    started[w.pid] = sum(w.cpu_times()[:2])
            if len(started) >= count and any(
                sum(w.cpu_times()[:2]) - started[w.pid] >= cpu_s for w in ws if w.pid in started
            ):
                return ws
        except psutil.NoSuchProcess:
            pass
        time.sleep(0.05)
    raise AssertionError(f"no {count} busy coverage workers after {timeout} s")


def assert_all_gone(procs: list[psutil.Process], timeout: float = 10.0) -> None:
    """Every process in `procs` has exited and been reaped within `timeout` seconds."""
    end = time.monotonic() + timeout
    alive = procs
    while time.monotonic() < end:
        alive = [p for p in procs if p.is_running()]
        if not alive:
            return
        time.sleep(0.05)
    desc = []
    for p in alive:
        try:
            desc.append(f"{p.pid} {p.status()} {' '.join(p.cmdline())[:80]}")
        except psutil.NoSuchProcess:
            continue
    raise AssertionError(f"left running {timeout} s after the stop: {desc}")


def wait_dead(p: psutil.Process, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if p.status() == psutil.STATUS_ZOMBIE:
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(0.01)
    raise AssertionError(f"{p.pid} still alive")


def plan_cmd(out: Path, generations: int, resolution: int = 64, workers: int = 2, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mocpp_app",
        "plan",
        "--structure",
        "sphere",
        "--planner",
        "nsga2",
        "--generations",
        str(generations),
        "--seed",
        "0",
        "--resolution",
        str(resolution),
        "--engine",
        "raster",
        "--workers",
        str(workers),
        "--quiet",
        "--out",
        str(out),
        *extra,
    ]


def popen(cmd: list[str], cwd: Path) -> subprocess.Popen:
    # A session of its own: signals meant for the process group (Ctrl-C, a closed terminal) are sent
    # to it with killpg, as a terminal would.
    return subprocess.Popen(
        cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


def plans_of(path: Path) -> list[tuple]:
    doc = json.loads(path.read_text())
    assert doc["format"] == "mocpp-run/1"
    keys = ("waypoint_ids", "coverage_score", "energy", "collisions")
    return [tuple(json.dumps(p[k]) for k in keys) for p in doc["plans"]]


# -- the service itself -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def edges(sphere_problem):
    grid = sphere_problem.grid
    ids = np.random.default_rng(0).integers(0, grid.count, (120, 2))
    return [(grid.points[a], grid.points[b]) for a, b in ids if a != b]


@pytest.fixture(scope="module")
def reference(sphere, edges):
    """The edges' visible sets computed in this process (one engine, no pool)."""
    svc = VisibilityService(sphere.vertices, sphere.faces, SETTINGS, sphere.centre, "raster")
    return svc.compute(edges)


@pytest.fixture
def service(sphere):
    lines: list[str] = []
    svc = VisibilityService(sphere.vertices, sphere.faces, SETTINGS, sphere.centre, "raster", 2, lines.append)
    svc.lines = lines  # what it reported
    yield svc
    svc.close()


def pool_workers(svc: VisibilityService) -> list[psutil.Process]:
    return [psutil.Process(p.pid) for p in svc._pool._processes.values()]


def same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_a_killed_worker_is_replaced_between_and_during_batches(service, edges, reference):
    # between two batches
    assert same(service.compute(edges[:10]), reference[:10])
    old = pool_workers(service)
    old[0].kill()
    wait_dead(old[0])  # dead, not reaped: the service's pool is its parent
    assert same(service.compute(edges[:40]), reference[:40])
    assert service.worker_restarts == 1
    # The cause, from the dead worker's exit code; rarely the executor reaps it first (then the
    # code is unknown and the line says only that a worker died).
    cause = ("killed by signal 9 (SIGKILL)", "a coverage worker died;")
    assert len(service.lines) == 1 and any(c in service.lines[0] for c in cause)
    assert "restarted the coverage workers" in service.lines[0]
    assert_all_gone(old)  # the other old worker went with its pool
    assert {p.pid for p in pool_workers(service)}.isdisjoint(p.pid for p in old)

    # during a batch (the new pool is up)
    victim = pool_workers(service)[1]
    killed = []

    def kill_soon() -> None:
        time.sleep(0.3)
        killed.append(time.monotonic())
        victim.kill()

    threading.Thread(target=kill_soon).start()
    out = service.compute(edges)  # 120 edges: about 1.5 s
    done = time.monotonic()
    assert killed and killed[0] < done
    assert same(out, reference)
    assert service.worker_restarts == 2
    assert "signal 9" in service.restart_reasons[1] or service.restart_reasons[1] == "a coverage worker died"
    assert len(service.lines) == 2


def test_hung_workers_are_killed_and_replaced(service, edges, reference):
    service.compute(edges[:4])
    stopped = pool_workers(service)
    for p in stopped:
        p.suspend()  # SIGSTOP: alive, never answering
    service.piece_timeout_s, service.frame_timeout_s = 1.5, 0.0
    t0 = time.monotonic()
    out = service.compute(edges[:30])
    assert same(out, reference[:30])
    assert time.monotonic() - t0 < 30
    assert service.worker_restarts == 1 and "gave no answer within 1.5 s" in service.restart_reasons[0]
    assert_all_gone(stopped, timeout=5)


def test_repeated_deaths_end_with_one_clear_error(service, edges):
    me = psutil.Process()
    stop = threading.Event()

    def kill_every_worker() -> None:  # every new worker dies as soon as it exists (an OOM loop)
        while not stop.is_set():
            for p in workers_of(me):
                with contextlib.suppress(psutil.NoSuchProcess):
                    p.kill()
            time.sleep(0.02)

    killer = threading.Thread(target=kill_every_worker)
    killer.start()
    try:
        with pytest.raises(CoverageWorkerError) as err:
            service.compute(edges[:40])
    finally:
        stop.set()
        killer.join()
    assert isinstance(err.value, MocppError)  # the CLI shows it as one line, exit 2
    msg = str(err.value)
    assert "\n" not in msg and "failed 4 times in one batch" in msg and "signal 9" in msg
    assert service.worker_restarts == 4 and len(service.lines) == 3  # restarts 1-3 reported, then given up
    assert not workers_of(me)


def test_a_worker_that_cannot_make_its_engine_is_not_retried(sphere):
    svc = VisibilityService(sphere.vertices, sphere.faces, SETTINGS, sphere.centre, "nope", 2)
    try:
        with pytest.raises(CoverageWorkerError, match="could not make its coverage engine"):
            svc.compute([(np.array([0.0, -15, 0]), np.array([0.0, -15, 3]))])
        assert svc.worker_restarts == 0
    finally:
        svc.close()


def test_close_mid_batch_stops_the_workers_at_once(service, edges):
    service.compute(edges[:4])
    ws = pool_workers(service)
    result: list = []

    def run() -> None:
        try:
            service.compute(edges)
        except CoverageWorkerError as exc:
            result.append(exc)

    t = threading.Thread(target=run)
    t.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    service.close()
    assert time.monotonic() - t0 < service.close_grace_s + 2
    t.join(10)
    assert not t.is_alive() and result and "stopped" in str(result[0])
    assert_all_gone(ws, timeout=1)
    assert service.worker_restarts == 0


EXIT_SCRIPT = textwrap.dedent(
    """
    import os, signal, threading, time
    import numpy as np
    from mocpp_app.coverage.service import VisibilityService
    from mocpp_app.geometry.structure import load_structure
    from mocpp_app.settings import ModelSettings

    def main():
        s = load_structure("sphere")
        svc = VisibilityService(s.vertices, s.faces, ModelSettings(resolution=64), s.centre, "raster", 2)
        t = np.linspace(0, 2 * np.pi, 60)
        ring = np.stack([15 * np.cos(t), 15 * np.sin(t), np.zeros_like(t)], axis=1)
        edges = list(zip(ring[:-1], ring[1:]))
        svc.compute(edges[:2])
        for p in svc._pool._processes.values():
            os.kill(p.pid, signal.SIGSTOP)  # hung workers
        threading.Thread(target=svc.compute, args=(edges,), daemon=True).start()
        print("hung", flush=True)
        input()  # the test has seen the process tree
        print("exiting", flush=True)  # without close(): the exit hook must stop the workers

    if __name__ == "__main__":
        main()
    """
)


def test_exit_without_close_stops_even_hung_workers(tmp_path):
    script = tmp_path / "exit.py"
    script.write_text(EXIT_SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=tmp_path,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    parent = psutil.Process(proc.pid)
    assert proc.stdout.readline() == "hung\n"  # the workers exist and are stopped
    tree = parent.children(recursive=True)
    assert len(workers_of(parent)) == 2
    proc.stdin.write("\n")
    proc.stdin.flush()
    assert proc.stdout.readline() == "exiting\n"
    t0 = time.monotonic()
    proc.communicate(timeout=30)  # the interpreter would otherwise wait for the hung pieces forever
    assert time.monotonic() - t0 < VisibilityService.close_grace_s + 5
    assert proc.returncode == 0
    assert_all_gone(tree, timeout=5)


# -- mocpp plan ------------------------------------------------------------------------------------
def test_plan_with_a_killed_worker_gives_the_undisturbed_plans(tmp_path):
    ref_out, out = tmp_path / "ref.json", tmp_path / "run.json"
    # undisturbed, in one process (one engine gives the same sets as a pool: test_problem checks it)
    ref = popen(plan_cmd(ref_out, 10, 64, 1), tmp_path)
    proc = popen(plan_cmd(out, 10, 64), tmp_path)
    parent = psutil.Process(proc.pid)
    first = wait_for_busy_workers(parent)
    tree = parent.children(recursive=True)
    victim = first[0]
    victim.kill()
    end = time.monotonic() + 60
    while time.monotonic() < end and len({w.pid for w in workers_of(parent)} - {w.pid for w in first}) < 2:
        time.sleep(0.05)
    tree += workers_of(parent)  # the new pool's workers
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert_all_gone(tree, timeout=5)  # the normal end leaves nothing behind, old pool or new
    ref_stdout, ref_stderr = ref.communicate(timeout=120)
    assert ref.returncode == 0, ref_stderr
    restart_lines = [line for line in stderr.splitlines() if "restarted the coverage workers" in line]
    assert len(restart_lines) == 1
    assert f"coverage worker {victim.pid} was killed by signal 9 (SIGKILL)" in restart_lines[0]
    assert "Traceback" not in stderr
    assert plans_of(out) == plans_of(ref_out)


STOPS = [
    ("SIGINT", signal.SIGINT, True),  # Ctrl-C: to the whole process group
    ("SIGHUP", signal.SIGHUP, True),  # the terminal closed: to the whole process group
    ("SIGTERM", signal.SIGTERM, False),
    ("SIGKILL", signal.SIGKILL, False),
]


def test_plan_stopped_by_any_signal_leaves_no_process(tmp_path):
    """One run per way of stopping, all at once (each mostly waits on one core)."""
    runs = {}
    for name, _, _ in STOPS:
        (tmp_path / name).mkdir()
        out = tmp_path / name / "run.json"
        runs[name] = (popen(plan_cmd(out, 100000, 64, 2, "--no-seeded", "--pop-size", "8"), tmp_path), out)
    trees = {}
    for name, signum, group in STOPS:
        proc = runs[name][0]
        parent = psutil.Process(proc.pid)
        wait_for_busy_workers(parent)
        trees[name] = parent.children(recursive=True)
        assert any("resource_tracker" in " ".join(p.cmdline()) for p in trees[name])  # it must go too
        stdout_pipe = os.readlink(f"/proc/{proc.pid}/fd/1")
        # A worker's stdout is its stderr, never the parent's stdout, once it has started (its
        # initializer redirects fd 1 before it starts its parent-watch thread: 2+ threads). A worker
        # still in spawn's bootstrap holds the inherited fd (a fresh-clone CI run met one once).
        started = [w for w in workers_of(parent) if w.num_threads() >= 2]
        assert len(started) >= 2
        for w in started:
            assert os.readlink(f"/proc/{w.pid}/fd/1") == os.readlink(f"/proc/{w.pid}/fd/2") != stdout_pipe
        if group:
            os.killpg(proc.pid, signum)
        else:
            os.kill(proc.pid, signum)
    for name, signum, _ in STOPS:
        proc, out = runs[name]
        # stdout and stderr reach EOF only when no process holds them any more: `| tee` returns
        stdout, stderr = proc.communicate(timeout=60)
        assert_all_gone(trees[name], timeout=5)
        assert "Traceback" not in stderr, (name, stderr)
        if signum == signal.SIGINT or (PLAN_HANDLES_TERM and signum in (signal.SIGTERM, signal.SIGHUP)):
            assert proc.returncode == 128 + signum, (name, stderr)
            assert plans_of(out), name  # the cancelled run's file is written
        elif signum == signal.SIGKILL:
            assert proc.returncode == -signal.SIGKILL


# -- the workbench ---------------------------------------------------------------------------------
BENCH_SCRIPT = textwrap.dedent(
    """
    import faulthandler, signal, sys, time
    from mocpp_app.app.server import Workbench
    from mocpp_app.settings import ModelSettings

    # As from a terminal, whatever the test process passed on (an ignored or blocked SIGINT is
    # inherited across exec); SIGUSR1 dumps every thread's stack if the test sees a hang.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a blocked mask is inherited too
    faulthandler.register(signal.SIGUSR1, all_threads=True)

    def main():
        bench = Workbench(structure="sphere", port=int(sys.argv[2]), sessions=sys.argv[1],
                          settings=ModelSettings(resolution=64), engine="raster", workers=2, verbose=False)
        try:
            while bench.state.grid_status != "ready":
                time.sleep(0.05)
            bench.state.start_run("nsga2", {"pop_size": 8, "seeded": False, "generations": 100000}, 0)
            print("run started", flush=True)
            while True:  # in 1 s slices, as `mocpp serve` waits: a signal that another thread took
                time.sleep(1.0)  # is only acted on when the main thread next wakes
        finally:  # as `mocpp serve` does
            bench.stop()

    if __name__ == "__main__":
        main()
    """
)


def test_workbench_stopped_leaves_no_process(tmp_path):
    """Ctrl-C (what `mocpp serve` gets from a terminal: it stops the workbench) and SIGKILL (nothing
    runs in the dying process; an unhandled SIGTERM is the same) on two workbenches at once, each
    with a run and two workers."""
    script = tmp_path / "bench.py"
    script.write_text(BENCH_SCRIPT)
    benches = {}
    for sig in (signal.SIGINT, signal.SIGKILL):
        sessions = tmp_path / f"sessions-{sig.name}"
        benches[sig] = popen([sys.executable, str(script), str(sessions), str(free_port())], tmp_path)
    trees = {}
    for sig, proc in benches.items():
        parent = psutil.Process(proc.pid)
        wait_for_busy_workers(parent)
        trees[sig] = parent.children(recursive=True)
        assert len(workers_of(parent)) >= 2
        os.kill(proc.pid, sig)
    for sig, proc in benches.items():
        # A loaded CI host (two workbenches, four workers, other tests) once needed over 60 s here.
        try:
            stdout, stderr = proc.communicate(timeout=180)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGUSR1)  # every thread's stack, to say where it hangs
            time.sleep(2.0)
            proc.kill()
            stdout, stderr = proc.communicate(timeout=30)
            pytest.fail(f"the {sig.name} workbench did not exit within 180 s; its threads:\n{stderr[-6000:]}")
        assert "run started" in stdout, (sig.name, stderr)
        assert_all_gone(trees[sig], timeout=5)
    assert benches[signal.SIGKILL].returncode == -signal.SIGKILL


def test_plan_whose_workers_keep_dying_keeps_the_front_found_so_far(tmp_path):
    """After the first generation every new coverage worker is killed: the run ends with one error
    line, exit 2, and a valid run file holding the front found so far, with the reason."""
    out, sessions = tmp_path / "run.json", tmp_path / "sessions"
    proc = popen(plan_cmd(out, 400, 128, 2, "--sessions", str(sessions)), tmp_path)
    parent = psutil.Process(proc.pid)
    try:
        end = time.monotonic() + 120  # the session file appears with the first generation's front
        while time.monotonic() < end and not list(sessions.glob("*/run.json")):
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        while proc.poll() is None and time.monotonic() < end + 120:
            for w in workers_of(parent):
                with contextlib.suppress(psutil.NoSuchProcess):
                    w.kill()
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    errors = [line for line in stderr.splitlines() if line.startswith("mocpp: error:")]
    assert proc.returncode == 2 and len(errors) == 1, stderr
    assert "the run ended early" in errors[0] and "Traceback" not in stderr
    doc = json.loads(out.read_text())
    assert doc["format"] == "mocpp-run/1" and doc["cancelled"] is True and doc["plans"]
    assert "coverage worker" in doc["extra"]["stopped_by"]
    assert any(p["nondominated"] for p in doc["plans"])
