"""Genome operators: valid IDs, lengths >= 2, crossover made of the parents' parts; hypervolume."""

from __future__ import annotations

import random

import numpy as np
import pytest

from mocpp_app.analysis.hypervolume import hypervolume
from mocpp_app.planners import evolution as evo
from mocpp_app.planners import operators as ops


def test_random_plans_have_valid_ids_and_lengths_2_to_15():
    rng = random.Random(1)
    plans = [ops.random_plan(rng, 50) for _ in range(2000)]
    lengths = [len(p) for p in plans]
    assert min(lengths) >= 2 and max(lengths) <= 15
    assert all(0 <= v < 50 for p in plans for v in p)
    assert all(a != b for p in plans for a, b in zip(p, p[1:]))


def test_crossover_children_are_prefix_of_one_parent_and_suffix_of_the_other():
    rng = random.Random(0)
    a, b = [1, 2, 3], [4, 5, 6]
    allowed = {(tuple(a[:i] + b[j:]), tuple(b[:j] + a[i:])) for i in range(1, 4) for j in range(1, 4)}
    seen = set()
    for _ in range(500):
        c1, c2 = ops.messy_crossover(rng, a, b)
        assert c1 and c2  # cuts in 1..len: never empty
        assert sorted(c1 + c2) == [1, 2, 3, 4, 5, 6]
        seen.add((tuple(c1), tuple(c2)))
    assert seen == allowed  # exactly the 3 x 3 pairs of cuts, each of them occurring


def test_mutation_inserts_or_deletes_and_never_drops_below_two():
    rng = random.Random(3)
    for _ in range(2000):
        plan = ops.random_plan(rng, 30)
        out = ops.mutate(rng, plan, 30)
        assert len(out) in (len(plan) - 1, len(plan), len(plan) + 1)
        assert len(out) >= 2 and all(0 <= v < 30 for v in out)
        if len(plan) == 2:
            assert len(out) >= 2


def test_repair_removes_consecutive_duplicates_and_pads_to_two():
    rng = random.Random(0)
    assert ops.dedupe([1, 1, 2, 2, 2, 3, 1, 1]) == [1, 2, 3, 1]
    for plan in ([], [4], [4, 4, 4], [7, 7]):
        out = ops.repair(rng, plan, 10)
        assert len(out) >= 2 and all(a != b for a, b in zip(out, out[1:]))


def test_operators_chain_keeps_ids_valid():
    rng = random.Random(5)
    pop = [ops.random_plan(rng, 20) for _ in range(40)]
    for _ in range(200):
        a, b = rng.sample(pop, 2)
        c1, c2 = ops.messy_crossover(rng, a, b)
        for c in (c1, c2):
            c = ops.repair(rng, ops.mutate(rng, c, 20), 20)
            assert len(c) >= 2 and all(0 <= v < 20 for v in c)
            pop[rng.randrange(len(pop))] = c


def test_seeding_draws_copies_from_the_pool():
    rng = random.Random(0)
    pool = [[100, 101, 102], [200, 201]]
    genomes, seeded = evo.initial_genomes(rng, 400, 50, pool, 0.35)
    from_pool = [g for g in genomes if g in pool]
    assert len(from_pool) == seeded and 100 < seeded < 180  # about 35 %
    assert {tuple(g) for g in from_pool} == {tuple(p) for p in pool}
    assert all(max(g) < 50 for g in genomes if g not in pool)
    genomes[0].append(1)
    assert pool == [[100, 101, 102], [200, 201]]  # copies, not the pool's lists
    none, k = evo.initial_genomes(random.Random(0), 50, 50, pool, 0.0)
    assert k == 0 and all(g not in pool for g in none)


def test_hypervolume_of_a_known_front_by_hand():
    front = np.array([[0.0, 60.0], [0.5, 20.0], [0.9, 5.0]])
    ref = (1.0, 100.0)
    # staircase: 1.0*40 (0..1 x 60..100) + 0.5*40 (0.5..1 x 20..60) + 0.1*15 (0.9..1 x 5..20)
    assert hypervolume(front, ref) == pytest.approx(40.0 + 20.0 + 1.5)
    # points outside the reference box add nothing
    assert hypervolume(np.vstack([front, [[1.2, 1.0], [0.1, 150.0]]]), ref) == pytest.approx(61.5)
    assert hypervolume(np.zeros((0, 2)), ref) == 0.0


def test_front_archive_keeps_only_nondominated_unique_genomes():
    from mocpp_app.planners.base import PlanRecord

    def rec(c, e):
        return PlanRecord(np.zeros((2, 3)), (0, 1), c, e, 0)

    arch = evo.FrontArchive()
    arch.add([[1, 2], [3, 4], [5, 6]], [rec(0.5, 10), rec(0.4, 12), rec(0.6, 11)])
    assert sorted(map(tuple, arch.front().tolist())) == [(0.4, 12.0), (0.5, 10.0)]
    arch.add([[1, 2], [7, 8]], [rec(0.5, 10), rec(0.1, 5)])
    assert arch.genomes == [(7, 8)]


def test_grid_neighbours_are_exactly_the_kept_lattice_cells_one_step_away(sphere_problem):
    g = sphere_problem.grid
    nb = g.neighbours()
    assert len(nb) == g.count
    step = np.abs(g.cells[:, None, :] - g.cells[None, :, :]).max(axis=2)  # Chebyshev distance
    for w in range(g.count):
        assert sorted(nb[w].tolist()) == np.flatnonzero(step[w] == 1).tolist()


