"""MOEA/D (Platypus) over variable-length lists of waypoint IDs, with the same operators as NSGA-II.

Platypus' MOEAD is used with a custom Type and Variator, and four of its traps fixed (library-facts):
- mating: the partner was `mating_indices[0]` unshuffled, i.e. usually the subproblem itself; here
  the candidates are shuffled with the run's Random and the partner is never the subproblem itself;
- Tchebycheff on raw objectives lets energy (tens to hundreds) swamp coverage (0..1): objectives are
  normalised by the population's ideal-to-nadir range before scalarising;
- its NFE counter counts solutions that were not re-evaluated: we count real evaluations and stop
  on a target of them (exactly: offspring beyond the budget are not produced);
- it evaluates one offspring at a time; here a generation's offspring for every subproblem are made
  from the population at the start of the generation and scored with one `evaluate_many` call, then
  the neighbourhood updates are applied in subproblem order (the synchronous MOEA/D variant).
All randomness comes from one `random.Random(seed)`; Platypus' global-random paths are overridden.
"""

from __future__ import annotations

import copy
import random
from typing import Any

from platypus import MOEAD, InjectedPopulation, Solution, Type, Variator
from platypus import Problem as PlatypusProblem

from mocpp_app.planners import evolution as evo
from mocpp_app.planners import operators as ops
from mocpp_app.planners.base import Param, PlannerResult, ProgressCallback, Termination
from mocpp_app.planners.nsga2 import COMMON_PARAMS


class PlanType(Type):
    """A variable-length list of waypoint IDs; `rand` draws a random genome from the run's Random."""

    def __init__(self, rng: random.Random, n_ids: int) -> None:
        super().__init__()
        self.rng, self.n_ids = rng, n_ids

    def rand(self) -> list[int]:
        return ops.random_plan(self.rng, self.n_ids)

    def __str__(self) -> str:
        return f"PlanType({self.n_ids})"


class PlanVariator(Variator):
    """Two parents, two children: messy one-point crossover (p_cx) then the run's mutation (p_mut)
    per child, duplicates removed and repaired; an unchanged child keeps its parent's scores."""

    def __init__(
        self, rng: random.Random, mutation: ops.Mutation, p_crossover: float, p_mutation: float
    ) -> None:
        super().__init__(2)
        self.rng, self.mutation, self.n_ids = rng, mutation, mutation.n_ids
        self.p_crossover, self.p_mutation = p_crossover, p_mutation

    def evolve(self, parents: list[Solution]) -> list[Solution]:
        rng = self.rng
        genomes = [list(p.variables[0]) for p in parents[:2]]
        new = [list(g) for g in genomes]
        if rng.random() < self.p_crossover:
            new = list(ops.messy_crossover(rng, new[0], new[1]))
        for k in range(2):
            if rng.random() < self.p_mutation:
                new[k] = self.mutation(rng, new[k])
            new[k] = ops.repair(rng, new[k], self.n_ids)
        children = []
        for parent, old, g in zip(parents, genomes, new):
            child = copy.deepcopy(parent)
            if g != old:
                child.variables[0] = g
                child.evaluated = False
                child.record = None
            children.append(child)
        return children


def uniform_weights(nobjs: int, population_size: int) -> list[list[float]]:
    """Evenly spread weight vectors for two objectives (deterministic, unlike random_weights)."""
    if nobjs != 2:
        raise ValueError("uniform_weights supports two objectives")
    n = max(population_size, 2)
    return [[i / (n - 1), 1.0 - i / (n - 1)] for i in range(n)]


