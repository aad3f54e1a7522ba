"""How much CPU the machine actually gave a benchmark: on a shared virtual machine the hypervisor takes
time away ("steal"), and a run that was slow for that reason should say so next to its figures."""

from __future__ import annotations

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
