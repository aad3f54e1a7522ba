"""Genome operators shared by the evolutionary planners (NSGA-II and MOEA/D).

A genome is a list of waypoint IDs. Every operator takes an explicit `random.Random`, so a run is
reproducible from its seed and never touches global random state.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mocpp_app.energy import path_energies

MIN_LENGTH = 2
MAX_RANDOM_LENGTH = 15


def random_plan(
    rng: random.Random, n_ids: int, low: int = MIN_LENGTH, high: int = MAX_RANDOM_LENGTH
) -> list[int]:
    """A random genome: length uniform in [low, high], IDs uniform in 0..n_ids-1, repaired."""
    plan = [rng.randrange(n_ids) for _ in range(rng.randint(low, high))]
    return repair(rng, plan, n_ids)


def messy_crossover(rng: random.Random, a: Sequence[int], b: Sequence[int]) -> tuple[list[int], list[int]]:
    """Messy one-point crossover with a separate cut per parent, cuts in 1..len so that no child is
    ever empty (DEAP's cxMessyOnePoint may cut at 0): a[:i] + b[j:] and b[:j] + a[i:]."""
    i = rng.randint(1, len(a))
    j = rng.randint(1, len(b))
    return list(a[:i]) + list(b[j:]), list(b[:j]) + list(a[i:])


def mutate(rng: random.Random, plan: Sequence[int], n_ids: int, insert: bool | None = None) -> list[int]:
    """The published mutation, 50/50 (unless `insert` says which): insert a random ID at a random
    position, or delete a random waypoint (only if len > 2)."""
    out = list(plan)
    if (rng.random() < 0.5) if insert is None else insert:
        out.insert(rng.randint(0, len(out)), rng.randrange(n_ids))
    elif len(out) > MIN_LENGTH:
        del out[rng.randrange(len(out))]
    return out


MUTATIONS = ("reference", "local", "smooth")


@dataclass(frozen=True, eq=False)
class GreedyShift:
    """Moves one waypoint to whichever of itself and its lattice neighbours makes the path around it
    (two edges either side) cheapest, its new edges clear of the safety buffer. Evolved plans zig-zag
    between lattice levels; each of these steps straightens one corner, and selection keeps it only
    if the coverage holds."""

    points: np.ndarray  # (N, 3) waypoint positions
    neighbours: tuple[np.ndarray, ...]
    w_trans: float
    w_rot: float
    clear: Callable[[np.ndarray, np.ndarray], np.ndarray]  # segments a-b clear of the buffer?

    @classmethod
    def of(cls, problem, neighbours: tuple[np.ndarray, ...]) -> GreedyShift:
        s = problem.settings

        def clear(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return problem.distance.segments_clear(a, b, s.safety_buffer)

        return cls(problem.grid.points, neighbours, s.w_trans, s.w_rot, clear)

    def __call__(self, plan: Sequence[int], i: int) -> int:
        """The best ID for waypoint i of `plan` (its own ID when nothing is cheaper)."""
        wid = int(plan[i])
        adjacent = [int(plan[k]) for k in (i - 1, i + 1) if 0 <= k < len(plan)]
        cand = np.r_[wid, self.neighbours[wid]].astype(np.int64)
        cand = cand[(cand == wid) | ~np.isin(cand, adjacent)]  # no zero-length edge
        lo, hi = max(0, i - 2), min(len(plan), i + 3)
        paths = np.repeat(np.asarray(plan[lo:hi], dtype=np.int64)[None], len(cand), axis=0)
        paths[:, i - lo] = cand
        energy = path_energies(self.points[paths], self.w_trans, self.w_rot)
        better = np.flatnonzero(energy < energy[0])  # cheaper than staying put
        if len(better) == 0:  # (always so for a one-waypoint plan: nothing to collide with)
            return wid
        better = better[np.argsort(energy[better], kind="stable")]  # the cheapest clear one wins
        starts = np.repeat(self.points[cand[better]], len(adjacent), axis=0)
        ok = self.clear(starts, self.points[np.tile(adjacent, len(better))])
        ok = ok.reshape(len(better), len(adjacent)).all(axis=1)
        return int(cand[better[np.argmax(ok)]]) if ok.any() else wid


@dataclass(frozen=True, eq=False)
class Mutation:
    """The per-individual mutation of a run.

    `reference` is the published one (`mutate`). `local` adds two moves that keep a plan's shape, each
    as likely as the random insert and the delete: shift a waypoint to one of its lattice neighbours,
    or insert a neighbour of an adjacent waypoint. A random ID lands anywhere in the grid, so a random
    insert into a good plan is nearly always a long detour; local moves tighten a plan step by step.
    `smooth` adds a fifth, equally likely move to those four: the energy-greedy shift (GreedyShift) of
    a waypoint, drawn among those where it changes something.
    """

    n_ids: int
    neighbours: tuple[np.ndarray, ...] = ()  # per ID, its lattice neighbours (CandidateGrid.neighbours)
    kind: str = "reference"
    greedy: GreedyShift | None = None  # the `smooth` kind's straightening move

    def __post_init__(self) -> None:
        if self.kind not in MUTATIONS:
            raise ValueError(f"mutation must be one of {MUTATIONS}, got {self.kind!r}")
        if self.kind != "reference" and len(self.neighbours) != self.n_ids:
            raise ValueError(f"{self.kind} mutation needs the lattice neighbours of every ID")
        if self.kind == "smooth" and self.greedy is None:
            raise ValueError("smooth mutation needs a GreedyShift")

    @classmethod
    def of(cls, problem, kind: str) -> Mutation:
        """The mutation `kind` on a problem's grid."""
        if kind == "reference":
            return cls(problem.grid.count)
        neighbours = problem.grid.neighbours()
        greedy = GreedyShift.of(problem, neighbours) if kind == "smooth" else None
        return cls(problem.grid.count, neighbours, kind, greedy)

    def __call__(self, rng: random.Random, plan: Sequence[int]) -> list[int]:
        if self.kind == "reference":
            return mutate(rng, plan, self.n_ids)
        move = rng.random() * (5 if self.kind == "smooth" else 4)  # which move, each equally likely
        if move < 2:  # random insert or delete
            return mutate(rng, plan, self.n_ids, insert=move < 1)
        out = list(plan)
        if move < 3:  # shift
            i = rng.randrange(len(out))
            out[i] = self._step(rng, out[i])
        elif move < 4:  # insert next to the waypoint before or after the gap
            i = rng.randint(0, len(out))
            before = i > 0 and (i == len(out) or rng.random() < 0.5)
            out.insert(i, self._step(rng, out[i - 1] if before else out[i]))
        else:  # straighten one corner: the first, in random order, that a neighbour makes cheaper
            assert self.greedy is not None
            for i in rng.sample(range(len(out)), len(out)):
                best = self.greedy(out, i)
                if best != out[i]:
                    out[i] = best
                    break
        return out

    def _step(self, rng: random.Random, wid: int) -> int:
        """A random lattice neighbour of waypoint `wid` (a random ID if it has none)."""
        near = self.neighbours[wid]
        return int(near[rng.randrange(len(near))]) if len(near) else rng.randrange(self.n_ids)


def dedupe(plan: Sequence[int]) -> list[int]:
    """Consecutive duplicate IDs removed (a zero-length edge means nothing)."""
    out: list[int] = []
    for v in plan:
        if not out or v != out[-1]:
            out.append(int(v))
    return out


def repair(rng: random.Random, plan: Sequence[int], n_ids: int) -> list[int]:
    """Consecutive duplicates removed, then random IDs appended until the plan has two waypoints."""
    out = dedupe(plan)
    while len(out) < MIN_LENGTH:
        v = rng.randrange(n_ids)
        if not out or v != out[-1]:
            out.append(v)
    return out
