"""How much CPU the machine actually gave a benchmark: on a shared virtual machine the hypervisor takes
time away ("steal"), and a run that was slow for that reason should say so next to its figures."""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def cpu_times() -> list[int] | None:
    """Aggregate CPU jiffies (user nice system idle iowait irq softirq steal), None off Linux."""
    try:
        fields = PROC_STAT.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if fields[0] != "cpu" or len(fields) < 9:
        return None
    return [int(x) for x in fields[1:9]]


def cpu_share_line(start: list[int] | None, end: list[int] | None) -> str:
    """'host_cpu busy 61% idle 9% steal 30%' between two cpu_times() readings."""
    if start is None or end is None:
        return "host_cpu unknown (no /proc/stat)"
    d = [b - a for a, b in zip(start, end)]
    total = max(sum(d), 1)
    idle = d[3] + d[4]
    steal = d[7]
    busy = total - idle - steal
    return f"host_cpu busy {busy / total:.0%} idle {idle / total:.0%} steal {steal / total:.0%}"


def tree_cpu_seconds() -> float | None:
    """CPU seconds (user + system) used so far by this process and its live descendants (the coverage
    workers), from /proc; None off Linux. Unlike wall time it does not count what the hypervisor or
    other processes took, so a ratio of two runs' deltas holds on a loaded host."""
    try:
        parent: dict[int, int] = {}
        ticks: dict[int, int] = {}
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
            except OSError:  # it exited meanwhile
                continue
            fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
            pid = int(entry.name)
            parent[pid] = int(fields[1])
            ticks[pid] = int(fields[11]) + int(fields[12])  # utime, stime
        hz = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    me = os.getpid()
    if me not in ticks:
        return None
    tree, todo = {me}, [me]
    children: dict[int, list[int]] = {}
    for pid, ppid in parent.items():
        children.setdefault(ppid, []).append(pid)
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in tree:
                tree.add(child)
                todo.append(child)
    return sum(ticks[p] for p in tree) / hz


@dataclass
class ChildRun:
    """What a benchmark's fresh child process did: exit code, wall seconds, peak RSS (its own, from
    wait4), whether the timeout killed it, its stdout and the last non-empty line of its stderr."""

    returncode: int
    seconds: float
    peak_rss_mb: float
    timed_out: bool
    stdout: str
    last_error: str


def run_child(
    command: list[str],
    timeout: float,
    env: dict[str, str] | None = None,
    preexec_fn: Callable[[], None] | None = None,
) -> ChildRun:
    """Run `command` in its own session, killing its whole group at `timeout` seconds; the peak RSS is
    the child's own (a fresh process, so a benchmark's figure is not the parent's high-water mark)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            command, stdout=out, stderr=err, env=env, preexec_fn=preexec_fn, start_new_session=True
        )
        timed_out = False
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - t0 > timeout:
                os.killpg(proc.pid, signal.SIGKILL)
                timed_out = True
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    lines = [x for x in stderr.strip().splitlines() if x.strip()]
    last = lines[-1][:300] if lines else ""
    return ChildRun(proc.returncode, seconds, usage.ru_maxrss / 1024.0, timed_out, stdout, last)
