"""Moved to `mocpp_app.coverage.reachable` (reachable coverage renders views: a coverage question).

This name stays for scripts and callers not yet moved (commands/grid.py, commands/info.py); it
resolves lazily, so importing `mocpp_app.geometry` never imports the coverage layer.
"""

from __future__ import annotations

from typing import Any


def __getattr__(name: str) -> Any:
    from mocpp_app.coverage import reachable as _reachable

    return getattr(_reachable, name)
