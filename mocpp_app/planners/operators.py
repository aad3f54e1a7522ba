"""Genome operators and bookkeeping shared by the evolutionary planners (NSGA-II and MOEA/D).

A genome is a list of waypoint IDs. Every operator takes an explicit `random.Random`, so a run is
reproducible from its seed and never touches global random state.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import moocore
import numpy as np

from mocpp_app.energy import path_energies
from mocpp_app.planners.base import PlannerResult, PlanRecord, Progress, ProgressCallback, Termination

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


def objectives(ev, energy_cap: float | None) -> tuple[float, float]:
    """Selection objectives of an Evaluation; with a cap (the reference code's rule), a plan costing
    more than the densest circling plan gets the worst coverage score, 1.0. Reported scores stay true."""
    coverage = ev.coverage_score
    if energy_cap is not None and ev.energy > energy_cap:
        coverage = 1.0
    return (float(coverage), float(ev.energy))


def plan_record(problem, genome: Sequence[int], ev) -> PlanRecord:
    """The PlanRecord of an evaluated genome (its true scores)."""
    pts, ids = problem.positions(list(genome))
    return PlanRecord(pts, tuple(int(i) for i in ids), ev.coverage_score, ev.energy, ev.collisions)


def initial_genomes(
    rng: random.Random, n: int, n_ids: int, pool: list[list[int]], p_seeded: float
) -> tuple[list[list[int]], int]:
    """n genomes: each, with probability p_seeded, a copy of a pool plan (drawn with replacement),
    else random. Returns the genomes and how many were seeded."""
    out, seeded = [], 0
    for _ in range(n):
        if pool and rng.random() < p_seeded:
            out.append(list(pool[rng.randrange(len(pool))]))
            seeded += 1
        else:
            out.append(random_plan(rng, n_ids))
    return out, seeded


@dataclass(frozen=True)
class EvolutionStart:
    """What both evolutionary planners begin from (computed once per run)."""

    n_ids: int  # candidate waypoints: genome IDs are 0..n_ids-1
    reference_point: tuple[float, float]  # hypervolume reference of the structure
    energy_cap: float | None  # energy of the densest circling plan, when capping is on
    genomes: list[list[int]]  # the initial population
    n_seeded: int  # how many of them are seed-pool plans
    mutation: Mutation  # the run's mutation operator


def evolution_start(problem, params: dict, rng: random.Random, n: int) -> EvolutionStart:
    """The initial genomes (seeded with p_seeded when `seeded`, from the circling sweeps and, with
    `seed_spirals`, the spiral sweeps), the energy cap, the reference point and the mutation, from
    the parameters both planners declare."""
    from mocpp_app.analysis.hypervolume import reference_point
    from mocpp_app.planners.circling import circling_plans, plan_energies
    from mocpp_app.planners.spirals import spiral_plans

    circling = circling_plans(problem)
    cap = float(plan_energies(problem, circling[:1])[0]) if params["energy_cap"] and circling else None
    p_seed = float(params["p_seeded"]) if params["seeded"] else 0.0
    pool = circling + spiral_plans(problem) if params["seed_spirals"] and p_seed > 0 else circling
    genomes, n_seeded = initial_genomes(rng, n, problem.grid.count, pool, p_seed)
    mutation = Mutation.of(problem, str(params["mutation"]))
    return EvolutionStart(problem.grid.count, reference_point(problem), cap, genomes, n_seeded, mutation)


@dataclass
class FrontArchive:
    """Non-dominated plans found so far (by true objectives), each genome kept once."""

    records: list[PlanRecord] = field(default_factory=list)
    genomes: list[tuple[int, ...]] = field(default_factory=list)

    def add(self, genomes: Sequence[Sequence[int]], records: Sequence[PlanRecord]) -> None:
        known = set(self.genomes)
        cand_g = list(self.genomes)
        cand_r = list(self.records)
        for g, r in zip(genomes, records):
            key = tuple(int(v) for v in g)
            if key not in known:
                known.add(key)
                cand_g.append(key)
                cand_r.append(r)
        if not cand_r:
            return
        obj = np.array([r.objectives for r in cand_r], dtype=float)
        keep = np.asarray(moocore.is_nondominated(obj, keep_weakly=False), dtype=bool)
        self.genomes = [g for g, k in zip(cand_g, keep) if k]
        self.records = [r for r, k in zip(cand_r, keep) if k]

    def front(self) -> np.ndarray:
        return np.array([r.objectives for r in self.records], dtype=float).reshape(-1, 2)


class Cancelled(Exception):
    """The run's cancel event stopped a batch evaluation (its coverage workers were stopped)."""


@dataclass
class EvolutionRun:
    """The bookkeeping both evolutionary planners share, apart from their algorithm: batch scoring
    with real-evaluation counting and the front archive, one Progress per generation (history and
    callback), and the final PlannerResult."""

    problem: Any
    start: EvolutionStart
    stop: Termination
    callback: ProgressCallback | None = None
    started: float = field(default_factory=time.monotonic)
    archive: FrontArchive = field(default_factory=FrontArchive)
    history: list[Progress] = field(default_factory=list)
    evaluations: int = 0  # real evaluations so far

    @classmethod
    def begin(
        cls,
        problem,
        params: dict,
        rng: random.Random,
        n: int,
        stop: Termination,
        callback: ProgressCallback | None,
    ) -> EvolutionRun:
        """A run's bookkeeping, its clock started before its EvolutionStart is computed."""
        started = time.monotonic()
        return cls(problem, evolution_start(problem, params, rng, n), stop, callback, started)

    def score(self, genomes: Sequence[Sequence[int]]) -> list[tuple[tuple[float, float], PlanRecord]]:
        """(selection objectives, PlanRecord) per genome, from one batched evaluation, each added to
        the archive. Raises Cancelled when the cancel event stopped the batch."""
        genomes = [list(g) for g in genomes]
        if not genomes:
            return []
        try:
            evs = self.problem.evaluate_many(genomes)
        except Exception:
            if self.stop.cancel.is_set():
                raise Cancelled from None
            raise
        self.evaluations += len(genomes)
        records = [plan_record(self.problem, g, ev) for g, ev in zip(genomes, evs)]
        self.archive.add(genomes, records)
        return [(objectives(ev, self.start.energy_cap), r) for ev, r in zip(evs, records)]

    def report(self, generation: int, population: Sequence[PlanRecord]) -> None:
        """One generation's Progress (population scores, the archive's front and its hypervolume),
        kept in the history and handed to the callback."""
        from mocpp_app.analysis.hypervolume import hypervolume

        front = self.archive.front()
        prog = Progress(
            generation=generation,
            evaluations=self.evaluations,
            elapsed_s=time.monotonic() - self.started,
            population=np.array([r.objectives for r in population], dtype=float).reshape(-1, 2),
            front=front,
            hypervolume=hypervolume(front, self.start.reference_point),
            fraction=self.stop.fraction(generation, self.evaluations),
            message=f"generation {generation}",
            plans=tuple(self.archive.records),
        )
        self.history.append(prog)
        if self.callback is not None:
            self.callback(prog)

    def result(
        self,
        planner: str,
        params: dict[str, Any],
        seed: int,
        population: Sequence[tuple[Sequence[int], PlanRecord | None]],
        generation: int,
        cancelled: bool,
        extra: dict[str, Any] | None = None,
    ) -> PlannerResult:
        """The PlannerResult: the final population's scored plans plus the front plans it lost."""
        plans = merge_plans([(g, r) for g, r in population if r is not None], self.archive)
        info = {
            "generations": generation,
            "seeded_initial": self.start.n_seeded,
            "energy_cap": self.start.energy_cap,
            "population": len(population),
            "front_plans_outside_population": len(plans) - len({tuple(g) for g, _ in population}),
            **(extra or {}),
        }
        elapsed = time.monotonic() - self.started
        return PlannerResult(
            planner, params, seed, plans, self.history, self.evaluations, elapsed, cancelled, info
        )


def merge_plans(
    population: Sequence[tuple[Sequence[int], PlanRecord]], archive: FrontArchive
) -> list[PlanRecord]:
    """The plans a run returns: the final population, plus front plans it lost (each genome once)."""
    out, seen = [], set()
    for g, r in population:
        key = tuple(int(v) for v in g)
        if key not in seen:
            seen.add(key)
            out.append(r)
    for g, r in zip(archive.genomes, archive.records):
        if g not in seen:
            seen.add(g)
            out.append(r)
    return out


def limited(
    termination: Termination, generations: int | None = None, evaluations: int | None = None
) -> Termination:
    """A Termination with the planner's own generation/evaluation params as extra limits (the tighter
    wins), sharing the caller's cancel event and start time."""

    def tight(a: int | None, b: int | None) -> int | None:
        vals = [v for v in (a, b) if v is not None]
        return min(vals) if vals else None

    return Termination(
        max_generations=tight(termination.max_generations, generations),
        max_evaluations=tight(termination.max_evaluations, evaluations),
        max_seconds=termination.max_seconds,
        cancel=termination.cancel,
        started=termination.started,
    )
