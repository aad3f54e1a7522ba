"""Refitting the planning proxy's area model on the plans the search is ranking.

problem.calibrate_proxy fits, before the search, how much of a proxy-covered region the full mesh
really shows (alpha x interior + beta x rim proxy weight) on random edges and their unions. The
front's plans are not like those: longer, their unions larger, and chosen because their proxy scores
are good (so where the proxy flatters them). Fitted on random edges, the model was off by up to 0.016
in coverage score on a 2M-triangle scan's final front, about 0.005 too good on average; fitted on
front plans, under 0.009. So every RECALIBRATE_EVERY generations (and at generation 0) the current
front is scored on the full mesh (rendering only edges not seen yet; the final re-scoring reuses
those still in the front) and the model is refitted on the front's plans.
Once the model in use already matched the front it was refitted on (worst error under
SETTLED_ERROR of the area), the next refit waits twice as long (each refit renders the new front's
edges on the full mesh: 95 s of a 2M-triangle scan's 256 s search, bench dense). On that scan the
model stays 0.003-0.007 off after generation 100, so it backs off once (at 100) and the refits go on.
The search then ranks with the new model (the planner re-scores what it holds: the edges are cached,
so that is cheap), and the scores a run reports as the proxy's are those of the model in use at its end.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

RECALIBRATE_EVERY = 50  # generations between refits of the proxy's area model on the front
MIN_PLAN_SAMPLES = 4  # no refit on fewer front plans than this (the pre-search fit stays)
# Model off by at most this (fraction of the area) on the front it is refitted on: back off (under half
# the 0.01 a final front is held to).
SETTLED_ERROR = 0.004


class ProxyRefit:
    """The refits of one run: per plan scored on the full mesh, (proxy interior and rim weight,
    full-mesh covered area), and what each refit found (problem.proxy_model["refits"])."""

    def __init__(self, problem, every: int | None = None) -> None:
        self.problem = problem
        self.every = int(RECALIBRATE_EVERY if every is None else every)
        self.samples: dict[tuple, tuple[float, float, float]] = {}
        self.seconds = 0.0
        self.interval = self.every  # generations until the next refit (doubles while settled)
        self.next_generation = 0

    @property
    def active(self) -> bool:
        return getattr(self.problem, "proxy", None) is not None and self.every > 0

    def due(self, generation: int) -> bool:
        return self.active and generation >= self.next_generation

    def _schedule(self, generation: int, settled: bool) -> None:
        self.interval = self.interval * 2 if settled else self.every
        self.next_generation = generation + max(1, self.interval)

    def refit(self, generation: int, genomes: Sequence[Sequence[int]]) -> bool:
        """Score `genomes` (the current front) on the full mesh (those not scored before) and refit
        alpha, beta on them; True when the model changed (the caller then re-scores what it holds)."""
        problem = self.problem
        if not self.active or not genomes:
            return False
        t0 = time.perf_counter()
        full = problem.full()
        edges_before = full.visibility.edges_computed
        fresh = [list(g) for g in genomes if _key(g) not in self.samples]
        if fresh:
            truths = full.evaluate_many(fresh)
            for g, f, ev in zip(fresh, plan_features(problem, fresh), truths):
                self.samples[_key(g)] = (*f, float(ev.covered_area))
        model = problem.proxy_model or {}
        rows = [self.samples[_key(g)] for g in genomes]  # the front now: the plans being ranked
        x = np.array([r[:2] for r in rows], dtype=float).reshape(-1, 2)
        y = np.array([r[2] for r in rows], dtype=float)
        if len(y) < MIN_PLAN_SAMPLES or not np.isfinite(x).all():
            self.seconds += time.perf_counter() - t0
            self._schedule(generation, settled=False)
            return False
        (alpha, beta), *_ = np.linalg.lstsq(x, y, rcond=None)
        alpha, beta = round(float(np.clip(alpha, 0.0, 1.5)), 6), round(float(np.clip(beta, 0.0, 1.5)), 6)
        total = float(problem.face_areas.sum())
        before = x @ [model.get("alpha", 1.0), model.get("beta", 1.0)] - y
        after = x @ [alpha, beta] - y
        self.seconds += time.perf_counter() - t0
        worst_before = float(np.abs(before).max()) / total
        self._schedule(generation, settled=worst_before <= SETTLED_ERROR)
        entry = {
            "generation": int(generation),
            "alpha": alpha,
            "beta": beta,
            "plans": len(rows),
            "plans_scored_on_full": len(self.samples),
            "new_full_edges": full.visibility.edges_computed - edges_before,
            "worst_abs_error_before": round(worst_before, 6),
            "worst_abs_error_after": round(float(np.abs(after).max()) / total, 6),
            "next_generation": self.next_generation,
        }
        changed = (alpha, beta) != (model.get("alpha"), model.get("beta"))
        problem.proxy_model = {
            **model,
            "alpha": alpha,
            "beta": beta,
            "refits": [*model.get("refits", []), entry],
            "refit_s": round(self.seconds, 3),
        }
        return changed


def plan_features(problem, plans: Sequence) -> list[tuple[float, float]]:
    """Per plan, the (interior, rim) proxy weight it covers: problem._proxy_covered_area's terms."""
    areas, out = problem.face_areas, []
    for ev in problem.evaluate_many(list(plans)):  # edges the search has rendered: cached
        rim = problem._rim(ev.covered)
        out.append((float(areas[ev.covered & ~rim].sum()), float(areas[rim].sum())))
    return out


def _key(genome: Sequence[int]) -> tuple:
    return tuple(int(v) for v in genome)


def refit_summary(model: dict[str, Any] | None) -> str:
    """One line on the refits a run made, or "" (none)."""
    refits = (model or {}).get("refits") or []
    if not refits:
        return ""
    last = refits[-1]
    return (
        f"{len(refits)} refits of the proxy model on the front (last at generation {last['generation']}:"
        f" alpha {last['alpha']:.3f}, beta {last['beta']:.3f}, {last['plans']} plans),"
        f" {model['refit_s']:.1f} s"
    )
