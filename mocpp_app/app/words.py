"""How the workbench says things in one line: errors, durations, run progress, Markdown-safe text."""

from __future__ import annotations


def one_line(exc: BaseException) -> str:
    """An exception as the first line of its message (at most 200 characters), for the page."""
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
