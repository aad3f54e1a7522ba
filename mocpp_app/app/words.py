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
    status: str,
    pct: float,
    frac: float | None,
    elapsed: float,
    generation: int,
    params: dict[str, Any],
    evaluations: int = 0,
) -> str:
    """ "running: 42 % · about 1 min 10 s left", "cancelled at generation 210 of 400" (evaluations
    for budgets in evaluations, f values × starts for the sampling planner), "finished".

    A cancelled run is never said to be complete: without a count to name it says the percent
    reached, below 100."""
    if status == "running":
        if frac is None or frac <= 0:
            return f"running · {duration(elapsed)} so far"
        left = elapsed * (1.0 - frac) / frac
        return f"running: {min(pct, 99.0):.0f} % · about {duration(left)} left"
    if status == "cancelled":
        return "cancelled " + stopped_at(pct, generation, params, evaluations)
    return status


def stopped_at(pct: float, generation: int, params: dict[str, Any], evaluations: int = 0) -> str:
    """Where a stopped run got to, by what its budget counts."""
    if params.get("generations"):
        return f"at generation {generation} of {params['generations']}"
    if params.get("evaluations"):
        return f"at evaluation {min(evaluations, int(params['evaluations']))} of {params['evaluations']}"
    if "f_count" in params or "f" in params:  # the sampling planner: one plan per (f value, start)
        n_f = len(params.get("f") or ()) or int(params.get("f_count") or 0)
        n_starts = 1 if params.get("start") else int(params.get("starts") or 1)
        if n_f:
            return (
                f"after {generation} of {n_f * n_starts} plans ({n_f} f values × {n_starts} "
                f"start{'s' if n_starts != 1 else ''})"
            )
    return f"at {min(float(pct), 99.0):.0f} %"