class BatchedMOEAD(MOEAD):
    """Platypus MOEAD with explicit randomness, normalised Tchebycheff, real-evaluation counting,
    a real-evaluation budget and one batched evaluation per generation."""

    def __init__(self, pproblem, rng: random.Random, score, budget: int | None, **kwargs: Any) -> None:
        super().__init__(pproblem, weight_generator=uniform_weights, **kwargs)
        self.rng = rng
        self.score = score  # list of genomes -> list of (objectives, PlanRecord)
        self.budget = budget
        self.real_evaluations = 0
        self.matings = 0
        self.self_matings = 0
        self.neighbour_matings = 0
        self._scale: list[float] | None = None

    # -- randomness from the run's Random ------------------------------------------------------
    def _get_subproblems(self) -> list[int]:
        order = list(range(self.population_size))
        self.rng.shuffle(order)
        return order

    def _get_mating_indices(self, index: int) -> list[int]:
        """Shuffled neighbourhood (p delta) or whole population; the first entry (the partner) is
        never `index` itself. The fix for Platypus' unshuffled neighbourhood (self-mating) bug."""
        if self.rng.random() <= self.delta:
            pool = list(self.neighborhoods[index])
        else:
            pool = list(range(self.population_size))
        self.rng.shuffle(pool)
        if len(pool) > 1 and pool[0] == index:
            pool[0], pool[-1] = pool[-1], pool[0]
        return pool

    def _update_solution(self, solution: Solution, mating_indices: list[int]) -> None:
        order = list(mating_indices)
        self.rng.shuffle(order)
        replaced = 0
        for i in order:
            if self._calculate_fitness(solution, self.weights[i]) < self._calculate_fitness(
                self.population[i], self.weights[i]
            ):
                self.population[i] = solution
                replaced += 1
            if replaced >= self.eta:
                break

    # -- normalised Tchebycheff ------------------------------------------------------------------
    def _calculate_fitness(self, solution: Solution, weights) -> float:
        if self._scale is None:
            nadir = [max(p.objectives[k] for p in self.population) for k in range(self.problem.nobjs)]
            self._scale = [max(nadir[k] - self.ideal_point[k], 1e-12) for k in range(self.problem.nobjs)]
        return max(
            max(weights[k], 1e-4) * (solution.objectives[k] - self.ideal_point[k]) / self._scale[k]
            for k in range(self.problem.nobjs)
        )

    # -- real, batched evaluation ----------------------------------------------------------------
    def evaluate_all(self, solutions: list[Solution]) -> None:
        todo = [s for s in solutions if not s.evaluated]
        if todo:
            scored = self.score([list(s.variables[0]) for s in todo])
            for s, (objs, record) in zip(todo, scored):
                s.objectives[:] = list(objs)
                s.evaluated = True
                s.record = record
            self.real_evaluations += len(todo)
        self.nfe += len(solutions)

    def iterate(self) -> None:
        """One synchronous generation: offspring for every subproblem (within the budget), one batch
        evaluation, then ideal-point and neighbourhood updates in subproblem order."""
        self._scale = None
        jobs = []
        pending = 0
        for index in self._get_subproblems():
            if self.budget is not None and self.real_evaluations + pending >= self.budget:
                break
            mating = self._get_mating_indices(index)
            partner = mating[0]
            self.matings += 1
            self.self_matings += partner == index
            self.neighbour_matings += partner in self.neighborhoods[index]
            offspring = []
            for child in self.variator.evolve([self.population[index], self.population[partner]]):
                if not child.evaluated:
                    if self.budget is not None and self.real_evaluations + pending >= self.budget:
                        continue
                    pending += 1
                offspring.append(child)
            jobs.append((mating, offspring))
        self.evaluate_all([c for _, off in jobs for c in off])
        self._scale = None
        for _, off in jobs:
            for child in off:
                self._update_ideal(child)
        for mating, off in jobs:
            for child in off:
                self._update_solution(child, mating)
        self._scale = None
        self.generation += 1


class MoeadPlanner(evo.EvolutionaryPlanner):
    """MOEA/D with Platypus: neighbourhood 10, delta 0.8, normalised Tchebycheff, real-evaluation stop."""

    name = "moead"
    label = "MOEA/D (Platypus)"
    params = (
        COMMON_PARAMS[0],
        Param("evaluations", 3000, "stop after this many real evaluations", 1, 10_000_000),
        Param("neighbourhood", 10, "neighbourhood size (subproblems mated with and updated)", 2, 1000),
        Param("delta", 0.8, "probability of mating within the neighbourhood", 0.0, 1.0),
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
        """Evolve until the evaluation budget or `termination` stops it; partial result on cancel."""
        params = self.run_params(params)
        n = int(params["pop_size"])
        stop = evo.limited(termination, evaluations=int(params["evaluations"]))
        rng = random.Random(seed)
        run = evo.EvolutionRun.begin(problem, params, rng, n, stop, callback)
        start = run.start

        pproblem = PlatypusProblem(1, 2)
        pproblem.types[:] = [PlanType(rng, start.n_ids)]
        seeds = []
        for g in start.genomes:
            s = Solution(pproblem)
            s.variables[:] = [g]
            seeds.append(s)
        algo = BatchedMOEAD(
            pproblem,
            rng,
            run.score,
            stop.max_evaluations,
            population_size=n,
            neighborhood_size=min(int(params["neighbourhood"]), n),
            delta=float(params["delta"]),
            eta=1,
            generator=InjectedPopulation(list(reversed(seeds))),
            variator=PlanVariator(
                rng, start.mutation, float(params["p_crossover"]), float(params["p_mutation"])
            ),
        )

        def finish(generation: int, cancelled: bool) -> PlannerResult:
            pop = [(list(s.variables[0]), s.record) for s in getattr(algo, "population", []) or []]
            extra = {
                "matings": algo.matings,
                "self_matings": algo.self_matings,
                "neighbour_matings": algo.neighbour_matings,
                "platypus_nfe": algo.nfe,
            }
            return run.result(self.name, params, seed, pop, generation, cancelled, extra)

        def report(generation: int) -> None:
            run.report(generation, [s.record for s in algo.population])

        if stop.cancel.is_set():
            return finish(0, True)
        generation = 0
        idle = 0
        try:
            algo.step()  # initial population: one batch
            report(generation)
            while not stop.should_stop(generation, algo.real_evaluations):
                before = algo.real_evaluations
                algo.step()
                generation += 1
                idle = idle + 1 if algo.real_evaluations == before else 0
                report(generation)
                if idle >= 1000:  # nothing changes any more (e.g. both probabilities 0)
                    break
        except evo.Cancelled:
            return finish(generation, True)
        return finish(generation, stop.cancel.is_set())