def test_local_mutation_shifts_or_inserts_lattice_neighbours_and_keeps_plans_valid(sphere_problem):
    g = sphere_problem.grid
    nb = g.neighbours()
    mutation = ops.Mutation(g.count, nb, "local")
    rng = random.Random(7)
    kinds = {"insert": 0, "delete": 0, "shift": 0, "local insert": 0}
    for _ in range(3000):
        plan = ops.random_plan(rng, g.count)
        out = ops.repair(rng, mutation(rng, plan), g.count)
        assert len(out) >= 2 and all(0 <= v < g.count for v in out)
        raw = mutation(rng, plan)
        if len(raw) == len(plan) - 1:
            kinds["delete"] += 1
        elif len(raw) == len(plan) + 1:
            i = next((k for k in range(len(plan)) if raw[k] != plan[k]), len(plan))
            assert raw[:i] + raw[i + 1 :] == plan
            near = [plan[k] for k in (i - 1, i) if 0 <= k < len(plan)]
            kinds["local insert" if any(raw[i] in nb[w] for w in near) else "insert"] += 1
        else:
            diff = [k for k in range(len(plan)) if raw[k] != plan[k]]
            if diff:  # a shift (a delete from a 2-waypoint plan leaves it unchanged)
                assert len(diff) == 1 and raw[diff[0]] in nb[plan[diff[0]]]
                kinds["shift"] += 1
    assert all(n > 500 for n in kinds.values()), kinds  # every move is drawn, each about 1/4


def test_reference_mutation_is_the_published_insert_delete():
    mutation = ops.Mutation(30)
    a, b = random.Random(11), random.Random(11)
    for _ in range(500):
        plan = ops.random_plan(a, 30)
        assert plan == ops.random_plan(b, 30)
        assert mutation(a, plan) == ops.mutate(b, plan, 30)
    with pytest.raises(ValueError, match="lattice neighbours"):
        ops.Mutation(30, (), "local")


def _cell_id(grid, cell) -> int:
    cell = np.asarray(cell)
    if np.any(cell < 0) or np.any(cell >= np.array(grid.shape)):
        return -1
    return int(grid.index_of_cells()[tuple(cell)])


def test_greedy_shift_straightens_a_corner(sphere_problem):
    g = sphere_problem.grid
    shift = ops.GreedyShift.of(sphere_problem, g.neighbours())
    top = g.cells[g.cells[:, 2] == g.cells[:, 2].max()]
    for a in top:  # a kept run a, a+x, a+2x on the top level with a kept cell a+x+y beside it
        ids = [_cell_id(g, a + d) for d in ((0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1, 0))]
        if min(ids) >= 0:
            break
    else:
        pytest.fail("no straight run of three cells on the top level")
    start, middle, end, bent = ids
    assert shift([start, bent, end], 1) == middle
    assert shift([start, middle, end], 1) == middle  # already straight: stays


def test_greedy_shift_never_makes_the_path_dearer_and_moves_one_step(sphere_problem):
    from mocpp_app.energy import path_energy

    g, s = sphere_problem.grid, sphere_problem.settings
    nb = g.neighbours()
    shift = ops.GreedyShift.of(sphere_problem, nb)
    rng = random.Random(3)
    moved = 0
    for _ in range(300):
        plan = ops.random_plan(rng, g.count)
        i = rng.randrange(len(plan))
        out = list(plan)
        out[i] = shift(plan, i)
        assert out[i] == plan[i] or out[i] in nb[plan[i]]
        if out[i] == plan[i]:
            continue
        moved += 1
        energy = [path_energy(g.points[p], s.w_trans, s.w_rot) for p in (out, plan)]
        assert energy[0] < energy[1]
        assert all(out[k] != out[k + 1] for k in range(len(out) - 1))
        near = [out[k] for k in (i - 1, i + 1) if 0 <= k < len(out)]
        a = np.repeat(g.points[out[i]][None], len(near), axis=0)
        assert sphere_problem.distance.segments_clear(a, g.points[near], s.safety_buffer).all()
    assert moved > 60  # enough moves for the checks above to mean something (117 of 300 here)


def test_smooth_mutation_draws_all_five_moves(sphere_problem):
    g = sphere_problem.grid
    mutation = ops.Mutation.of(sphere_problem, "smooth")
    assert mutation.kind == "smooth" and mutation.greedy is not None
    rng = random.Random(5)
    shapes = {"longer": 0, "shorter": 0, "greedy": 0, "other shift": 0}
    for _ in range(1000):
        plan = ops.random_plan(rng, g.count)
        out = mutation(rng, plan)
        assert all(0 <= v < g.count for v in out)
        if len(out) != len(plan):
            shapes["longer" if len(out) > len(plan) else "shorter"] += 1
            continue
        diff = [k for k in range(len(plan)) if out[k] != plan[k]]
        if diff:
            (i,) = diff
            greedy = mutation.greedy(plan, i)
            shapes["greedy" if out[i] == greedy else "other shift"] += 1
    # random + neighbour inserts are 2/5, deletes 1/5, random shifts and greedy ones 1/5 each
    assert shapes["longer"] > 300 and shapes["shorter"] > 120
    assert shapes["greedy"] > 150 and shapes["other shift"] > 120, shapes
    with pytest.raises(ValueError, match="GreedyShift"):
        ops.Mutation(g.count, g.neighbours(), "smooth")
