"""How the workbench says things in one line: errors, durations, run progress, Markdown-safe text."""

from __future__ import annotations

from typing import Any


def one_line(exc: BaseException) -> str:
    """An exception as the first line of its message (at most 200 characters), for the page."""
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def md_escape(text: object) -> str:
    """Text put into the page's Markdown as it is (no table cells broken, no HTML)."""
    return str(text).replace("|", "\\|").replace("<", "&lt;")


def duration(seconds: float) -> str:
    """ "1 min 10 s", "42 s"."""
    seconds = max(0.0, float(seconds))
    if seconds >= 60:
        return f"{int(seconds // 60)} min {seconds % 60:.0f} s"
    return f"{seconds:.0f} s"


def progress_words(
    status: str, pct: float, frac: float | None, elapsed: float, generation: int, params: dict[str, Any]
) -> str:
    """ "running: 42 % · about 1 min 10 s left", "cancelled at generation 210 of 400", "finished"."""
    total = params.get("generations")
    if status == "running":
        if frac is None or frac <= 0:
            return "running"
        left = elapsed * (1.0 - frac) / frac
        return f"running: {pct:.0f} % · about {duration(left)} left"
    if status == "cancelled":
        if total:
            return f"cancelled at generation {generation} of {total}"
        return f"cancelled at {pct:.0f} %"
    return status
