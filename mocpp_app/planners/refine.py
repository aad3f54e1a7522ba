"""Refinement of one plan (a memetic local search, after Moscato): lower its energy without losing
what it sees.

Waypoints are positions: the grid is where a search starts, not a cage. Each step generates every
candidate move of the current path at once (drop a waypoint, shortcut a run of waypoints, move a
waypoint toward the line through its neighbours, cut a corner with two points, round a corner with
3-6 points of a Bezier arc; 2-opt reversal and Or-opt relocation on the open path only when the local
moves find nothing) and prices them with the energy model in one vectorised pass over the changed
windows (`priced`). The rendering of new edges is what costs, so candidates are ranked without it:
`CoverageView` gives, from the current path's edge memo, the area only the edges a candidate removes
see. Candidates are ranked by energy saved per area they must see again (1 + lost / median triangle
area): a move that loses nothing by its saving alone, and a large saving that risks a little area
before a tiny lossless one (putting every lossless move first spent the budget on millimetre shifts:
on 12 front plans of published-operator runs, 100 evaluations each, this ranking ended lower on 11,
the totals 8 % lower on the sphere, 7 % on the SSIV, 2.5 % on the manifold). `batch` of them with
stretches apart are scored per call by the real coverage engine at the problem's fidelity
(`InspectionProblem.evaluate_many`: new edges render in one batch, known ones come from the memo),
and every one that is cheaper, has no more collisions
(a new edge inside the safety buffer collides) and a coverage score no worse than the starting plan's
is combined greedily into the step's move (each combination re-scored; its edges are all known).
Where it has proved worth it on the problem, a coarse screen (CoarseScreen: 256 px images on the
same workers) first turns down the candidates that would lose coverage, unrendered at full fidelity.
The search stops at a local optimum, on `max_seconds`, on `max_evaluations` or when `cancel` is set. No
randomness: the same plan and problem give the same result for the same evaluation budget (a time
limit cuts the search where the machine got to, and the screen's trial weighs measured frame times,
so whether a host uses it can differ, which changes a result only where it turns a good candidate
down).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from mocpp_app.coverage.cache import edge_keys
from mocpp_app.coverage.views import snapshot_positions
from mocpp_app.energy import edge_lengths, edge_vectors, energies_of_edges, path_energy, turn_cosines_of
from mocpp_app.errors import MocppError

MOVE_KINDS = ("drop", "shortcut", "shift", "corner", "round", "two_opt", "or_opt")
MAX_SHORTCUT = 4  # waypoints a shortcut may skip
SHIFT_STEPS = (0.25, 0.5, 0.75, 1.0)  # fractions of the way toward the straightening target
CORNER_CUTS = (0.2, 0.35, 0.5)  # corner cut points, as fractions of the shorter adjacent edge
ROUND_POINTS = (3, 4, 5, 6)  # points of a rounded corner
ROUND_CUTS = (0.35, 0.5, 0.7, 0.9)  # where a rounded corner starts, as fractions of the shorter edge
TWO_OPT_SPAN = 30  # longest reversed run
OR_OPT_SEGMENT = 3  # longest relocated run
OR_OPT_SPAN = 15  # farthest relocation, in positions
POSITION_DECIMALS = 4  # new waypoints are rounded as run files write them (0.1 mm)
ENERGY_TOL = 1e-9
SCORE_TOL = 1e-12
CHUNK_ELEMENTS = 2_000_000  # (paths x waypoints) priced per path_energies call
SCREEN_PIXELS = 256  # the coarse screen's image side (InspectionProblem.coarse)
SCREEN_TOL = 1e-3  # coverage score a screened candidate may lose beyond the slack and still be scored
SCREEN_TRIAL = 48  # doubtful candidates scored both ways before the screen is applied on a problem
SCREEN_MIN_GAIN = 1.2  # render time it must save per render time it costs (in the trial) to be applied

Stretch = tuple[int, int, np.ndarray]  # cur[lo:hi] replaced by points


@dataclass(frozen=True)
class RefineStep:
    """What refinement reports after each accepted move (for progress bars and the workbench)."""

    moves: int
    kind: str
    energy: float
    coverage_score: float
    evaluations: int
    elapsed_s: float
    fraction: float | None


@dataclass(frozen=True)
class RefineResult:
    """A refined plan, its real scores and those of the plan it started from."""

    waypoints: np.ndarray  # (N, 3)
    coverage_score: float
    energy: float
    collisions: int
    start_coverage_score: float
    start_energy: float
    moves: dict[str, int] = field(default_factory=dict)  # accepted moves per kind
    evaluations: int = 0  # candidate plans scored (by the coarse screen or the coverage engine)
    screened: int = 0  # of them, those the coarse screen turned down (not rendered at full fidelity)
    new_edges: int = 0  # edges not in the memo (computed, or found colliding)
    elapsed_s: float = 0.0
    stopped: str = "converged"  # converged | seconds | evaluations | cancelled

    @property
    def objectives(self) -> tuple[float, float]:
        return (self.coverage_score, self.energy)

    def to_dict(self) -> dict:
        return {
            "start": [round(self.start_coverage_score, 6), round(self.start_energy, 6)],
            "moves": dict(self.moves),
            "evaluations": self.evaluations,
            "screened": self.screened,
            "new_edges": self.new_edges,
            "elapsed_s": round(self.elapsed_s, 3),
            "stopped": self.stopped,
        }


@dataclass
class RefineMemory:
    """What a refinement carries from one call to the next on the same plan (refine_plan's
    `memory`): the coverage cap of the first call, and the candidates that failed since the plan
    last changed. Without it a new call starts by scoring again the best-ranked candidates the last
    one already found wanting: on the sphere, a repaired copy refined in 5 calls of 40 evaluations
    went from 35.06 to 34.46, in one call of 200 to 30.80."""

    cap: float | None = None
    failed: set[bytes] = field(default_factory=set)  # candidates (by the stretch they change)
    since_clear: int = 0  # moves accepted since `failed` was last emptied


# -- candidate moves ---------------------------------------------------------------------------------
@dataclass
class Candidates:
    """Candidate paths of one step: index arrays into `table` (the current points, then new ones)."""

    table: np.ndarray  # (N + K, 3)
    groups: list[tuple[str, np.ndarray]]  # (kind, (C, m) int indices), equal m within a group
    size: int  # N: table[:N] is the current path, in order


def _round(points: np.ndarray) -> np.ndarray:
    return np.round(points, POSITION_DECIMALS)


def candidate_moves(points: np.ndarray, kinds: tuple[str, ...] = MOVE_KINDS) -> Candidates:
    """Every candidate move of the given kinds on an open path (N, 3), as index arrays (no Python loop
    over candidates)."""
    n = len(points)
    new_points: list[np.ndarray] = []
    groups: list[tuple[str, np.ndarray]] = []
    offset = [n]

    def add_points(p: np.ndarray) -> np.ndarray:
        """Table indices of new points p (K, 3)."""
        start = offset[0]
        new_points.append(_round(p))
        offset[0] += len(p)
        return np.arange(start, start + len(p))

    # drop one waypoint / shortcut a run of k: delete idx[i:i+k]
    for k in range(1, MAX_SHORTCUT + 1):
        if n - k < 2:
            break
        starts = np.arange(n - k + 1)
        j = np.arange(n - k)
        groups.append(("drop" if k == 1 else "shortcut", j[None] + k * (j[None] >= starts[:, None])))

    if n >= 3:
        # shift an interior waypoint toward its neighbours' midpoint or its foot on their line
        i = np.arange(1, n - 1)
        prev, cur, nxt = points[i - 1], points[i], points[i + 1]
        d = nxt - prev
        dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", cur - prev, d) / dd, 0.0, 1.0)
        targets = np.stack([0.5 * (prev + nxt), prev + t[:, None] * d], axis=1)  # (I, 2, 3)
        steps = np.asarray(SHIFT_STEPS)
        moved = cur[:, None, None] + steps[None, :, None, None] * (targets[:, None] - cur[:, None, None])
        owner = np.repeat(i, len(steps) * 2)
        ids = add_points(moved.reshape(-1, 3))
        idx = np.repeat(np.arange(n)[None], len(ids), axis=0)
        idx[np.arange(len(ids)), owner] = ids
        groups.append(("shift", idx))

        # cut a corner: waypoint i becomes two points on its adjacent edges, turning in two steps
        u1, u2 = prev - cur, nxt - cur
        l1, l2 = np.linalg.norm(u1, axis=1), np.linalg.norm(u2, axis=1)
        short = np.minimum(l1, l2)
        cuts = np.asarray(CORNER_CUTS)
        dist = short[:, None] * cuts[None]  # (I, S)
        a = cur[:, None] + dist[..., None] * (u1 / np.maximum(l1, 1e-12)[:, None])[:, None]
        b = cur[:, None] + dist[..., None] * (u2 / np.maximum(l2, 1e-12)[:, None])[:, None]
        ia = add_points(a.reshape(-1, 3))
        ib = add_points(b.reshape(-1, 3))
        owner = np.repeat(i, len(cuts))
        j = np.arange(n + 1)[None]
        o = owner[:, None]
        idx = np.where(j < o, j, np.where(j == o, ia[:, None], np.where(j == o + 1, ib[:, None], j - 1)))
        groups.append(("corner", idx))

        # round a corner: waypoint i becomes k points of the quadratic Bezier from a to b with the
        # corner as control point, the turn spread over k steps (what repeated corner cuts approach,
        # with k + 1 new edges instead of about 3 per cut)
        if "round" in kinds:
            dist = short[:, None] * np.asarray(ROUND_CUTS)[None]  # (I, R)
            a = cur[:, None] + dist[..., None] * (u1 / np.maximum(l1, 1e-12)[:, None])[:, None]
            b = cur[:, None] + dist[..., None] * (u2 / np.maximum(l2, 1e-12)[:, None])[:, None]
            owner = np.repeat(i, len(ROUND_CUTS))
            for k in ROUND_POINTS:
                t = np.linspace(0.0, 1.0, k)[None, None, :, None]
                curve = (
                    (1 - t) ** 2 * a[:, :, None] + 2 * t * (1 - t) * cur[:, None, None] + t**2 * b[:, :, None]
                )
                ids = add_points(curve.reshape(-1, 3)).reshape(-1, k)  # (I * S, k)
                j = np.arange(n - 1 + k)[None]
                o = owner[:, None]
                rel = np.clip(j - o, 0, k - 1)
                inner = np.take_along_axis(ids, rel, axis=1)
                idx = np.where(j < o, j, np.where(j < o + k, inner, j - k + 1))
                groups.append(("round", idx))

    # shorten an end: the first or last waypoint moved along its edge
    if n >= 2:
        ends = np.array(
            [points[0] + s * (points[1] - points[0]) for s in (0.25, 0.5)]
            + [points[-1] + s * (points[-2] - points[-1]) for s in (0.25, 0.5)]
        )
        ids = add_points(ends)
        idx = np.repeat(np.arange(n)[None], 4, axis=0)
        idx[:2, 0] = ids[:2]
        idx[2:, n - 1] = ids[2:]
        groups.append(("shift", idx))

    # 2-opt on the open path: reverse idx[a:b] (b - a >= 2; a = 0 or b = n reverses an end)
    if "two_opt" in kinds:
        a, b = (v.ravel() for v in np.meshgrid(np.arange(n), np.arange(n + 1), indexing="ij"))
        keep = (b >= a + 2) & (b <= np.minimum(n, a + TWO_OPT_SPAN)) & (b - a < n)
        if keep.any():  # a-major, as the moves are listed everywhere
            lo, hi = a[keep][:, None], b[keep][:, None]
            j = np.arange(n)[None]
            groups.append(("two_opt", np.where((j >= lo) & (j < hi), lo + hi - 1 - j, j)))

    # Or-opt: move the run idx[i:i+s] (forward or reversed) to gap p of the remaining path
    for s in range(1, min(OR_OPT_SEGMENT, n - 1) + 1) if "or_opt" in kinds else ():
        i, p = (v.ravel() for v in np.meshgrid(np.arange(n - s + 1), np.arange(n - s + 1), indexing="ij"))
        keep = (p != i) & (np.abs(p - i) <= OR_OPT_SPAN)
        revs = (0, 1) if s > 1 else (0,)
        c = np.stack(  # (i, p, rev), i-major then p then rev
            [np.repeat(i[keep], len(revs)), np.repeat(p[keep], len(revs)), np.tile(revs, int(keep.sum()))],
            axis=1,
        )
        if not len(c):
            continue
        i, p, rev = c[:, :1], c[:, 1:2], c[:, 2:]
        j = np.arange(n)[None]
        q = j - p
        seg = np.where(rev == 1, i + s - 1 - q, i + q)
        before, after = j + s * (j >= i), (j - s) + s * (j - s >= i)  # indices into the path without the run
        idx = np.where(j < p, before, np.where(j < p + s, seg, after))
        groups.append(("or_opt", idx))

    table = np.concatenate([points, *new_points]) if new_points else points
    return Candidates(table, [(kind, idx) for kind, idx in groups if kind in kinds], n)


def priced(cands: Candidates, w_trans: float, w_rot: float, min_edge: float, below: float):
    """(kinds, index arrays, path energies, spans) of every candidate whose path energy is below
    `below`, cheapest first; candidates with an edge shorter than `min_edge` are left out. A span
    (lo, hi) says where the candidate's points differ from the current path's (coordinates, not table
    indices): it replaces cur[lo:hi] by its own points [lo, m - (n - hi)) (the refinement's Stretch).

    Incremental: a candidate equals the current path but for one stretch, so its energy is the
    current path's minus that of the current window around the stretch plus that of its own window
    (two unchanged waypoints of context either side carry every edge and turn the change touches).
    Only the windows' points are gathered: pricing stays linear in the candidates, not candidates x
    path length (the whole paths made refinement quadratic as plans grew)."""
    n, table = cands.size, cands.table
    d, length = edge_vectors(table[:n])
    turn = 1.0 - turn_cosines_of(d, length)  # at waypoints 1..n-2 (prefix sums: any window's part)
    edge_sum = np.r_[0.0, np.cumsum(length)]
    turn_sum = np.r_[0.0, np.cumsum(turn)]
    base = w_trans * edge_sum[-1] + w_rot * turn_sum[-1]
    shortest_before = np.r_[np.inf, np.minimum.accumulate(length)]  # [a]: over edges 0..a-1
    shortest_after = np.r_[np.minimum.accumulate(length[::-1])[::-1], np.inf]  # [b]: edges b..n-2
    canon = _coordinate_ids(table)  # equal ids: equal coordinates (a new point may repeat an old one)
    rows_of = np.arange(len(table))
    kinds, paths, energies, spans = [], [], [], []
    for kind, idx in cands.groups:
        if len(idx) == 0 or idx.shape[1] < 2:
            continue
        m = idx.shape[1]
        rows = max(1, CHUNK_ELEMENTS // m)
        for start in range(0, len(idx), rows):
            block = idx[start : start + rows]
            pre, hi = _spans(rows_of, block, n).T  # by table rows: the window a change touches
            suf = n - hi
            a = np.maximum(pre - 2, 0)
            end_q = np.minimum(m - suf + 2, m)  # the candidate's window is its [a, end_q)
            end_c = np.minimum(n - suf + 2, n)  # the current path's is its [a, end_c)
            width = end_q - a
            cols = np.minimum(a[:, None] + np.arange(int(width.max())), end_q[:, None] - 1)
            window = table[np.take_along_axis(block, cols, axis=1)]  # the last point repeated: no cost
            wd, wl = edge_vectors(window)
            own = energies_of_edges(wd, wl, w_trans, w_rot)
            cur_part = w_trans * (edge_sum[end_c - 1] - edge_sum[a]) + w_rot * (
                turn_sum[np.maximum(end_c - 2, a)] - turn_sum[a]
            )
            e = base - cur_part + own
            wl[np.arange(wl.shape[1])[None] >= (width - 1)[:, None]] = np.inf  # the repeats' edges
            shortest = np.minimum(
                np.minimum(shortest_before[a], shortest_after[end_c - 1]), wl.min(axis=1, initial=np.inf)
            )
            ok = np.flatnonzero((e < below) & (shortest >= min_edge))
            kinds += [kind] * len(ok)
            paths += list(block[ok])
            energies += e[ok].tolist()
            spans.append(_spans(canon, block[ok], n))
    energies = np.asarray(energies, dtype=float)
    order = np.argsort(energies, kind="stable")
    spans = np.concatenate(spans)[order] if spans else np.zeros((0, 2), dtype=np.int64)
    return [kinds[k] for k in order], [paths[k] for k in order], energies[order], spans


def _coordinate_ids(table: np.ndarray) -> np.ndarray:
    """(T,) ids of the table's points, equal where the coordinates are equal (-0.0 == 0.0)."""
    order = np.lexsort(table.T[::-1])
    rows = table[order]
    ids = np.empty(len(table), dtype=np.int64)
    ids[order] = np.r_[0, np.cumsum(np.any(rows[1:] != rows[:-1], axis=1))]
    return ids


def _spans(canon: np.ndarray, block: np.ndarray, n: int) -> np.ndarray:
    """(C, 2) (lo, hi) of candidates `block` (C, m) of a path of n points: cur[lo:hi] is what they
    change, by coordinates: the longest common prefix and (not overlapping it) suffix kept."""
    m = block.shape[1]
    k = min(m, n)
    if not len(block):
        return np.zeros((0, 2), dtype=np.int64)
    ids = canon[block]
    head = ids[:, :k] != canon[:k]
    pre = np.where(head.any(axis=1), head.argmax(axis=1), k)
    tail = ids[:, m - k :][:, ::-1] != canon[n - k : n][::-1]
    suf = np.minimum(np.where(tail.any(axis=1), tail.argmax(axis=1), k), k - pre)
    return np.stack([pre, n - suf], axis=1)


# -- the incremental coverage view -------------------------------------------------------------------
class CoverageView:
    """What the current path sees, per edge, for ranking candidate moves without rendering: the area a
    candidate would lose (triangles seen only by the edges it removes) comes from prefix sums over the
    edges' visibility rows. Only a ranking aid: every candidate is still scored by the real engine."""

    def __init__(self, problem, points: np.ndarray, areas: np.ndarray) -> None:
        keys = edge_keys(points[:-1], points[1:])
        recs = [problem.cache.get(k) for k in keys]
        if any(r is None for r in recs):  # evicted from the memo: score the path again (recomputes)
            problem.evaluate(points)
            recs = [problem.cache.get(k) for k in keys]
        rows = np.zeros((len(recs) + 1, len(areas)), dtype=np.int32)
        for e, rec in enumerate(recs):
            if rec is not None and not rec.collides and len(rec.visible):
                rows[e + 1, rec.visible] = 1
        self.prefix = np.cumsum(rows, axis=0, dtype=np.int32)  # (E + 1, F)
        self.count = self.prefix[-1]
        self.areas = areas

    def lost_areas(self, r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
        """Per pair, the area seen only by edges r0..r1-1 (what removing them loses unless new edges
        see it); each distinct pair computed once."""
        pairs, inverse = np.unique(np.stack([r0, r1], axis=1), axis=0, return_inverse=True)
        out = np.empty(len(pairs))
        for u, (a, b) in enumerate(pairs.tolist()):
            removed = self.prefix[b] - self.prefix[a]
            out[u] = float(self.areas[(self.count > 0) & (removed == self.count)].sum())
        return out[inverse.ravel()]


# -- the search --------------------------------------------------------------------------------------
LOCAL_KINDS = (
    "drop",
    "shortcut",
    "shift",
    "corner",
    "round",
)  # tried first: few candidates, most of the gain
REORDER_KINDS = ("two_opt", "or_opt")  # many candidates: priced only when the local moves find nothing


class CoarseScreen:
    """The coarse screen of one problem (InspectionProblem.coarse) and whether it earns its use there.

    A candidate whose removed edges see something the rest of the path does not (lost > 0) is
    doubtful; the screen turns one down when its coarse coverage score is worse than the current
    plan's coarse score by more than the slack plus SCREEN_TOL. Its first SCREEN_TRIAL doubtful
    candidates on a problem are scored both ways, its verdict not applied, counting the coarse frames
    it rendered and the full-fidelity frames of the new edges of those it would have turned down;
    it is applied from then on only if it turned down no good candidate and would have saved
    SCREEN_MIN_GAIN times the render time it cost, at the frame times measured on this problem (a
    coarse frame costs a fifth of a full one on the bundled sphere's 960 triangles, a third on the
    SSIV's 25 584: with many triangles the pixels are not what costs). So whether it is used depends
    on the host's timing; what it changes is only which candidates a false rejection drops (none in
    the trials below), and every accepted move is scored at full fidelity. Replayed on five default
    runs each: on the sphere (1.6 m triangles) it turned down 70-85 % of the doubtful candidates and
    no good one, and cut the full-fidelity frames by 42 %; on the SSIV (4 cm triangles, thin parts
    that 256 px images misjudge) it turned down 21-32 %, mostly candidates with few new frames, and
    cost 2-5 s more than it saved. The trial is kept on the coarse problem (`screen_trial`), so
    every refinement on the problem shares it, and its verdict is taken once."""

    def __init__(self, problem, coarse) -> None:
        self.problem = problem
        self.coarse = coarse
        self.trial: dict = coarse.screen_trial  # verdicts [(turned down, good)], saved, spent frames
        self.trial.setdefault("verdicts", [])
        self.trial.setdefault("saved", 0)
        self.trial.setdefault("spent", 0)
        self.trial.setdefault("spent_s", 0.0)
        self._cur: tuple[bytes, float] | None = None  # the current plan's coarse score

    @property
    def trusted(self) -> bool | None:
        """None while on trial, then whether the screen is applied on this problem."""
        verdicts = self.trial["verdicts"]
        if len(verdicts) < SCREEN_TRIAL:
            return None
        if "trusted" not in self.trial:  # decided once, at the trial's end
            service = self.problem.visibility
            full_s = service.seconds / max(service.frames_rendered, 1)  # per full-fidelity frame
            saved_s = self.trial["saved"] * full_s
            wrong = sum(down and ok for down, ok in verdicts)
            self.trial["trusted"] = wrong == 0 and saved_s >= SCREEN_MIN_GAIN * self.trial["spent_s"]
        return self.trial["trusted"]

    def _new_frames(self, points: np.ndarray) -> int:
        """Full-fidelity frames the path's edges not yet in the memo would render."""
        s = self.problem.settings
        cams = len(s.cameras())
        keys = edge_keys(points[:-1], points[1:])
        return sum(
            cams * len(snapshot_positions(p, q, s.snapshot_spacing))
            for p, q, k in zip(points[:-1], points[1:], keys)
            if k not in self.problem.cache
        )

    def split(
        self, chunk: list[_Candidate], cur: np.ndarray, collisions: int, slack: float
    ) -> tuple[list[_Candidate], dict[int, bool], list[_Candidate]]:
        """(candidates to score in full, the trial's coarse verdicts among them by id: True turned
        down, candidates turned down)."""
        trusted = self.trusted
        doubtful = [c for c in chunk if c.lost > 0]
        if trusted is False or not doubtful:
            return chunk, {}, []
        frames0, t0 = self.coarse.visibility.frames, time.perf_counter()
        key = cur.tobytes()
        if self._cur is None or self._cur[0] != key:
            self._cur = (key, self.coarse.evaluate(cur).coverage_score)
        bound = self._cur[1] + slack + SCREEN_TOL
        rough = self.coarse.evaluate_many([c.points for c in doubtful])
        down = {
            id(c): ev.coverage_score > bound or ev.collisions > collisions for c, ev in zip(doubtful, rough)
        }
        if trusted is None:  # on trial: everything scored in full, the verdicts compared
            room = SCREEN_TRIAL - len(self.trial["verdicts"])
            judged = doubtful[:room]
            self.trial["spent"] += self.coarse.visibility.frames - frames0
            self.trial["spent_s"] += time.perf_counter() - t0
            self.trial["saved"] += sum(self._new_frames(c.points) for c in judged if down[id(c)])
            return chunk, {id(c): down[id(c)] for c in judged}, []
        out = [c for c in chunk if down.get(id(c), False)]
        return [c for c in chunk if not down.get(id(c), False)], {}, out

    def record(self, turned_down: bool, good: bool) -> None:
        if len(self.trial["verdicts"]) < SCREEN_TRIAL:
            self.trial["verdicts"].append((bool(turned_down), bool(good)))


@dataclass
class _Candidate:
    kind: str
    points: np.ndarray  # the candidate path
    stretch: Stretch
    sig: bytes
    gain: float  # energy saved if it keeps coverage and collides nowhere
    lost: float  # area only the removed edges see (the new ones must see it again)


def refine_plan(
    problem,
    waypoints,
    max_seconds: float | None = 60.0,
    callback: Callable[[RefineStep], None] | None = None,
    max_evaluations: int | None = None,
    cancel: threading.Event | None = None,
    batch: int = 8,
    min_edge: float = 0.5,
    kinds: tuple[str, ...] = MOVE_KINDS,
    memory: RefineMemory | None = None,
    screen_pixels: int | None = SCREEN_PIXELS,
) -> RefineResult:
    """Refine one plan (grid IDs or (N, 3) positions) on `problem`; see the module docstring.

    Each step ranks the candidates of the local moves (the reorders only when those find nothing):
    first those whose removed edges see nothing the rest of the path (and the coverage slack) does not
    cover, by energy saved, then the others by energy saved per triangle area they must see again.
    `batch` candidates with disjoint stretches are scored per engine call (their new edges render
    together); every one that passes is combined greedily (each combination re-scored). No new edge
    is shorter than `min_edge` metres (or than the plan's own shortest edge, if shorter); `kinds`
    picks the moves tried (MOVE_KINDS). A `memory` given to successive calls, each on the previous
    one's result, makes them continue one search instead of restarting it (RefineMemory).

    With `screen_pixels` (None: off) and cameras at least twice that size, doubtful candidates are
    first scored through images of about that side (InspectionProblem.coarse; the default
    SCREEN_PIXELS is 1/16 of the reference pixels), and once that screen has proved itself on the
    problem (CoarseScreen) only those it lets through are rendered at full fidelity; the others
    count as evaluated and failed. Every accepted move is scored at the problem's fidelity. On the
    final stages of five default sphere runs the screen cut the full-fidelity frames by 42 %."""
    unknown = set(kinds) - set(MOVE_KINDS)
    if unknown or not kinds:
        raise MocppError(f"refine: moves must be some of {', '.join(MOVE_KINDS)}, got {', '.join(kinds)}")
    if max_seconds is not None and not (max_seconds >= 0):
        raise MocppError(f"refine: max_seconds must be >= 0, got {max_seconds}")
    if max_evaluations is not None and max_evaluations < 0:
        raise MocppError(f"refine: max_evaluations must be >= 0, got {max_evaluations}")
    started = time.monotonic()
    points, _ = problem.positions(waypoints)
    if len(points) < 2:
        raise MocppError("refine: a plan needs at least two distinct waypoints")
    s = problem.settings
    areas = np.asarray(problem.face_areas, dtype=float)
    total = float(areas.sum())
    misses0 = problem.cache.misses
    first = problem.evaluate(points)
    cur, cur_ev = points, first
    memory = RefineMemory() if memory is None else memory
    if memory.cap is None:
        memory.cap = first.coverage_score + SCORE_TOL
    cap = memory.cap
    moves = dict.fromkeys(MOVE_KINDS, 0)
    evaluations, accepted, screened = 0, 0, 0
    coarse = problem.coarse(screen_pixels) if screen_pixels else None
    screen = CoarseScreen(problem, coarse) if coarse is not None else None
    failed = memory.failed
    stopped = "converged"
    local = tuple(k for k in kinds if k in LOCAL_KINDS)
    tiers = [t for t in (local, tuple(k for k in kinds if k in REORDER_KINDS)) if t]

    def limit() -> str | None:
        if cancel is not None and cancel.is_set():
            return "cancelled"
        if max_seconds is not None and time.monotonic() - started >= max_seconds:
            return "seconds"
        if max_evaluations is not None and evaluations >= max_evaluations:
            return "evaluations"
        return None

    def good(ev) -> bool:
        """No more collisions, coverage score no worse than the start's, cheaper than now."""
        return (
            ev.collisions <= cur_ev.collisions
            and ev.coverage_score <= cap
            and ev.energy < cur_ev.energy - ENERGY_TOL
        )

    def fraction() -> float | None:
        parts = []
        if max_seconds:
            parts.append((time.monotonic() - started) / max_seconds)
        if max_evaluations:
            parts.append(evaluations / max_evaluations)
        return min(1.0, max(parts)) if parts else None

    fresh: set[bytes] = set()  # candidates failed since the current ranking (it still offers them)

    def fail(sig: bytes) -> None:
        if sig not in failed:
            failed.add(sig)
            fresh.add(sig)

    def ranked(tier: tuple[str, ...]) -> _Queue:
        """The tier's cheaper candidates of `cur`, not known to fail when ranked, best bet first."""
        path, n = cur, len(cur)
        short = float(edge_lengths(path).min())
        cands = candidate_moves(path, tier)
        base = path_energy(path, s.w_trans, s.w_rot)
        floor = min(min_edge, short) * (1 - 1e-9)
        labels, paths, energies, spans = priced(cands, s.w_trans, s.w_rot, floor, base - ENERGY_TOL)
        fresh.clear()
        if not paths:
            return _Queue(iter(()))
        view = CoverageView(problem, path, areas)
        slack = max(0.0, (cap - cur_ev.coverage_score) * total)
        gain = base - energies
        r0, r1 = np.maximum(spans[:, 0] - 1, 0), np.minimum(spans[:, 1], n - 1)  # the removed edges
        lost = np.maximum(0.0, view.lost_areas(r0, r1) - slack)
        unit = float(np.median(areas)) if len(areas) else 1.0
        order = np.argsort(-gain / (1.0 + lost / unit), kind="stable")

        def made():  # a candidate is made only when a chunk reaches it
            for k in order.tolist():
                lo, hi = (int(v) for v in spans[k])
                pts = cands.table[paths[k]]
                stretch = (lo, hi, pts[lo : len(pts) - (n - hi)])
                sig = _signature(path, stretch)
                if sig in failed and sig not in fresh:
                    continue
                yield _Candidate(labels[k], pts, stretch, sig, float(gain[k]), float(lost[k]))

        return _Queue(made())

    while True:
        why = limit()
        if why:
            stopped = why
            break
        passed: list[tuple[str, Stretch, object]] = []
        for tier in tiers:
            pending = ranked(tier)
            while not passed:
                why = limit()
                if why:
                    break
                chunk = pending.take(batch)
                if not chunk:
                    break
                if max_evaluations is not None:
                    chunk = chunk[: max(1, max_evaluations - evaluations)]
                evaluations += len(chunk)
                trial: dict[int, bool] = {}
                if screen is not None:
                    slack = max(0.0, cap - cur_ev.coverage_score)
                    chunk, trial, out = screen.split(chunk, cur, cur_ev.collisions, slack)
                    for c in out:
                        fail(c.sig)
                    screened += len(out)
                evs = problem.evaluate_many([c.points for c in chunk]) if chunk else []
                for c, ev in zip(chunk, evs):
                    if id(c) in trial:
                        screen.record(trial[id(c)], good(ev))
                    if good(ev):
                        passed.append((c.kind, c.stretch, ev))
                    else:
                        fail(c.sig)
            if passed or limit():
                break
        if not passed:
            why = limit()
            if why is None and failed and memory.since_clear:
                failed.clear()  # the plan changed since they failed: give them one more look
                memory.since_clear = 0
                continue
            stopped = why or "converged"
            break
        passed.sort(key=lambda c: c[2].energy)
        kind, stretch, ev = passed[0]
        chosen = [(kind, stretch)]
        new_path = _apply(cur, [stretch])
        for kind2, stretch2, _ in passed[1:]:  # moves far apart, each good alone: add them one by one
            if max_evaluations is not None and evaluations >= max_evaluations:
                break
            lo, hi, _ = stretch2
            if not all(hi + 2 <= d[1][0] or d[1][1] + 2 <= lo for d in chosen):
                continue
            both = _apply(cur, [c[1] for c in chosen] + [stretch2])
            both_ev = problem.evaluate(both)  # every edge is in the memo: no rendering
            evaluations += 1
            if good(both_ev) and both_ev.energy < ev.energy - ENERGY_TOL:
                chosen.append((kind2, stretch2))
                new_path, ev = both, both_ev
        cur, cur_ev = new_path, ev
        memory.since_clear += 1
        for kind, _ in chosen:
            moves[kind] += 1
            accepted += 1
        if callback is not None:
            elapsed = time.monotonic() - started
            callback(
                RefineStep(
                    accepted,
                    "+".join(k for k, _ in chosen),
                    cur_ev.energy,
                    cur_ev.coverage_score,
                    evaluations,
                    elapsed,
                    fraction(),
                )
            )
    return RefineResult(
        waypoints=cur,
        coverage_score=cur_ev.coverage_score,
        energy=cur_ev.energy,
        collisions=cur_ev.collisions,
        start_coverage_score=first.coverage_score,
        start_energy=first.energy,
        moves={k: v for k, v in moves.items() if v},
        evaluations=evaluations,
        screened=screened,
        new_edges=problem.cache.misses - misses0,
        elapsed_s=time.monotonic() - started,
        stopped=stopped,
    )


class _Queue:
    """Ranked candidates, made from the ranking as chunks reach them (a step mostly takes a few chunks
    of the hundreds ranked); `held` are those made and passed over, in order, ahead of the rest."""

    def __init__(self, source: Iterator[_Candidate]) -> None:
        self.source = source
        self.held: list[_Candidate] = []

    def take(self, batch: int) -> list[_Candidate]:
        """Up to `batch` candidates, best first, whose stretches lie apart (taken out)."""
        taken: list[_Candidate] = []
        rest: list[_Candidate] = []

        def offer(c: _Candidate) -> None:
            lo, hi, _ = c.stretch
            if len(taken) < batch and all(hi + 2 <= d.stretch[0] or d.stretch[1] + 2 <= lo for d in taken):
                taken.append(c)
            else:
                rest.append(c)

        for c in self.held:
            offer(c)
        while len(taken) < batch:
            c = next(self.source, None)
            if c is None:
                break
            offer(c)
        self.held = rest
        return taken


def _signature(cur: np.ndarray, stretch: Stretch) -> bytes:
    """A candidate by the stretch it changes, with one waypoint of context either side, so one that
    failed is not scored again (until `failed` is emptied)."""
    lo, hi, pts = stretch
    return cur[max(0, lo - 1) : hi + 1].tobytes() + b"|" + pts.tobytes()


def _disjoint(passed: list) -> list:
    """The best candidate and, greedily in the given order, others whose stretches lie at least two
    waypoints away from every one chosen (so their energy changes do not interact)."""
    chosen: list = []
    for c in passed:
        lo, hi, _ = c[1]
        if all(hi + 2 <= d[1][0] or d[1][1] + 2 <= lo for d in chosen):
            chosen.append(c)
    return chosen


def _apply(cur: np.ndarray, stretches: list[Stretch]) -> np.ndarray:
    """The path with each (disjoint) stretch replaced, from the last one back."""
    out = cur
    for lo, hi, pts in sorted(stretches, key=lambda st: -st[0]):
        out = np.concatenate([out[:lo], pts, out[hi:]])
    return out
