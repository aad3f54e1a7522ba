"""NSGA-II (DEAP) over variable-length lists of waypoint IDs, optionally seeded with circling sweeps.

Per generation: dominance/crowding tournament (as deap.tools.selTournamentDCD, but drawing from the
run's own Random), messy one-point crossover and mutation (`operators.Mutation`), one batched
`evaluate_many` for the changed offspring only (unchanged clones keep their fitness, so a run costs
about 3000 real evaluations, not 16000), and NSGA-II survival over parents + offspring.
"""

from __future__ import annotations

import random
from typing import Any

from deap import base, creator, tools

from mocpp_app.errors import MocppError
from mocpp_app.planners import evolution as evo
from mocpp_app.planners import operators as ops
from mocpp_app.planners.base import Param, PlannerResult, ProgressCallback, Termination

# Module-level creator classes, so worker processes can unpickle individuals.
if not hasattr(creator, "MocppFitness"):
    creator.create("MocppFitness", base.Fitness, weights=(-1.0, -1.0))
if not hasattr(creator, "MocppPlan"):
    creator.create("MocppPlan", list, fitness=creator.MocppFitness, record=None)

COMMON_PARAMS = (
    Param("pop_size", 40, "population size (NSGA-II: a multiple of 4)", 4, 1000),
    Param("p_mutation", 0.1, "probability an individual is mutated", 0.0, 1.0),
    Param(
        "mutation",
        "reference",
        "reference: insert a random ID or delete a waypoint (published); local: also shift a "
        "waypoint to a lattice neighbour or insert one next to a waypoint; smooth: also move a "
        "waypoint to the neighbour that straightens the path most",
        choices=ops.MUTATIONS,
    ),
    Param("p_crossover", 0.1, "probability a pair is recombined (messy one-point)", 0.0, 1.0),
    Param("seeded", True, "seed the initial population from the sweeps"),
    Param("p_seeded", 0.35, "probability an initial individual is a sweep plan", 0.0, 1.0),
    Param(
        "seed_all",
        True,
        "the seeded individuals include every seed-pool plan: one the independent draws (as published)"
        " missed replaces a copy of the most repeated one",
    ),
    Param("seed_spirals", False, "add the spiral sweeps to the circling ones in the seed pool"),
    Param("energy_cap", True, "plans costing more than the densest circling plan get coverage 1.0"),
    Param("refine", True, "at the end, refine the most complete front plans (lower energy, same coverage)"),
    Param(
        "refine_evaluations",
        400,
        "candidate plans the final refinement scores, shared by the refined plans (deterministic)",
        0,
        1_000_000,
    ),
    Param("refine_seconds", 600.0, "wall-time cap of the final refinement (a safety limit)", 0.0, 3600.0),
    Param("refine_plans", 4, "how many front plans (lowest coverage scores first) to refine", 1, 1000),
    Param(
        "repair",
        True,
        "after refining, add for each refined plan that misses a patch another plan sees a copy that"
        " flies to see it (then refined)",
    ),
    Param(
        "repair_evaluations",
        360,
        "candidate plans the repair scores (viewpoint insertions and the copies' refinement), shared",
        0,
        1_000_000,
    ),
    Param(
        "trim",
        True,
        "at the very end, add the prefixes and suffixes of the front plans that join the front (their"
        " edges are all scored: no rendering)",
    ),
    Param(
        "operators",
        "declared",
        "declared: the operators the other parameters say; published: the paper's operators exactly "
        "(reference mutation, no spiral seeds, no refinement, no trimming), whatever those say",
        choices=evo.OPERATOR_PRESETS,
    ),
)


def _dominates(a, b) -> bool:
    return a.fitness.dominates(b.fitness)


def sel_tournament_dcd(rng: random.Random, individuals: list, k: int) -> list:
    """deap.tools.selTournamentDCD with an explicit Random: binary tournaments on Pareto dominance,
    ties broken by crowding distance, then at random. Needs `crowding_dist` set (run selNSGA2 first)."""
    if k > len(individuals) or k % 4 != 0:
        raise MocppError("selTournamentDCD needs k <= population size and k a multiple of 4")

    def tourn(a, b):
        if _dominates(a, b):
            return a
        if _dominates(b, a):
            return b
        if a.fitness.crowding_dist < b.fitness.crowding_dist:
            return b
        if a.fitness.crowding_dist > b.fitness.crowding_dist:
            return a
        return a if rng.random() <= 0.5 else b

    first = rng.sample(individuals, len(individuals))
    second = rng.sample(individuals, len(individuals))
    chosen = []
    for i in range(0, k, 4):
        chosen.append(tourn(first[i], first[i + 1]))
        chosen.append(tourn(first[i + 2], first[i + 3]))
        chosen.append(tourn(second[i], second[i + 1]))
        chosen.append(tourn(second[i + 2], second[i + 3]))
    return chosen


