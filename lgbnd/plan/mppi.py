"""MPPI over trajectory-family parameters (paper Sec. III-E, Alg. 2).

The planner searches the 9-D penetrate-drag-scoop family (``pds``) when the scoop is
empty and the 6-D ``dump`` family when it holds material. Each iteration samples a
batch of parameter vectors, turns each into a tool path, predicts the terrain after
every path with a :class:`Dynamics` (one batched call), scores each prediction against
the target heightmap (:class:`lgbnd.plan.scene.Scorer`) and updates the sampling
distribution with MPPI weights. It stops when the time budget is spent or a fixed number
of iterations is done, and returns the best trajectory seen if it beats doing nothing
(:mod:`lgbnd.plan.result`).

Sampling happens in a normalised space ``u in [0, 1]^D`` that maps linearly onto each
parameter's valid range (x and y onto the workspace box). Iteration 0 samples ``u``
uniformly (with an :class:`ExcessPrior`, part of the scoops are centred on terrain
that stands above the target), taking turns with any ``proposals`` (given trajectories); later
iterations sample ``N(mean, std)`` and clip to [0, 1], except yaw, which wraps around
(it is periodic). A sample whose tip leaves the workspace at any pose, or whose scoop
leaves the workspace's ``tool_box``, is redrawn (:func:`draw_samples`) before anything
is rolled out. After each iteration, with costs ``c_i``::

    w_i  = exp(-(c_i - min c) / lambda) / sum_j exp(-(c_j - min c) / lambda)
    mean = sum_i w_i u_i                   (circular mean for yaw)
    std  = sqrt(sum_i w_i (u_i - mean)^2)  clipped to [min_std, max_std]

``lambda`` (``temperature``) is in the units of the cost, metres of mean L1. By default
(``temperature=None``) it is set per iteration from the batch itself,
``lambda = (median c - min c) / 5`` (so a median sample weighs e^-5 of the best one),
which keeps the update meaningful whatever the scale of the task's L1.

Budgets: with a budget and dynamics that measure their own cost (``step_cost``, a
:class:`StepCost` kept apart for dumps and scoops, per process; ``shards``, the processes a
batch is split over), every batch holds the first paths of at least :data:`FIT_POOL` draws that
fit in the time left (:func:`affordable_batch`, which passes over paths too long to finish; the
first batch of each kind is a probe of :data:`PROBE_BATCH`). The L-GBND adapter also checks the
deadline before every model step. A sample whose path has not finished when the deadline passes
is dropped (its cost is +inf and it does not count as a rollout), so a plan returns within about
one batched model step of its budget. The result always says how many rollouts, iterations and
which batch sizes it used.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from lgbnd.model.dynamics import LGBND
from lgbnd.plan.result import Candidate, PlanDecision, decide
from lgbnd.plan.screen import SweptVolumeScreen
from lgbnd.plan.scene import (
    LocalFrame,
    DEFAULT_DEPTH,
    STATE_FAMILY,
    Carried,
    PlanningError,
    Scorer,
    Workspace,
    beats_doing_nothing,
    carried_particles,
    check_state,
    is_carrying,
    planning_terrain,
    tool_path,
)
from lgbnd.model.rollout import rollout, working_set
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry, held_mask, tool_particles
from lgbnd_types import FAMILIES, Grid, Heightmap, TrajectoryParams


# -- dynamics ---------------------------------------------------------------------------
@dataclass
class BatchPrediction:
    """The terrains predicted after each of a batch of tool paths (:meth:`Dynamics.predict`)."""

    heightmaps: np.ndarray  # (B, ny, nx) float32 on the requested grid, NaN = no material
    holding: np.ndarray  # (B,) bool: the scoop holds material at the end of the path
    done: np.ndarray  # (B,) bool: finished before the deadline (rows of unfinished samples are meaningless)
    skipped: np.ndarray | None = None  # (B,) bool: the tool never reaches material; no model call, terrain as now
    sample_steps: int = 0  # model steps taken, summed over the samples (what the batch cost)


class Dynamics(Protocol):
    """Predicts the terrain after each of a batch of tool paths; must not change ``store``.

    ``carried``, when given, are particles held in the scoop at ``carried.pose``; each
    path starts by moving them rigidly to its first pose (transit between motions).
    ``deadline`` is a ``time.perf_counter()`` value; samples not finished by then are
    reported with ``done`` false.
    """

    scoop: ScoopGeometry

    def predict(
        self,
        store: TerrainStore,
        paths: Sequence[np.ndarray],
        grid: Grid,
        *,
        carried: Carried | None = None,
        deadline: float | None = None,
    ) -> BatchPrediction: ...


def reaches_material(store: TerrainStore, path: np.ndarray, scoop: ScoopGeometry, reach: float | None,
                     clearance: float) -> bool:
    """Whether the scoop can touch the terrain anywhere along ``path`` (T+1, 6).

    False when no particle within the proposer's x-y ``reach`` of the path (the only ones the
    model can move) lies higher than ``clearance`` below the scoop's lowest point over the
    whole path: a motion in the air, or off the material, moves nothing.
    """
    ids = working_set(store, path, reach)
    if ids.size == 0:
        return False
    lowest = float(tool_particles(scoop.corner_points(), path)[..., 2].min())
    return float(store.positions[ids, 2].max()) > lowest - clearance


class StepCost:
    """Measured model time per sample and step in one process, the estimate the planner sizes its batches with.

    Paths that carry material (dumps) and paths that do not (scoops, pushes) are kept
    apart: a dump's steps move a few held particles and cost about half a scoop's (a 10 s
    plan finished 10-15 dump rollouts against 6-7 scoop rollouts on a 2-core AMD EPYC). One
    estimate for both sized the first scoop batch after a dump too large, and the deadline
    drops a batch's unfinished samples.
    """

    def __init__(self, seconds: float | None = None):
        self._mean: dict[bool, float] = {} if seconds is None else {False: seconds, True: seconds}

    def seconds(self, carrying: bool) -> float | None:
        """The estimate for paths that carry material or not; None before the first measurement."""
        return self._mean.get(bool(carrying))

    def measure(self, carrying: bool, seconds: float, sample_steps: int) -> None:
        """Fold in one batch: ``seconds`` of wall time for ``sample_steps`` model steps (running mean)."""
        if sample_steps > 0:
            per, old = seconds / sample_steps, self._mean.get(bool(carrying))
            self._mean[bool(carrying)] = per if old is None else 0.5 * (old + per)


class ModelDynamics:
    """The L-GBND model as planner dynamics: batched localized rollouts with a deadline.

    A thin layer over ``lgbnd.model.rollout.rollout`` (which carries held material and checks
    the deadline before every step) that renders heightmaps on the target grid. The scoop
    holds material at the end of a path when at least ``hold_threshold`` particles lie
    inside it at the final pose (``lgbnd.model.tool.held_mask``); the rendered terrain leaves them
    out, as the current terrain leaves out what the scoop carries.

    A path whose scoop never comes within the model's graph radius of the material
    (:func:`reaches_material`) and carries nothing is not rolled out: it costs no model
    call, is done whatever the deadline, and its predicted terrain is the current one.
    """

    def __init__(self, model: LGBND, hold_threshold: int = 3):
        self.model = model
        self.scoop = model.scoop
        self.hold_threshold = int(hold_threshold)
        self.contact_clearance = float(model.gnn_config.radius)  # farther than this, a tool particle has no edge
        self.step_cost = StepCost()
        self.shards = 1  # one process rolls out the whole batch

    def predict(self, store, paths, grid, *, carried=None, deadline=None) -> BatchPrediction:
        if not paths:
            raise PlanningError("predict needs at least one tool path")
        paths = [np.asarray(p, np.float64) for p in paths]
        carrying = is_carrying(carried)
        reach = self.model.proposer.reach
        live = np.array([carrying or reaches_material(store, p, self.scoop, reach, self.contact_clearance)
                         for p in paths])
        done = ~live
        sample_steps = 0
        moved_ids = [np.empty(0, np.int64)] * len(paths)
        moved_pos = [np.empty((0, 3))] * len(paths)
        if live.any():
            held = (np.asarray(carried.ids, np.int64), carried.pose) if carrying else None
            rolled = np.flatnonzero(live)
            t0 = time.perf_counter()
            result = rollout(self.model, store, [paths[b] for b in rolled], carried=held, deadline=deadline)
            sample_steps = int((result.active_counts >= 0).sum())
            self.step_cost.measure(carrying, time.perf_counter() - t0, sample_steps)
            for i, b in enumerate(rolled):
                done[b], moved_ids[b], moved_pos[b] = result.done[i], result.ids[i], result.positions[i]
        ny, nx = grid.shape
        maps = np.full((len(paths), ny, nx), np.nan, np.float32)
        holding = np.zeros(len(paths), bool)
        extent = self.scoop.box_half_extent()
        region = store.crop(grid.lo, grid.hi)
        for b in np.flatnonzero(done):
            end = paths[b][-1]
            near = np.union1d(region, store.crop(end[:2] - extent, end[:2] + extent))
            untouched = np.setdiff1d(near, moved_ids[b], assume_unique=True)
            points = np.concatenate([moved_pos[b], store.positions[untouched]])
            in_hand = held_mask(points, end, self.scoop)
            holding[b] = int(in_hand.sum()) >= self.hold_threshold
            # the terrain as current_heightmap sees it: without the load, rendered as the store is
            maps[b] = grid.render(points[~in_hand], radius=store.render_radius)
        return BatchPrediction(maps, holding, done, ~live, sample_steps)

    def close(self) -> None:
        """Nothing to release in one process (:class:`lgbnd.plan.sharded.ShardedDynamics` stops its workers)."""


# -- the sampling space -----------------------------------------------------------------
class ParamSpace:
    """Affine map between normalised u in [0, 1]^D and a family's parameters.

    ``ranges`` ({name: (low, high)}) narrows named parameters inside their valid range, e.g.
    to the motions a model was trained on (``LGBND.trained_motions``).
    """

    def __init__(self, family: str, workspace: Workspace, ranges: dict[str, tuple[float, float]] | None = None):
        if family not in FAMILIES:
            raise PlanningError(f"unknown trajectory family {family!r}; expected one of {sorted(FAMILIES)}")
        specs = FAMILIES[family]
        self.family = family
        self.names = [s.name for s in specs]
        self.low = np.array([s.low for s in specs], np.float64)
        self.high = np.array([s.high for s in specs], np.float64)
        self.low[:2] = workspace.x_min, workspace.y_min
        self.high[:2] = workspace.x_max, workspace.y_max
        for name, (lo, hi) in (ranges or {}).items():
            if name not in self.names[2:]:
                raise PlanningError(f"{family} has no parameter {name!r} to narrow; expected one of {self.names[2:]}")
            i = self.names.index(name)
            lo, hi = max(float(lo), self.low[i]), min(float(hi), self.high[i])
            if not lo <= hi:
                raise PlanningError(f"{family} {name} range ({lo}, {hi}) lies outside [{specs[i].low}, {specs[i].high}]")
            self.low[i], self.high[i] = lo, hi
        self.periodic = np.array([n == "yaw" for n in self.names])
        self.workspace = workspace

    @property
    def dim(self) -> int:
        return len(self.names)

    def clamp(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, np.float64)
        return np.where(self.periodic, np.mod(u, 1.0), np.clip(u, 0.0, 1.0))

    def to_values(self, u: np.ndarray) -> np.ndarray:
        v = self.low + self.clamp(u) * (self.high - self.low)
        return np.clip(v, self.low, self.high)  # guard against rounding past a bound

    def to_params(self, u: np.ndarray) -> TrajectoryParams:
        return TrajectoryParams(self.family, tuple(self.to_values(u)))

    def to_u(self, params: TrajectoryParams, project: bool = False) -> np.ndarray | None:
        """The normalised point of ``params`` (None: another family, or outside this space's ranges;
        with ``project``, values outside the ranges are first clipped onto them)."""
        if params.family != self.family:
            return None
        v = np.asarray(params.values, np.float64)
        if project:
            v = np.where(self.periodic, v, np.clip(v, self.low, self.high))
        span = np.where(self.high > self.low, self.high - self.low, 1.0)
        u = (v - self.low) / span
        if np.any(~self.periodic & ((u < -1e-9) | (u > 1 + 1e-9))):
            return None
        return self.clamp(u)

    def proposals(self, params: Sequence[TrajectoryParams], path_of: Callable[[TrajectoryParams], np.ndarray],
                  admits: Callable[[np.ndarray], bool]) -> tuple[np.ndarray, list[np.ndarray], list[TrajectoryParams]]:
        """The given trajectories of this family whose path ``admits``, as given: (u, paths, params). A
        proposal outside this space's ranges is rolled out as it is (a cheap proposer's guess is judged by
        the model, not moved); its u, clipped onto the ranges, is where it pulls the sampling distribution."""
        rows, paths, kept = [], [], []
        for p in params:
            u = self.to_u(p, project=True)
            if u is not None:
                path = path_of(p)
                if admits(path):
                    rows.append(u)
                    paths.append(path)
                    kept.append(p)
        return np.array(rows).reshape(len(rows), self.dim), paths, kept


@dataclass(frozen=True)
class ExcessPrior:
    """Where the first iteration's scoops dig: drags centred on cells that stand above the target.

    A uniform entry point mostly scoops where the terrain already matches the target (a
    6 cm hole is a tenth of a 34 cm bed), so a small budget rarely finds a scoop that
    helps. For a ``share`` of the uniform samples this draws a cell with probability
    proportional to its excess (terrain minus target, scored cells only), a point inside
    it, and moves the entry point so that the sampled drag's midpoint lands there; the
    other parameters stay uniform, and the rest of the batch stays uniform everywhere.
    """

    centres: np.ndarray  # (K, 2) x-y of the cells above the target
    weights: np.ndarray  # (K,) their excess, normalised to sum 1
    cell: float  # cell size, m
    share: float  # fraction of uniform samples placed this way

    @classmethod
    def of(cls, scorer: Scorer, now: np.ndarray, share: float, floor: float = 1e-3) -> "ExcessPrior | None":
        """The prior for terrain ``now`` (on ``scorer``'s grid); None when no cell stands ``floor`` m above the target."""
        if share <= 0:
            return None
        heights = np.where(np.isfinite(now), now, scorer.empty_height)
        excess = np.where(scorer.cells, heights - scorer.target.data, 0.0)
        excess = np.where(np.isfinite(excess) & (excess > floor), excess, 0.0)
        if not excess.any():
            return None
        xs, ys = scorer.target.cell_centers()
        iy, ix = np.nonzero(excess)
        w = excess[iy, ix].astype(np.float64)
        return cls(np.stack([xs[ix], ys[iy]], 1), w / w.sum(), float(scorer.target.resolution), float(share))

    def place(self, rng: np.random.Generator, u: np.ndarray, space: ParamSpace) -> np.ndarray:
        """``u`` (B, D) of the pds family with a ``share`` of its rows' entry points moved onto the excess."""
        rows = np.flatnonzero(rng.random(len(u)) < self.share)
        if rows.size == 0:
            return u
        u = u.copy()
        mid = self.centres[rng.choice(len(self.weights), rows.size, p=self.weights)]
        mid = mid + rng.uniform(-self.cell / 2, self.cell / 2, mid.shape)
        v = space.to_values(u[rows])
        yaw, drag = v[:, space.names.index("yaw")], v[:, space.names.index("drag_length")]
        entry = mid - 0.5 * drag[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
        span = np.where(space.high[:2] > space.low[:2], space.high[:2] - space.low[:2], 1.0)
        u[rows, :2] = np.clip((entry - space.low[:2]) / span, 0.0, 1.0)
        return u


def draw_samples(
    rng: np.random.Generator,
    space: ParamSpace,
    distribution: tuple[np.ndarray, np.ndarray] | None,
    n: int,
    path_of: Callable[[np.ndarray], np.ndarray],
    admits: Callable[[np.ndarray], bool],
    rounds: int = 20,
    prior: ExcessPrior | None = None,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Up to ``n`` samples u (uniform, or ``N(mean, std)`` clipped) whose tool path ``admits``.

    A ``prior`` (pds only) places part of the uniform samples' scoops on the excess.
    Rejected samples are redrawn, ``n`` at a time, for at most ``rounds`` rounds; the
    batch is smaller when fewer were found, and an error when none was.
    """
    kept_u: list[np.ndarray] = []
    kept_paths: list[np.ndarray] = []
    for _ in range(rounds):
        if distribution is None:
            u = rng.uniform(0.0, 1.0, (n, space.dim))
            if prior is not None and space.family == "pds":
                u = prior.place(rng, u, space)
        else:
            mean, std = distribution
            u = space.clamp(mean + std * rng.standard_normal((n, space.dim)))
        for row in u:
            path = path_of(row)
            if admits(path):
                kept_u.append(row)
                kept_paths.append(path)
                if len(kept_u) == n:
                    return np.array(kept_u), kept_paths
    if not kept_u:
        raise PlanningError(f"no {space.family} trajectory keeps the scoop inside the tool box in {rounds * n} samples; "
                            "widen the workspace's tool_box or move its entry box away from the edges", field="tool_box")
    return np.array(kept_u), kept_paths


def mppi_update(
    u: np.ndarray, costs: np.ndarray, temperature: float | None, periodic: np.ndarray, min_std: float, max_std: float
) -> tuple[np.ndarray, np.ndarray]:
    """New (mean, std) of the sampling distribution from samples u (B, D) and their costs (inf: skipped)."""
    ok = np.isfinite(costs)
    u, costs = u[ok], costs[ok]
    if temperature is None:
        temperature = max(float(np.median(costs) - costs.min()) / 5.0, 1e-12)
    w = np.exp(-(costs - costs.min()) / temperature)
    w /= w.sum()
    mean = w @ u
    if periodic.any():
        ang = 2 * np.pi * u[:, periodic]
        mean[periodic] = np.mod(np.arctan2(w @ np.sin(ang), w @ np.cos(ang)) / (2 * np.pi), 1.0)
    d = u - mean
    d[:, periodic] = (d[:, periodic] + 0.5) % 1.0 - 0.5  # shortest way round
    std = np.sqrt(w @ (d * d))
    return mean, np.clip(std, min_std, max_std)


# -- MPPI -------------------------------------------------------------------------------
PROBE_BATCH = 2  # first batch when the dynamics has no cost estimate yet
# What the CLI, the service and the closed loop use (docs/planning.md, "Budgets"): the
# heuristic's DP candidates, rolled out first, took most of a 10 s budget's 7-9 rollouts and lost to
# uniform samples (hole 8.42 vs 7.11 mm), so none by default; the excess prior doubled the predicted gain
# of a first plan (1.02 vs 0.47 mm).
HEURISTIC_PROPOSALS = 0
EXCESS_SHARE = 0.75
ELITES = 4  # the best trajectories so far, kept in every MPPI update: the distribution cannot drift from them
COLLAPSED = 1.5  # a distribution whose every std is within this factor of min_std has collapsed: restart it
COST_SAFETY = 1.25  # a batch is sized to finish in remaining time / COST_SAFETY
BATCH_SHARE = 0.5  # no batch is sized to take more than this share of the budget
FIT_POOL = 16  # with a budget, each batch is chosen from at least this many draws: a tight one finds paths that fit
# scoops drawn and ranked by the swept-volume screen (lgbnd.plan.screen) per scoop the model judges: the
# model's best 3 of 32 random full-range scoops lay in the screen's best 8 in 16 of 18 cases on bumpy-bed hole and moat
# tasks (bench/bench_screen.py), at 2 ms a path against the model's 0.5 s
SCREEN = 8
SCREEN_SHARE = 0.1  # with a budget, drawing and screening take at most this share of the time left
SCREEN_COST = 0.005  # s to draw and screen one path, until measured (2-3 ms on a loaded 2-core AMD EPYC)


def affordable_batch(steps: Sequence[int], remaining: float, sample_step_seconds: float | None,
                     shards: int = 1, limit: int | None = None, at_least_one: bool = False) -> np.ndarray:
    """Which of the drawn paths (their step counts, in drawn order) to roll out in ``remaining`` seconds: their
    indices, at most ``limit``.

    With no cost estimate yet (``None``) a probe: the first :data:`PROBE_BATCH` (at least one per
    shard). Otherwise each path, in drawn order, that still fits: a batch is predicted to take
    ``sample_step_seconds`` (per sample and step in one process) times its busiest shard's steps,
    about max(total / ``shards``, longest path), times :data:`COST_SAFETY`. A path too long for the
    time left is passed over rather than started, since the deadline would drop it unfinished; so a
    tight budget evaluates the shorter of its draws. When none fits with the margin, the shortest
    alone if it fits without it (the estimate is mostly pessimistic: it often finishes) or if
    ``at_least_one`` (nothing evaluated yet: it may finish, and is measured); else none (an empty array).
    """
    steps = np.asarray(steps, np.float64)
    limit = len(steps) if limit is None else int(limit)
    if sample_step_seconds is None:
        return np.arange(min(len(steps), limit, max(PROBE_BATCH, shards)))
    budget = remaining / (sample_step_seconds * COST_SAFETY)  # in steps of the busiest shard
    kept, total, longest = [], 0.0, 0.0
    for i, s in enumerate(steps):
        if len(kept) == limit:
            break
        if max((total + s) / shards, longest, s) <= budget:
            kept.append(i)
            total, longest = total + s, max(longest, s)
    if not kept and steps.size and (at_least_one or steps.min() * sample_step_seconds <= remaining):
        kept = [int(np.argmin(steps))]
    return np.array(kept, np.int64)


def interleave(n_first: int, n_second: int) -> np.ndarray:
    """Indices into ``first + second`` taking one of each in turn, then what is left of the longer one."""
    a, b = list(range(n_first)), list(range(n_first, n_first + n_second))
    out = [i for pair in zip(a, b) for i in pair]
    k = min(n_first, n_second)
    return np.array(out + a[k:] + b[k:], np.int64)


def check_search(excess_share: float, min_gain: float) -> None:
    """A clear error for an ``excess_share`` outside 0..1 or a negative ``min_gain`` (:func:`plan_mppi`)."""
    if not (math.isfinite(excess_share) and 0.0 <= excess_share <= 1.0):
        raise PlanningError(f"excess_share must be between 0 and 1, got {excess_share}")
    if not (math.isfinite(min_gain) and min_gain >= 0.0):
        raise PlanningError(f"min_gain must be a non-negative number of metres, got {min_gain}")


def plan_mppi(
    dynamics: Dynamics,
    terrain: TerrainStore | Heightmap,
    target: Heightmap,
    *,
    mask: np.ndarray | None = None,
    state: str = "empty",
    budget: float | None = 1.0,
    batch_size: int = 64,
    seed: int | None = None,
    iterations: int | None = None,
    workspace: Workspace | None = None,
    temperature: float | None = None,
    init_std: float = 0.15,
    min_std: float = 0.02,
    max_std: float = 0.5,
    tool_pose: np.ndarray | None = None,
    empty_height: float | None = None,
    depth: float = DEFAULT_DEPTH,
    density: float | None = None,
    proposals: Sequence[TrajectoryParams] = (),
    heuristic_proposals: int = 0,
    param_ranges: dict[str, dict[str, tuple[float, float]]] | None = None,
    excess_share: float = 0.0,
    min_gain: float = 0.0,
    elites: int = ELITES,
    restart_collapsed: bool = True,
    replay: Sequence[dict] | None = None,
    reference: Heightmap | None = None,
    screen: int = SCREEN,
) -> PlanDecision:
    """Plan the next trajectory with MPPI (paper Alg. 2); see the module docstring.

    ``budget`` seconds (None: no limit, then ``iterations`` is required) bounds the
    whole call; ``iterations`` (None: until the budget) fixes the number of sampling
    iterations. With a seed and ``iterations`` the result is deterministic as long as
    the budget does not cut it short (and, for dynamics that estimate their cost, does
    not size the batches). ``tool_pose`` is where the scoop is now; with
    ``state="holding"`` the particles inside it are carried to each dump's start.
    ``depth``/``density`` are used only when ``terrain`` is a Heightmap; ``density``
    defaults to the model's training density (``LGBND.fill_density``). ``proposals``
    (e.g. the last plan of a task) are rolled out in the first batch, taking turns with
    the random samples (a probe batch of 2 holds one of each); ``heuristic_proposals`` adds that many
    of the heuristic's best DP candidates (:func:`lgbnd.plan.heuristic.heuristic_candidates`)
    after them, so the model ranks the heuristic's open-loop guesses next to its own samples.
    ``param_ranges`` ({family: {name: (low, high)}}) narrows the search (:class:`ParamSpace`),
    e.g. to the motions the model was trained on; proposals are clipped into it. ``excess_share``
    of the first iteration's random scoops dig where the terrain stands above the target
    (:class:`ExcessPrior`; 0: all uniform). A scoop is executed only when it is predicted to
    lower the L1 by more than ``min_gain`` (m; :func:`beats_doing_nothing`). In closed loop a
    0.3 mm margin gave fewer scoops that made things worse but a higher final L1 (docs/findings.md).
    Each update weighs the batch together with the ``elites`` best trajectories so far; with
    ``restart_collapsed`` a distribution that has collapsed (every std within :data:`COLLAPSED` of
    ``min_std``) on a batch that found nothing better is widened again around the best so far.
    ``first_improving_s`` in the result says when the first improving trajectory was found.
    ``reference`` is the heightmap a ``TerrainStore`` terrain was filled from, if it was (a Heightmap
    terrain is its own): renderings are scored like it (:class:`Scorer`).
    ``screen`` (scoops and pushes only): each batch is the best of ``screen`` times as many draws by the
    swept-volume estimate (:mod:`lgbnd.plan.screen`), which costs no model call; 1 draws only what is
    judged. Every cost, verdict and predicted terrain is the model's; ``screened`` in the result counts
    the paths the screen ranked.
    ``replay`` (an earlier result's ``schedule``, with its seed) re-runs that search without its clock:
    each iteration draws, rolls out and counts as finished what the logged one did, so a budgeted plan
    is reproduced exactly (with the same dynamics: shards, precision) whatever the time it takes now.
    """
    frame = LocalFrame.of(target) if isinstance(target, Heightmap) else None
    if frame is not None:  # a map frame far from 0: plan next to it, move the plan back
        return frame.decision_out(plan_mppi(
            dynamics, frame.terrain(terrain), frame.heightmap(target), mask=mask, state=state, budget=budget,
            batch_size=batch_size, seed=seed, iterations=iterations, workspace=frame.workspace(workspace),
            temperature=temperature, init_std=init_std, min_std=min_std, max_std=max_std,
            tool_pose=frame.poses(tool_pose), empty_height=empty_height, depth=depth, density=density,
            proposals=[frame.params(p) for p in proposals], heuristic_proposals=heuristic_proposals,
            param_ranges=param_ranges, excess_share=excess_share, min_gain=min_gain, elites=elites,
            restart_collapsed=restart_collapsed, replay=replay, reference=frame.heightmap(reference), screen=screen))
    t0 = time.perf_counter()
    state = check_state(state)
    if budget is None and iterations is None:
        raise PlanningError("give a time budget, an iteration count, or both")
    if budget is not None and not (math.isfinite(budget) and budget >= 0):
        raise PlanningError(f"budget must be a non-negative number of seconds, got {budget}")
    if iterations is not None and int(iterations) < 1:
        raise PlanningError(f"iterations must be >= 1, got {iterations}")
    if int(batch_size) < 1:
        raise PlanningError(f"batch size must be >= 1, got {batch_size}")
    if int(screen) < 1:
        raise PlanningError(f"screen must be >= 1 (draws per judged path; 1: no screen), got {screen}")
    check_search(excess_share, min_gain)
    if temperature is not None and not (math.isfinite(temperature) and temperature > 0):
        raise PlanningError(f"temperature (lambda) must be positive, got {temperature}")
    batch_size = int(batch_size)
    if replay is not None:
        budget, iterations = None, len(replay)  # the logged schedule decides what is evaluated, not the clock
    deadline = None if budget is None else t0 + budget
    model = getattr(dynamics, "model", None)
    if reference is None and isinstance(terrain, Heightmap):
        reference = terrain  # named here too: the heuristic's proposals are scored against it
    store, scorer = planning_terrain(terrain, target, mask, depth=depth,
                                     density=density or getattr(model, "fill_density", None),
                                     history=getattr(model, "history", 3), empty_height=empty_height,
                                     reference=reference)
    grid = scorer.grid
    space = ParamSpace(STATE_FAMILY[state], workspace or Workspace.of(target), (param_ranges or {}).get(STATE_FAMILY[state]))
    carried = carried_particles(store, state, tool_pose, dynamics.scoop)
    now, current_score = scorer.now(store, carried)
    screener = SweptVolumeScreen.of(scorer, now, dynamics.scoop) if space.family == "pds" else None  # replays use it too
    sized = deadline is not None and hasattr(dynamics, "step_cost")  # the dynamics measures its cost
    shards = int(getattr(dynamics, "shards", 1))  # processes a batch is split over

    def path_of(params: TrajectoryParams) -> np.ndarray:
        return tool_path(store, params, scorer.empty_height, carried)

    def path_of_u(u_row: np.ndarray) -> np.ndarray:
        return path_of(space.to_params(u_row))

    def admits(poses: np.ndarray) -> bool:
        return space.workspace.admits(poses, dynamics.scoop)

    if heuristic_proposals > 0:
        from lgbnd.plan.heuristic import heuristic_candidates

        proposals = list(proposals) + heuristic_candidates(
            store, target, mask=mask, state=state, scoop=dynamics.scoop, workspace=space.workspace, tool_pose=tool_pose,
            limit=int(heuristic_proposals), empty_height=scorer.empty_height, reference=reference)
    # proposals wait in this queue until a batch takes them, each batch before its random samples' turn
    pending_u, pending_paths, pending_params = space.proposals(proposals, path_of, admits)
    prior = ExcessPrior.of(scorer, now, excess_share) if space.family == "pds" else None
    if seed is None:
        seed = int(np.random.SeedSequence().entropy % (2**63))
    rng = np.random.default_rng(seed)
    mean = np.full(space.dim, 0.5)
    std = np.full(space.dim, init_std)
    elite_u, elite_cost = np.empty((0, space.dim)), np.empty(0)  # the ELITES best so far (u, ranked cost)
    best: Candidate | None = None  # best evaluated trajectory
    accepted: Candidate | None = None  # best one that beats doing nothing
    first_improving_s: float | None = None
    history: list[float] = []
    batch_sizes: list[int] = []
    schedule: list[dict] = []  # per iteration: paths drawn, which were rolled out, which finished (replay)
    rollouts = iteration = restarts = screened = 0
    screen_cost = SCREEN_COST  # s per path drawn and screened: a guess until measured
    stopped_by, truncated = "iterations", False
    while True:
        if iterations is not None and iteration >= iterations:
            break
        if deadline is not None and time.perf_counter() >= deadline:
            stopped_by = "budget"
            break
        if replay is not None:  # iterations == len(replay)
            step = replay[iteration]
            drawn, pool = int(step["drawn"]), int(step.get("pool") or step["drawn"])  # no pool: logged before the screen
        else:
            pool = max(batch_size, FIT_POOL) if sized else batch_size  # the draws a batch is chosen from
            drawn = pool
            if screener is not None and int(screen) > 1:
                drawn = pool * int(screen)
                if sized:  # the screen spends at most SCREEN_SHARE of the time left
                    affordable = int(SCREEN_SHARE * (deadline - time.perf_counter()) / screen_cost)
                    drawn = max(pool, min(drawn, affordable))
        t_draw = time.perf_counter()
        u, paths = draw_samples(rng, space, None if iteration == 0 else (mean, std), drawn, path_of_u, admits,
                                prior=prior)
        if drawn > pool:  # the screen's best first: batches are taken in drawn order
            order = np.argsort(screener.scores(paths), kind="stable")[:pool]
            screened += len(paths)
            screen_cost = (time.perf_counter() - t_draw) / max(1, len(paths))
            u, paths = u[order], [paths[i] for i in order]
        exact: list[TrajectoryParams | None] = [None] * len(paths)  # a proposal's own parameters (not u's)
        if pending_paths:  # proposals next to random samples: p0, r0, p1, r1, ..., then the rest
            order = interleave(len(pending_paths), len(paths))[:pool]
            pool_u, pool_paths = np.concatenate([pending_u, u]), pending_paths + paths
            pool_exact = list(pending_params) + exact
            u, paths, exact = pool_u[order], [pool_paths[i] for i in order], [pool_exact[i] for i in order]
            taken = order
        else:
            taken = np.arange(len(paths))
        chosen = np.arange(len(paths))
        if replay is not None:
            chosen = np.asarray(step["chosen"], np.int64)
        elif sized:
            steps = [len(p) - 1 for p in paths]
            # a batch that overruns its estimate is lost whole at the deadline, and the estimate can be 2x off
            # (a deep scoop moves more particles per step than a shallow one): no batch is sized to more than
            # half the budget
            for_batch = min(deadline - time.perf_counter(), BATCH_SHARE * budget)
            chosen = affordable_batch(steps, for_batch, dynamics.step_cost.seconds(is_carrying(carried)),
                                      shards, batch_size, at_least_one=best is None)
            if chosen.size == 0:  # what was evaluated is the answer: return now, not at the deadline
                stopped_by = "budget"
                break
        if replay is not None or sized:
            u, paths, exact, taken = u[chosen], [paths[i] for i in chosen], [exact[i] for i in chosen], taken[chosen]
        if pending_paths:  # the proposals this batch takes leave the queue
            left = [k for k in range(len(pending_paths)) if k not in set(taken.tolist())]
            pending_u, pending_paths = pending_u[left], [pending_paths[k] for k in left]
            pending_params = [pending_params[k] for k in left]
        iteration += 1
        batch_sizes.append(len(paths))
        pred = dynamics.predict(store, paths, grid, carried=carried, deadline=deadline)
        if replay is not None:  # what the deadline cut short then stays unfinished
            finished = np.zeros(len(paths), bool)
            finished[np.asarray(step["done"], np.int64)] = True
            pred.done = pred.done & finished
        schedule.append({"drawn": drawn, "pool": pool, "chosen": chosen.tolist(),
                         "done": np.flatnonzero(pred.done).tolist()})
        predicted = scorer.rendered(pred.heightmaps)  # in the frame of the terrain given (Scorer)
        costs = np.full(len(u), np.inf)
        if pred.done.any():
            costs[pred.done] = scorer.l1(predicted[pred.done])
        rollouts += int(pred.done.sum())
        if not pred.done.all():
            truncated, stopped_by = True, "budget"
        finite = np.isfinite(costs)
        history.append(float(costs[finite].min()) if finite.any() else float("nan"))
        if finite.any():
            ok = beats_doing_nothing(space.family, costs, pred.holding, current_score, min_gain)

            def candidate(i: int) -> Candidate:
                return Candidate(exact[i] or space.to_params(u[i]), paths[i], grid.heightmap(predicted[i].copy()),
                                 float(costs[i]), "holding" if pred.holding[i] else "empty")

            i = int(np.argmin(costs))
            improved = best is None or costs[i] < best.score
            if improved:
                best = candidate(i)
            if ok.any():
                j = int(np.flatnonzero(ok)[np.argmin(costs[ok])])
                if accepted is None or costs[j] < accepted.score:
                    accepted = candidate(j)
                    if first_improving_s is None:
                        first_improving_s = time.perf_counter() - t0
            # a dump that keeps its load ranks after every dump that pours
            ranked = costs + (pred.holding & (space.family == "dump")) * (abs(current_score) + 1.0)
            # the update weighs this batch together with the best so far (elitism), so a good early
            # trajectory keeps pulling the distribution when a later batch drifts away from it
            pool_u, pool_cost = np.concatenate([u, elite_u]), np.concatenate([ranked, elite_cost])
            mean, std = mppi_update(pool_u, pool_cost, temperature, space.periodic, min_std, max_std)
            keep = np.argsort(pool_cost, kind="stable")[:max(0, int(elites))]
            keep = keep[np.isfinite(pool_cost[keep])]
            elite_u, elite_cost = pool_u[keep], pool_cost[keep]
            if restart_collapsed and not improved and elite_u.size and np.all(std <= COLLAPSED * min_std):
                # collapsed on a point that no longer improves: search widely again around the best so far
                mean, std = elite_u[0].copy(), np.full(space.dim, init_std)
                restarts += 1
        if truncated:
            break
    # nothing evaluated: what one rollout would have needed, where the dynamics measured its step cost
    per_step = dynamics.step_cost.seconds(is_carrying(carried)) if sized else None
    rollout_s = per_step * min(len(p) - 1 for p in paths) if best is None and iteration and per_step else None
    return decide("mppi", space.family, state, grid, now, current_score, best, accepted, rollouts=rollouts,
                  iterations=iteration, elapsed=time.perf_counter() - t0, history=history, batch_sizes=batch_sizes,
                  stopped_by=stopped_by, truncated_batch=truncated, seed=seed, rollout_s=rollout_s,
                  first_improving_s=first_improving_s, restarts=restarts, schedule=schedule, shards=shards,
                  screened=screened)

