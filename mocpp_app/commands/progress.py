"""A progress bar on stderr for planner runs (generation, evaluations, hypervolume, ETA).

Reusable by any command that runs planners: feed it `Progress` objects; it is silent with quiet=True.
The bar advances by the fraction of the termination budget, so tqdm's ETA follows the tightest limit.
"""

from __future__ import annotations

import sys
from typing import Any

from tqdm import tqdm

from mocpp_app.planners.base import Progress

STEPS = 1000


class PlanProgressBar:
    """tqdm bar driven by Progress reports; use as a context manager and pass `update` as callback."""

    def __init__(self, description: str, quiet: bool = False, **tqdm_kwargs: Any) -> None:
        self.quiet = quiet
        self._bar = (
            None
            if quiet
            else tqdm(
                total=STEPS,
                desc=description,
                file=sys.stderr,
                unit="",
                dynamic_ncols=True,
                # Redirected to a file or a CI log: a line every 10 s, not ten a second.
                mininterval=0.1 if sys.stderr.isatty() else 10.0,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]{postfix}",
                **tqdm_kwargs,
            )
        )
        self.last: Progress | None = None
        self._tty = sys.stderr.isatty()

    def update(self, progress: Progress) -> None:
        """Show one Progress: move the bar to its fraction, print gen/evals/HV as the postfix."""
        self.last = progress
        if self._bar is None:
            return
        if progress.fraction is not None:
            target = int(round(progress.fraction * STEPS))
            if target > self._bar.n:
                self._bar.update(target - self._bar.n)
        self._bar.set_postfix_str(
            f"gen {progress.generation} evals {progress.evaluations} hv {progress.hypervolume:.3f}",
            refresh=self._tty,  # in a log, the bar's own mininterval decides when a line is written
        )

    __call__ = update

    def write(self, message: str) -> None:
        """A line above the bar (or nothing when quiet)."""
        if not self.quiet:
            tqdm.write(message, file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> PlanProgressBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def register(sub) -> None:
    """Not a subcommand: cli.build_parser calls register() on every commands module, so a no-op."""
