"""What both evolutionary planners (NSGA-II and MOEA/D) share around their algorithm: how a run
starts (initial population, energy cap, reference point, mutation), the front archive, the run's
bookkeeping (`EvolutionRun`: batch scoring, per-generation Progress, the PlannerResult) and the
termination limits.
"""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import moocore
import numpy as np

from mocpp_app.planners.base import (
    Planner,
    PlannerResult,
    PlanRecord,
    Progress,
    ProgressCallback,
    Termination,
)
from mocpp_app.planners.operators import Mutation, random_plan
from mocpp_app.planners.refine import RefineMemory
from mocpp_app.planners.trim import trimmed_front

# `--operators published`: the paper's operators exactly, whatever the other parameters' defaults are.
OPERATOR_PRESETS = ("declared", "published")
PUBLISHED = {
    "mutation": "reference",
    "seed_all": False,
    "seed_spirals": False,
    "refine": False,
    "repair": False,
    "trim": False,
}


def apply_preset(params: dict[str, Any]) -> dict[str, Any]:
    """The parameters a run uses: with operators=published, PUBLISHED overrides the operator ones."""
    if params.get("operators") == "published":
        return {**params, **PUBLISHED}
    return params


class EvolutionaryPlanner(Planner):
    """What NSGA-II and MOEA/D share as planners: the operators preset applies to their run."""

    @classmethod
    def run_params(cls, given: dict[str, Any] | None = None) -> dict[str, Any]:
        return apply_preset(cls.resolve_params(given))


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
    rng: random.Random, n: int, n_ids: int, pool: list[list[int]], p_seeded: float, seed_all: bool = False
) -> tuple[list[list[int]], int]:
    """n genomes: each, with probability p_seeded, a copy of a pool plan drawn with replacement (the
    reference code), else random. Returns the genomes and how many were seeded.

    With `seed_all`, the seeded copies then include every pool plan (as many as there are copies,
    the pool's order first): a plan the draws missed replaces a copy of the most repeated one. The
    draws and the random stream are the reference code's, so a run whose draws held every plan is
    unchanged; independent draws of 14 copies from the 9 sphere sweeps miss some plan in most runs,
    and a missed complete sweep can leave the run's most complete plan far dearer (sphere seed 7)."""
    out, slots = [], []
    for _ in range(n):
        if pool and rng.random() < p_seeded:
            slots.append((len(out), rng.randrange(len(pool))))
            out.append(list(pool[slots[-1][1]]))
        else:
            out.append(random_plan(rng, n_ids))
    if seed_all:
        held = [k for _, k in slots]
        for k in [k for k in range(len(pool)) if k not in held][: max(0, len(slots) - len(set(held)))]:
            most = max(set(held), key=lambda j: (held.count(j), -j))
            at = max(i for i, j in enumerate(held) if j == most)  # its last copy
            held[at] = k
            out[slots[at][0]] = list(pool[k])
    return out, len(slots)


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
    from mocpp_app.planners.reference import reference_point
    from mocpp_app.planners.spirals import spiral_plans
    from mocpp_app.planners.sweeps import circling_plans, plan_energies

    circling = circling_plans(problem)
    cap = float(plan_energies(problem, circling[:1])[0]) if params["energy_cap"] and circling else None
    p_seed = float(params["p_seeded"]) if params["seeded"] else 0.0
    pool = circling + spiral_plans(problem) if params["seed_spirals"] and p_seed > 0 else circling
    genomes, n_seeded = initial_genomes(rng, n, problem.grid.count, pool, p_seed, bool(params["seed_all"]))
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
    refit: Any = None  # planners/proxy_fit.ProxyRefit on a proxy (recalibrate), else None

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
        from mocpp_app.planners.proxy_fit import ProxyRefit

        started = time.monotonic()
        run = cls(problem, evolution_start(problem, params, rng, n), stop, callback, started)
        run.refit = ProxyRefit(problem) if getattr(problem, "proxy", None) is not None else None
        return run

    def recalibrate(
        self, generation: int, genomes: Sequence[Sequence[int]]
    ) -> list[tuple[tuple[float, float], PlanRecord]] | None:
        """At the proxy's refit generations (planners/proxy_fit.py), refit its area model on the
        archive's front; when the model changed, the archive is re-scored under it and the new
        (objectives, record) of `genomes` (the planner's population) returned, else None. Edges
        are cached: no rendering, and these are not counted as evaluations."""
        last = self.stop.max_generations
        if self.refit is None or not self.refit.due(generation) or self.stop.cancel.is_set():
            return None
        if last is not None and generation >= last:  # a fit on the final front itself: not used
            return None
        try:
            if not self.refit.refit(generation, self.archive.genomes):
                return None
        except Exception:
            if self.stop.cancel.is_set():
                return None
            raise
        known = [list(g) for g in self.archive.genomes]
        self.archive = FrontArchive()
        self.score(known, count=False)
        return self.score(genomes, count=False)

    def score(
        self, genomes: Sequence[Sequence[int]], count: bool = True
    ) -> list[tuple[tuple[float, float], PlanRecord]]:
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
        self.evaluations += len(genomes) if count else 0
        records = [plan_record(self.problem, g, ev) for g, ev in zip(genomes, evs)]
        self.archive.add(genomes, records)
        return [(objectives(ev, self.start.energy_cap), r) for ev, r in zip(evs, records)]

    def report(self, generation: int, population: Sequence[PlanRecord]) -> None:
        """One generation's Progress (population scores, the archive's front and its hypervolume),
        kept in the history and handed to the callback."""
        from mocpp_app.indicators import hypervolume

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

    def report_refined(self, generation: int, plans: Sequence[PlanRecord]) -> None:
        """A last Progress after the refinement: the run's front with the refined plans in it (so the
        history ends at the hypervolume the run file reports)."""
        from mocpp_app.indicators import hypervolume

        obj = np.array([r.objectives for r in plans], dtype=float).reshape(-1, 2)
        keep = np.asarray(moocore.is_nondominated(obj, keep_weakly=False), dtype=bool)
        front = obj[keep]
        last = self.history[-1] if self.history else None
        prog = Progress(
            generation=generation,
            evaluations=self.evaluations,
            elapsed_s=time.monotonic() - self.started,
            population=last.population if last is not None else front,
            front=front,
            hypervolume=hypervolume(front, self.start.reference_point),
            fraction=1.0,
            message=f"generation {generation}, front refined",
            plans=tuple(r for r, k in zip(plans, keep) if k),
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
        """The PlannerResult: the final population's scored plans plus the front plans it lost, and,
        with the `refine` parameter (and not cancelled), refined copies of the most complete front
        plans (planners/refine.py)."""
        plans = merge_plans([(g, r) for g, r in population if r is not None], self.archive)
        refined: list[dict[str, Any]] = []
        trimmed: dict[str, Any] = {}
        if params.get("refine") and not cancelled and not self.stop.cancel.is_set():
            plans, refined = refine_front(self.problem, plans, params, self.stop)
        if params.get("trim") and not cancelled and not self.stop.cancel.is_set():
            plans, trimmed = trimmed_front(self.problem, plans)
        if refined or trimmed.get("added"):
            self.report_refined(generation, plans)
        info = {
            "generations": generation,
            "seeded_initial": self.start.n_seeded,
            "energy_cap": self.start.energy_cap,
            "population": len(population),
            "front_plans_outside_population": len(plans) - len({tuple(g) for g, _ in population}),
            **(extra or {}),
            **({"refined": refined} if refined else {}),
            **({"trimmed": trimmed} if trimmed else {}),
        }
        elapsed = time.monotonic() - self.started
        # A stop during the refinement or repair cut them short: the run is not what its parameters
        # ask for, so it says so (an experiment then runs it again on resume).
        cancelled = cancelled or self.stop.cancel.is_set()
        return PlannerResult(
            planner, params, seed, plans, self.history, self.evaluations, elapsed, cancelled, info
        )


REPAIR_ROUND = 40  # evaluations per round of the repaired copies' best-first refinement


def refine_front(
    problem, plans: list[PlanRecord], params: dict[str, Any], stop: Termination
) -> tuple[list[PlanRecord], list[dict[str, Any]]]:
    """plans with the `refine_plans` front plans of lowest coverage score (where evolved plans carry
    the most detours, and the near-complete energy is decided) replaced by their refined copies.
    `refine_evaluations` candidate plans are shared between them in that order (what one leaves
    unused passes on), so the stage is deterministic; `refine_seconds` caps its wall time. A
    refined plan has a coverage score no worse and a lower energy than its source, so it dominates
    it and takes its place; each is listed with its index and the source's scores ("start").

    With `repair`, each of them that misses something another plan sees gets a repaired copy made
    from it once refined (FrontRepair: a viewpoint inserted, a few candidates scored), and those
    are refined first. One with nothing to repair comes last, and is not refined when a copy already
    dominates it (its share is saved, not passed on): its refinement would chase a point the copy's
    own refinement improves on. On the sphere that is the complete plan of most runs, a long one
    whose refinement took up to a third of the stage's rendering. Then the copies are refined best
    first (FrontRepair.finish). (Copies made before any refinement, so that every dominated plan
    could be skipped, were tried and dropped: a skipped plan's copy kept its detours, sphere seed 5's
    near-complete energy rose from 29.6 to 45.2, and making copies twice cost SSIV hypervolume.)"""
    from mocpp_app.planners.refine import refine_plan

    obj = np.array([r.objectives for r in plans], dtype=float).reshape(-1, 2)
    if not len(obj):
        return plans, []
    front = np.flatnonzero(np.asarray(moocore.is_nondominated(obj), dtype=bool))
    front = [int(i) for i in front[np.lexsort((obj[front, 1], obj[front, 0]))][: int(params["refine_plans"])]]
    evaluations = int(params.get("refine_evaluations", 400))
    seconds = float(params["refine_seconds"])
    started = time.monotonic()

    def left_s() -> float:
        return max(seconds - (time.monotonic() - started), 0.0)

    repair = FrontRepair.start(problem, plans, front, params, stop) if params.get("repair") else None
    if repair is not None:  # the plans with something to repair first, in order, then the others
        front = [i for i in front if i in repair.todo] + [i for i in front if i not in repair.todo]
    out, info = list(plans), []
    for k, i in enumerate(front):
        share = evaluations // (len(front) - k)
        if left_s() <= 0 or share < 1 or stop.cancel.is_set():
            break
        if repair is not None and i not in repair.todo and repair.dominates(plans[i]):
            evaluations -= share
            continue
        res = refine_plan(
            problem, plans[i].waypoints, max_seconds=left_s(), max_evaluations=share, cancel=stop.cancel
        )
        evaluations -= res.evaluations
        if res.energy < plans[i].energy and res.coverage_score <= plans[i].coverage_score:
            out[i] = PlanRecord(res.waypoints, None, res.coverage_score, res.energy, res.collisions)
            info.append({"plan": int(i), "refined_from": int(i), **res.to_dict()})
        if repair is not None and i in repair.todo:
            repair.make(i, out[i], left_s())
    if repair is not None:
        out, more = repair.finish(out, left_s())
        info.extend(more)
    return out, info


@dataclass
class FrontRepair:
    """Repaired copies of front plans (planners/repair.py) and their refinement: each copy sees
    more than its source for a little more energy, so it is a new front point, and its source stays.

    `repair_evaluations` candidate plans are shared: each copy's viewpoint insertions get at most
    half an equal share, then what is left refines the copies best first, in rounds of
    REPAIR_ROUND evaluations, each to the cheapest copy not yet at a local optimum (a copy's
    refinement goes on finding savings long after an equal share ends: on the sphere, a repaired
    copy at energy 35.1 refined by 40 evaluations ended at 34.9, by 200 at 30.8). The 20 default
    sphere runs of docs/experiments/sphere, their repair replayed offline at 360 evaluations:
    near-complete energy median 31.56 with rounds to the cheapest copy, 32.73 with rounds in turn,
    32.80 with rounds to the copy nearest the front, 33.08 with equal shares. Deterministic."""

    problem: Any
    stop: Termination
    known: np.ndarray  # (F,) bool: what some plan of the run sees
    todo: list[int]  # the sources that miss some of it
    budget: int  # repair evaluations left
    per_copy: int  # the insertions' cap per copy
    copies: dict[int, RepairedCopy] = field(default_factory=dict)  # by source index

    @classmethod
    def start(
        cls,
        problem,
        plans: list[PlanRecord],
        sources: Sequence[int],
        params: dict[str, Any],
        stop: Termination,
    ) -> FrontRepair:
        """The repair of `sources` (indices into plans): what the run knows, who misses some of it."""
        budget = int(params.get("repair_evaluations", 0))
        known = np.zeros(len(problem.face_areas), dtype=bool)
        todo: list[int] = []
        if budget > 0 and any(plans[i].coverage_score > 0 for i in sources):
            covered = [ev.covered for ev in problem.evaluate_many([r.waypoints for r in plans])]
            known = np.logical_or.reduce(covered)
            todo = [int(i) for i in sources if (known & ~covered[i]).any()]
        return cls(problem, stop, known, todo, budget, budget // (2 * max(len(todo), 1)))

    def make(self, source: int, plan: PlanRecord, seconds: float) -> None:
        """Make the copy of plan `source` from `plan` (its current version), if it sees more."""
        from mocpp_app.planners.repair import cover_missed

        if self.budget < 1 or seconds <= 0 or self.stop.cancel.is_set():
            return
        cap = min(self.per_copy, self.budget)
        rep = cover_missed(self.problem, plan.waypoints, self.known, cap, self.stop.cancel)
        self.budget -= rep.evaluations
        if rep.coverage_score < plan.coverage_score:
            record = PlanRecord(rep.waypoints, None, rep.coverage_score, rep.energy, rep.collisions)
            self.copies[source] = RepairedCopy(source, rep, record)

    def dominates(self, plan: PlanRecord) -> bool:
        """Whether some copy is at least as good as `plan` in both objectives."""
        return any(
            c.record.coverage_score <= plan.coverage_score and c.record.energy <= plan.energy
            for c in self.copies.values()
        )

    def finish(
        self, plans: list[PlanRecord], seconds: float
    ) -> tuple[list[PlanRecord], list[dict[str, Any]]]:
        """plans with the copies, refined best first, added; each listed with "repaired_from" (its
        source's index) and the source's scores in `plans`."""
        from mocpp_app.planners.refine import refine_plan

        started = time.monotonic()

        def left_s() -> float:
            return max(seconds - (time.monotonic() - started), 0.0)

        copies = list(self.copies.values())
        while self.budget > 0 and left_s() > 0 and not self.stop.cancel.is_set():
            growing = [c for c in copies if not c.converged]
            if not growing:
                break
            c = min(growing, key=lambda c: c.record.energy)
            res = refine_plan(
                self.problem,
                c.record.waypoints,
                max_seconds=left_s(),
                max_evaluations=min(REPAIR_ROUND, self.budget),
                cancel=self.stop.cancel,
                memory=c.memory,
            )
            self.budget -= res.evaluations
            c.rounds.append(res)
            c.converged = res.stopped == "converged" or res.evaluations == 0
            c.record = PlanRecord(res.waypoints, None, res.coverage_score, res.energy, res.collisions)
        out, info = list(plans), []
        for c in copies:
            out.append(c.record)
            item = {"plan": len(out) - 1, "repaired_from": c.source, **c.summary(plans[c.source])}
            if self.stop.cancel.is_set() and not c.converged:
                item["stopped"] = "cancelled"  # made (and kept) before the stop, not refined to the end
            info.append(item)
        return out, info


@dataclass
class RepairedCopy:
    """A repaired copy of a front plan in FrontRepair, and its refinement so far (in rounds)."""

    source: int  # the index of the plan it was copied from
    repair: Any  # planners/repair.py's RepairResult
    record: PlanRecord  # the copy as it is now
    memory: RefineMemory = field(default_factory=RefineMemory)  # carried from round to round
    rounds: list = field(default_factory=list)  # RefineResult of each round
    converged: bool = False

    def summary(self, src: PlanRecord) -> dict[str, Any]:
        """What the run file says of the copy (as refine_front's items, plus the repair's figures)."""
        moves: dict[str, int] = {}
        for res in self.rounds:
            for kind, count in res.moves.items():
                moves[kind] = moves.get(kind, 0) + count
        return {
            "start": [round(src.coverage_score, 6), round(src.energy, 6)],
            "moves": moves,
            "evaluations": self.repair.evaluations + sum(r.evaluations for r in self.rounds),
            "screened": sum(r.screened for r in self.rounds),
            "new_edges": sum(r.new_edges for r in self.rounds),
            "elapsed_s": round(sum(r.elapsed_s for r in self.rounds), 3),
            "stopped": self.rounds[-1].stopped if self.rounds else "evaluations",
            "repaired": [round(self.repair.coverage_score, 6), round(self.repair.energy, 6)],
            "viewpoints_inserted": self.repair.inserted,
            "refine_rounds": len(self.rounds),
        }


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