class Nsga2Planner(evo.EvolutionaryPlanner):
    """NSGA-II with DEAP: pop 40, 400 generations, p_cx 0.1, p_mut 0.1, seeding p 0.35 (reference)."""

    name = "nsga2"
    label = "NSGA-II (DEAP)"
    params = (
        COMMON_PARAMS[0],
        Param("generations", 400, "generations to run", 0, 100000),
        *COMMON_PARAMS[1:],
    )
    progress_properties = ("generation", "evaluations", "hypervolume", "front")

    def solve(
        self,
        problem,
        params: dict[str, Any],
        seed: int,
        termination: Termination,
        callback: ProgressCallback | None = None,
    ) -> PlannerResult:
        """Evolve until the generations param or `termination` stops it; partial result on cancel."""
        params = self.run_params(params)
        n = int(params["pop_size"])
        if n % 4:
            raise MocppError(f"nsga2 needs pop_size a multiple of 4 (selTournamentDCD), got {n}")
        stop = evo.limited(termination, generations=int(params["generations"]))
        rng = random.Random(seed)
        run = evo.EvolutionRun.begin(problem, params, rng, n, stop, callback)
        start = run.start

        def evaluate(inds: list) -> None:
            """Score inds with one batched call (raises evo.Cancelled if cancelled while it ran)."""
            for ind, (objs, record) in zip(inds, run.score(inds)):
                ind.fitness.values = objs
                ind.record = record

        def recalibrate(pop: list, generation: int) -> list:
            """pop re-scored when the proxy's area model was refitted (evolution.recalibrate)."""
            rescored = run.recalibrate(generation, pop)
            if rescored is None:
                return pop
            for ind, (objs, record) in zip(pop, rescored):
                ind.fitness.values = objs
                ind.record = record
            return tools.selNSGA2(pop, n)

        def finish(pop: list, generation: int, cancelled: bool) -> PlannerResult:
            return run.result(self.name, params, seed, [(i, i.record) for i in pop], generation, cancelled)

        pop = [creator.MocppPlan(g) for g in start.genomes]
        if stop.cancel.is_set():
            return finish([], 0, True)
        try:
            evaluate(pop)
        except evo.Cancelled:
            return finish([], 0, True)
        pop = recalibrate(tools.selNSGA2(pop, n), 0)  # crowding distances for the first tournament
        generation = 0
        run.report(generation, [i.record for i in pop])
        while not stop.should_stop(generation, run.evaluations):
            offspring = [self._clone(i) for i in sel_tournament_dcd(rng, pop, n)]
            parents = [list(i) for i in offspring]
            for i in range(0, n - 1, 2):
                if rng.random() < params["p_crossover"]:
                    a, b = ops.messy_crossover(rng, offspring[i], offspring[i + 1])
                    offspring[i][:], offspring[i + 1][:] = a, b
            for ind in offspring:
                if rng.random() < params["p_mutation"]:
                    ind[:] = start.mutation(rng, ind)
            changed = []
            for ind, parent in zip(offspring, parents):
                ind[:] = ops.repair(rng, ind, start.n_ids)
                if list(ind) != parent:  # unchanged clones keep their fitness: not re-evaluated
                    del ind.fitness.values
                    ind.record = None
                    changed.append(ind)
            try:
                evaluate(changed)
            except evo.Cancelled:
                return finish(pop, generation, True)
            pop = tools.selNSGA2(pop + offspring, n)  # also sets crowding within each front
            generation += 1
            pop = recalibrate(pop, generation)
            run.report(generation, [i.record for i in pop])
        return finish(pop, generation, stop.cancel.is_set())

    @staticmethod
    def _clone(ind):
        child = creator.MocppPlan(list(ind))
        child.fitness.values = ind.fitness.values
        child.fitness.crowding_dist = getattr(ind.fitness, "crowding_dist", 0.0)
        child.record = ind.record
        return child
