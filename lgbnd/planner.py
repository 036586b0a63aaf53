"""Terrain manipulation planning: MPPI over trajectory-family parameters (paper Sec. III-E, Alg. 2).

The planner searches the 9-D penetrate-drag-scoop family (``pds``) when the scoop is
empty and the 6-D ``dump`` family when it holds material. Each iteration samples a
batch of parameter vectors, turns each into a tool path, predicts the terrain after
every path with a :class:`Dynamics` (one batched call), scores each prediction against
the target heightmap and updates the sampling distribution with MPPI weights. It stops
when the time budget is spent or a fixed number of iterations is done, and returns the
best trajectory seen.

Sampling happens in a normalised space ``u in [0, 1]^D`` that maps linearly onto each
parameter's valid range (x and y onto the workspace box). Iteration 0 samples ``u``
uniformly, taking turns with any ``proposals`` (given trajectories); later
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

Score (:class:`Scorer`, :func:`heightmap_l1`): mean absolute height difference, in metres,
between the predicted heightmap and the target over the *scored cells*: cells where the
mask is true (all cells when no mask is given) and the target is known (target NaN =
"don't care"). A predicted NaN cell has no material at all, so it counts as lying at
``empty_height``, the floor of the material: by default the lowest particle of the
terrain store the plan starts from (everything above it was dug away). The same scorer
gives the L1 "now", every prediction's L1 (both planners) and the observed L1 of a task.

Never worse than doing nothing: doing nothing is always a candidate. A trajectory is
returned only when it beats it (:func:`beats_doing_nothing`: a scoop lowers the L1, a dump
empties the scoop without raising it); otherwise the plan is to do nothing, with the
verdict ``"no_improvement"`` (the best rejected trajectory in ``candidate``) or
``"not_evaluated"`` (no rollout finished within the budget). See :class:`PlanResult`.

Budgets: with a budget and dynamics that measure their own cost
(``ModelDynamics.sample_step_seconds``), every batch is sized to finish in the time
left (:func:`affordable_batch`; the first batch of a fresh dynamics is a probe of
:data:`PROBE_BATCH`). The L-GBND adapter also checks the deadline before every model
step. A sample whose path has not finished when the deadline passes is dropped (its
cost is +inf and it does not count as a rollout), so a plan returns within about one
batched model step of its budget. The result always says how many rollouts, iterations
and which batch sizes it used.

Multi-step tasks (:func:`run_task`) plan, execute through an :class:`Executor` (the
model itself: :class:`ModelExecutor`; the SAPIEN simulator: ``lgbnd.sim.executor``),
observe and replan, recording the L1 to the target after each trajectory;
:func:`receding_horizon` warm-starts each plan from the task's last plan and the
heuristic's candidates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from lgbnd.dynamics import LGBND
from lgbnd.rollout import execute, held_ids, rollout, transport
from lgbnd.terrain import FALLBACK_DENSITY, TerrainStore
from lgbnd.tool import ScoopGeometry, held_mask, tool_particles
from lgbnd.trajectory import trajectory_poses
from lgbnd_types import FAMILIES, Heightmap, TrajectoryParams, particles_to_heightmap

STATES = ("empty", "holding")
STATE_FAMILY = {"empty": "pds", "holding": "dump"}
DEFAULT_DEPTH = 0.05  # m, fill depth when a Heightmap is turned into a TerrainStore


class PlanningError(ValueError):
    """Raised for invalid planning input; the message names the offending argument, ``field``
    (when set) the request field a service should blame."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


# -- grids and scores -------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    """Where predicted heightmaps are rendered: the target's grid."""

    resolution: float
    origin: tuple[float, float]
    shape: tuple[int, int]
    frame_id: str = "world"

    @classmethod
    def of(cls, hm: Heightmap) -> "Grid":
        return cls(hm.resolution, hm.origin, hm.shape, hm.frame_id)

    def heightmap(self, data: np.ndarray) -> Heightmap:
        return Heightmap(data, self.resolution, self.origin, self.frame_id)

    def render(self, points: np.ndarray) -> np.ndarray:
        """Max-z heightmap data (ny, nx) of points; NaN where a cell holds none."""
        return particles_to_heightmap(points, self.resolution, self.origin, self.shape).data

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.origin, np.float64)

    @property
    def hi(self) -> np.ndarray:
        ny, nx = self.shape
        return self.lo + np.array([nx, ny]) * self.resolution


def scored_cells(target: Heightmap, mask: np.ndarray | None = None) -> np.ndarray:
    """Boolean (ny, nx): cells that count in the score (mask true and target known)."""
    cells = np.isfinite(target.data)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != target.shape:
            raise PlanningError(f"mask has shape {mask.shape}, the target {target.shape}")
        cells &= mask.astype(bool)
    if not cells.any():
        raise PlanningError("no scored cells: the mask selects no cell with a known target height")
    return cells


def heightmap_l1(predicted: np.ndarray, target: np.ndarray, cells: np.ndarray, empty_height: float) -> np.ndarray:
    """Mean |predicted - target| (m) over ``cells`` for one (ny, nx) or a batch (B, ny, nx).

    Predicted NaN cells (no material) count as ``empty_height``.
    """
    pred = np.asarray(predicted, np.float64)
    pred = np.where(np.isnan(pred), empty_height, pred)
    diff = np.abs(pred[..., cells] - np.asarray(target, np.float64)[cells])
    return diff.mean(axis=-1)


@dataclass(frozen=True)
class Scorer:
    """The one score of planning: mean |heightmap - target| (m) over the scored cells.

    Used for the L1 "now", for every predicted terrain (both planners) and for the L1
    observed after each executed trajectory (:func:`run_task`), so all three are comparable.
    ``empty_height`` is where a cell with no material counts as lying (see :func:`heightmap_l1`).
    """

    target: Heightmap
    cells: np.ndarray  # (ny, nx) bool, from scored_cells
    empty_height: float

    @classmethod
    def of(cls, target: Heightmap, mask: np.ndarray | None, store: TerrainStore,
           empty_height: float | None = None) -> "Scorer":  # fmt: skip
        """Scorer for ``target``/``mask``; ``empty_height`` defaults to the lowest particle of ``store``."""
        floor = float(store.positions[:, 2].min()) if empty_height is None else float(empty_height)
        return cls(target, scored_cells(target, mask), floor)

    @property
    def grid(self) -> Grid:
        return Grid.of(self.target)

    def l1(self, heightmaps: np.ndarray) -> np.ndarray:
        """L1 of one (ny, nx) heightmap (a 0-d array) or of a batch (B, ny, nx)."""
        return heightmap_l1(heightmaps, self.target.data, self.cells, self.empty_height)

    def now(self, store: TerrainStore, carried: "Carried | None" = None) -> tuple[np.ndarray, float]:
        """The terrain's heightmap on the target grid (held material left out) and its L1."""
        hm = current_heightmap(store, self.grid, carried)
        return hm, float(self.l1(hm))


VERDICTS = ("improves", "no_improvement", "not_evaluated")


def beats_doing_nothing(family: str, scores: np.ndarray, holding_after: np.ndarray, current_score: float) -> np.ndarray:
    """Which candidates are better than doing nothing (the rule both planners use).

    A scoop (pds) must lower the L1 below ``current_score``. A dump must empty the scoop
    without raising the L1 (dumping on a spoil area leaves the score as it is, and frees
    the scoop for the next scoop). NaN scores (not evaluated) never qualify.
    """
    scores = np.asarray(scores, np.float64)
    finite = np.isfinite(scores)
    if family == "dump":
        return finite & ~np.asarray(holding_after, bool) & (np.where(finite, scores, np.inf) <= current_score)
    return finite & (np.where(finite, scores, np.inf) < current_score)


# -- dynamics ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Carried:
    """Particles held in the scoop (store ids) and the tool pose they are held at."""

    ids: np.ndarray
    pose: np.ndarray  # (6,)


@dataclass
class Prediction:
    heightmaps: np.ndarray  # (B, ny, nx) float32 on the requested grid, NaN = no material
    holding: np.ndarray  # (B,) bool: the scoop holds material at the end of the path
    done: np.ndarray  # (B,) bool: finished before the deadline (rows of unfinished samples are meaningless)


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
    ) -> Prediction: ...


class ModelDynamics:
    """The L-GBND model as planner dynamics: batched localized rollouts with a deadline.

    A thin layer over ``lgbnd.rollout.rollout`` (which carries held material and checks
    the deadline before every step) that renders heightmaps on the target grid. The scoop
    holds material at the end of a path when at least ``hold_threshold`` particles lie
    inside it at the final pose (``lgbnd.tool.held_mask``); the rendered terrain leaves them
    out, as the current terrain leaves out what the scoop carries.
    """

    def __init__(self, model: LGBND, hold_threshold: int = 3):
        self.model = model
        self.scoop = model.scoop
        self.hold_threshold = int(hold_threshold)
        self.sample_step_seconds: float | None = None  # measured model time per sample and step (running mean)

    def predict(self, store, paths, grid, *, carried=None, deadline=None) -> Prediction:
        if not paths:
            raise PlanningError("predict needs at least one tool path")
        held = None if carried is None else (np.asarray(carried.ids, np.int64), carried.pose)
        t0 = time.perf_counter()
        result = rollout(self.model, store, list(paths), carried=held, deadline=deadline)
        self._measure(time.perf_counter() - t0, int((result.active_counts >= 0).sum()))
        ny, nx = grid.shape
        maps = np.full((len(paths), ny, nx), np.nan, np.float32)
        holding = np.zeros(len(paths), bool)
        reach = self.scoop.box_half_extent()
        region = store.crop(grid.lo, grid.hi)
        for b in np.flatnonzero(result.done):
            end = np.asarray(paths[b], np.float64)[-1]
            near = np.union1d(region, store.crop(end[:2] - reach, end[:2] + reach))
            untouched = np.setdiff1d(near, result.ids[b], assume_unique=True)
            points = np.concatenate([result.positions[b], store.positions[untouched]])
            in_hand = held_mask(points, end, self.scoop)
            holding[b] = int(in_hand.sum()) >= self.hold_threshold
            maps[b] = grid.render(points[~in_hand])  # the terrain, as current_heightmap sees it: without the load
        return Prediction(maps, holding, result.done)

    def _measure(self, seconds: float, sample_steps: int) -> None:
        """Update the cost estimate the planner sizes its batches with."""
        if sample_steps > 0:
            per = seconds / sample_steps
            old = self.sample_step_seconds
            self.sample_step_seconds = per if old is None else 0.5 * (old + per)


# -- the sampling space -----------------------------------------------------------------
def _check_box(name: str, vals: tuple[float, float, float, float]) -> None:
    if not all(math.isfinite(v) for v in vals) or vals[0] > vals[1] or vals[2] > vals[3]:
        raise PlanningError(f"{name} must be finite with x_min <= x_max and y_min <= y_max, got {vals}")


@dataclass(frozen=True)
class Workspace:
    """x-y box the scoop tip stays in during the whole motion (entry, drag, dump), metres.

    Entry and dump points are sampled in it, and a trajectory is admitted only when the
    tip lies in it at every pose. ``tool_box`` (x_min, x_max, y_min, y_max), when given,
    is where every point of the scoop must stay at every pose (e.g. inside the walls of
    a bed). Both planners reject trajectories that leave either box before any rollout.
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    tool_box: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        _check_box("workspace", (self.x_min, self.x_max, self.y_min, self.y_max))
        if self.tool_box is not None:
            _check_box("tool_box", tuple(self.tool_box))

    @classmethod
    def of(cls, hm: Heightmap) -> "Workspace":
        return cls(*hm.extent)

    def admits(self, poses: np.ndarray, scoop: ScoopGeometry, tol: float = 1e-9) -> bool:
        """The tip stays in the workspace and the whole scoop in ``tool_box`` (if any) at every pose."""
        poses = np.asarray(poses, np.float64)
        tip_x, tip_y = poses[:, 0], poses[:, 1]
        if not (((tip_x >= self.x_min - tol) & (tip_x <= self.x_max + tol)
                 & (tip_y >= self.y_min - tol) & (tip_y <= self.y_max + tol)).all()):  # fmt: skip
            return False
        if self.tool_box is None:
            return True
        x0, x1, y0, y1 = self.tool_box
        pts = tool_particles(scoop.corner_points(), np.asarray(poses, np.float64))
        x, y = pts[..., 0], pts[..., 1]
        return bool(((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)).all())


class ParamSpace:
    """Affine map between normalised u in [0, 1]^D and a family's parameters."""

    def __init__(self, family: str, workspace: Workspace):
        if family not in FAMILIES:
            raise PlanningError(f"unknown trajectory family {family!r}; expected one of {sorted(FAMILIES)}")
        specs = FAMILIES[family]
        self.family = family
        self.names = [s.name for s in specs]
        self.low = np.array([s.low for s in specs], np.float64)
        self.high = np.array([s.high for s in specs], np.float64)
        self.low[:2] = workspace.x_min, workspace.y_min
        self.high[:2] = workspace.x_max, workspace.y_max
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

    def to_u(self, params: TrajectoryParams) -> np.ndarray | None:
        """The normalised point of ``params`` (None: another family, or outside this space's ranges)."""
        if params.family != self.family:
            return None
        v = np.asarray(params.values, np.float64)
        span = np.where(self.high > self.low, self.high - self.low, 1.0)
        u = (v - self.low) / span
        if np.any(~self.periodic & ((u < -1e-9) | (u > 1 + 1e-9))):
            return None
        return self.clamp(u)

    def proposals(self, params: Sequence[TrajectoryParams], path_of: Callable[[np.ndarray], np.ndarray],
                  admits: Callable[[np.ndarray], bool]) -> tuple[np.ndarray, list[np.ndarray]]:  # fmt: skip
        """The given trajectories that lie in this space and whose path ``admits``: (u, paths)."""
        rows, paths = [], []
        for p in params:
            u = self.to_u(p)
            if u is not None:
                path = path_of(u)
                if admits(path):
                    rows.append(u)
                    paths.append(path)
        return np.array(rows).reshape(len(rows), self.dim), paths


def draw_samples(
    rng: np.random.Generator,
    space: ParamSpace,
    distribution: tuple[np.ndarray, np.ndarray] | None,
    n: int,
    path_of: Callable[[np.ndarray], np.ndarray],
    admits: Callable[[np.ndarray], bool],
    rounds: int = 20,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Up to ``n`` samples u (uniform, or ``N(mean, std)`` clipped) whose tool path ``admits``.

    Rejected samples are redrawn, ``n`` at a time, for at most ``rounds`` rounds; the
    batch is smaller when fewer were found, and an error when none was.
    """
    kept_u: list[np.ndarray] = []
    kept_paths: list[np.ndarray] = []
    for _ in range(rounds):
        if distribution is None:
            u = rng.uniform(0.0, 1.0, (n, space.dim))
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
                            "widen the workspace's tool_box or move its entry box away from the edges", field="tool_box")  # fmt: skip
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


# -- results ----------------------------------------------------------------------------
@dataclass
class Candidate:
    """One evaluated trajectory: what it is, what it is predicted to do, and its score."""

    params: TrajectoryParams
    poses: np.ndarray  # (T+1, 6) tool poses, one per 0.1 s step
    predicted: Heightmap | None  # predicted terrain after it, on the target's grid (None: not evaluated)
    score: float  # predicted L1 to the target (m); NaN if not evaluated
    state_after: str  # predicted scoop state after it


@dataclass
class PlanResult:
    """What to do next, and why: never worse than doing nothing.

    ``verdict`` is ``"improves"`` when a trajectory is predicted to beat doing nothing
    (:func:`beats_doing_nothing`); then ``params``/``poses`` are that trajectory and
    ``predicted``/``score`` what it is predicted to leave. Otherwise the plan is to do
    nothing: ``params`` is None, ``poses`` is empty (0, 6), ``predicted`` is the terrain
    now and ``score == current_score``; the verdict says why (``"no_improvement"``:
    candidates were evaluated and none beat doing nothing, the best of them is in
    ``candidate``; ``"not_evaluated"``: no candidate was scored within the budget).
    """

    planner: str  # "mppi" | "heuristic"
    family: str  # "pds" | "dump": the family that was searched
    verdict: str  # one of VERDICTS
    params: TrajectoryParams | None  # the trajectory to execute; None = do nothing
    poses: np.ndarray  # (T+1, 6) tool poses, one per 0.1 s step; (0, 6) = do nothing
    predicted: Heightmap  # predicted terrain after executing the plan, on the target's grid
    score: float  # predicted L1 to the target after the plan (m); <= current_score
    current_score: float  # L1 of the terrain before the trajectory (m)
    rollouts: int  # trajectories evaluated with the model (predictions that finished)
    iterations: int  # sampling iterations started
    elapsed: float  # seconds
    history: list[float] = field(default_factory=list)  # best score found in each iteration (NaN: none finished)
    batch_sizes: list[int] = field(default_factory=list)  # trajectories rolled out in each iteration
    stopped_by: str = "iterations"  # "budget" | "iterations"
    truncated_batch: bool = False  # the last batch was cut mid-rollout by the deadline
    state_after: str = "empty"  # predicted scoop state after the plan
    candidate: Candidate | None = None  # the best evaluated trajectory when it was rejected (verdict no_improvement)
    seed: int | None = None

    @property
    def budget_exhausted(self) -> bool:
        """The time budget ended the search (before a requested iteration count was reached)."""
        return self.stopped_by == "budget"

    @property
    def evaluated(self) -> bool:
        """At least one candidate was scored (for MPPI: at least one rollout finished)."""
        return self.verdict != "not_evaluated"

    @property
    def improves(self) -> bool:
        """The plan is a trajectory predicted to beat doing nothing."""
        return self.verdict == "improves"

    @property
    def gain(self) -> float:
        """Predicted drop of the L1 to the target (m), >= 0 (0 when doing nothing)."""
        return float(self.current_score - self.score)


def decide(planner: str, family: str, state: str, grid: Grid, now: np.ndarray, current_score: float,
           best: Candidate | None, accepted: Candidate | None, **stats) -> PlanResult:  # fmt: skip
    """The plan from a search: ``accepted`` (the best candidate that beats doing nothing), else do nothing.

    ``best`` is the best evaluated candidate, accepted or not; ``stats`` are the remaining
    :class:`PlanResult` fields (rollouts, iterations, elapsed, history, ...).
    """
    if accepted is not None:
        return PlanResult(planner, family, "improves", accepted.params, accepted.poses, accepted.predicted,
                          accepted.score, current_score, state_after=accepted.state_after, **stats)  # fmt: skip
    verdict = "no_improvement" if best is not None else "not_evaluated"
    return PlanResult(planner, family, verdict, None, np.empty((0, 6)), grid.heightmap(np.asarray(now, np.float32)),
                      current_score, current_score, state_after=state, candidate=best, **stats)  # fmt: skip

# -- helpers shared by the planners -----------------------------------------------------
def as_store(terrain: TerrainStore | Heightmap, depth: float = DEFAULT_DEPTH, density: float | None = None,
             history: int = 3, seed: int = 0) -> TerrainStore:  # fmt: skip
    """The terrain as a store; a Heightmap is filled ``depth`` deep at ``density`` (None: 5e5 per m^3)."""
    if isinstance(terrain, TerrainStore):
        return terrain
    if isinstance(terrain, Heightmap):
        return TerrainStore.from_heightmap(terrain, depth, density or FALLBACK_DENSITY, history=history, seed=seed)
    raise PlanningError(f"terrain must be a TerrainStore or a Heightmap, got {type(terrain).__name__}")


def check_state(state: str) -> str:
    if state not in STATES:
        raise PlanningError(f"scoop state must be one of {STATES}, got {state!r}")
    return state


def carried_particles(store: TerrainStore, state: str, tool_pose, scoop: ScoopGeometry) -> Carried | None:
    """What the scoop holds now: the particles inside it at ``tool_pose`` (holding state only)."""
    if state != "holding" or tool_pose is None:
        return None
    pose = np.asarray(tool_pose, np.float64)
    if pose.shape != (6,) or not np.isfinite(pose).all():
        raise PlanningError(f"tool_pose must be 6 finite numbers (x, y, z, yaw, pitch, roll), got {tool_pose}")
    return Carried(held_ids(store, pose, scoop), pose)


def current_heightmap(store: TerrainStore, grid: Grid, carried: Carried | None = None) -> np.ndarray:
    """The store's heightmap on ``grid``, ignoring particles held in the scoop."""
    ids = store.crop(grid.lo, grid.hi)
    if carried is not None and carried.ids.size:
        ids = np.setdiff1d(ids, carried.ids, assume_unique=True)
    return grid.render(store.positions[ids]) if ids.size else np.full(grid.shape, np.nan, np.float32)


def entry_surface(store: TerrainStore, x: float, y: float, fallback: float, carried: Carried | None = None,
                  radius: float = 0.03) -> float:  # fmt: skip
    """Terrain height under an entry / dump point (held particles excluded); ``fallback`` where none."""
    ids = store.crop(np.array([x - radius, y - radius]), np.array([x + radius, y + radius]))
    if carried is not None and carried.ids.size:
        ids = np.setdiff1d(ids, carried.ids, assume_unique=True)
    if ids.size:
        p = store.positions[ids]
        near = np.hypot(p[:, 0] - x, p[:, 1] - y) <= radius
        if near.any():
            return float(p[near, 2].max())
    return float(fallback)


# -- MPPI -------------------------------------------------------------------------------
PROBE_BATCH = 2  # first batch when the dynamics has no cost estimate yet
COST_SAFETY = 1.25  # a batch is sized to finish in remaining time / COST_SAFETY


def affordable_batch(steps: Sequence[int], remaining: float, sample_step_seconds: float | None) -> int:
    """How many of the drawn paths (their step counts, in order) to roll out in ``remaining`` seconds.

    With no cost estimate yet (``None``) a probe of :data:`PROBE_BATCH`; otherwise the longest
    prefix whose predicted cost (``sample_step_seconds`` per sample and step) fits, at least one.
    """
    if sample_step_seconds is None:
        return min(len(steps), PROBE_BATCH)
    cost = np.cumsum(np.asarray(steps, np.float64)) * sample_step_seconds * COST_SAFETY
    return max(1, int((cost <= remaining).sum()))


def interleave(n_first: int, n_second: int) -> np.ndarray:
    """Indices into ``first + second`` taking one of each in turn, then what is left of the longer one."""
    a, b = list(range(n_first)), list(range(n_first, n_first + n_second))
    out = [i for pair in zip(a, b) for i in pair]
    k = min(n_first, n_second)
    return np.array(out + a[k:] + b[k:], np.int64)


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
) -> PlanResult:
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
    of the heuristic's best DP candidates (:func:`lgbnd.heuristic.heuristic_candidates`)
    after them, so the model ranks the heuristic's open-loop guesses next to its own samples.
    """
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
    if temperature is not None and not (math.isfinite(temperature) and temperature > 0):
        raise PlanningError(f"temperature (lambda) must be positive, got {temperature}")
    batch_size = int(batch_size)
    deadline = None if budget is None else t0 + budget
    model = getattr(dynamics, "model", None)
    store = as_store(terrain, depth, density or getattr(model, "fill_density", None), history=getattr(model, "history", 3))
    scorer = Scorer.of(target, mask, store, empty_height)
    grid = scorer.grid
    space = ParamSpace(STATE_FAMILY[state], workspace or Workspace.of(target))
    carried = carried_particles(store, state, tool_pose, dynamics.scoop)
    now, current_score = scorer.now(store, carried)
    fallback_z = float(np.nanmedian(now)) if np.isfinite(now).any() else scorer.empty_height
    sized = deadline is not None and hasattr(dynamics, "sample_step_seconds")  # the dynamics measures its cost

    def path_of(u_row: np.ndarray) -> np.ndarray:
        params = space.to_params(u_row)
        return trajectory_poses(params, entry_surface(store, params.values[0], params.values[1], fallback_z, carried))

    def admits(poses: np.ndarray) -> bool:
        return space.workspace.admits(poses, dynamics.scoop)

    if heuristic_proposals > 0:
        from lgbnd.heuristic import heuristic_candidates

        proposals = list(proposals) + heuristic_candidates(
            store, target, mask=mask, state=state, scoop=dynamics.scoop, workspace=space.workspace, tool_pose=tool_pose,
            limit=int(heuristic_proposals), empty_height=scorer.empty_height)  # fmt: skip
    proposed_u, proposed_paths = space.proposals(proposals, path_of, admits)
    if seed is None:
        seed = int(np.random.SeedSequence().entropy % (2**63))
    rng = np.random.default_rng(seed)
    mean = np.full(space.dim, 0.5)
    std = np.full(space.dim, init_std)
    best: Candidate | None = None  # best evaluated trajectory
    accepted: Candidate | None = None  # best one that beats doing nothing
    history: list[float] = []
    batch_sizes: list[int] = []
    rollouts = iteration = 0
    stopped_by, truncated = "iterations", False
    while True:
        if iterations is not None and iteration >= iterations:
            break
        if deadline is not None and time.perf_counter() >= deadline:
            stopped_by = "budget"
            break
        u, paths = draw_samples(rng, space, None if iteration == 0 else (mean, std), batch_size, path_of, admits)
        if iteration == 0 and proposed_paths:  # proposals next to random samples: p0, r0, p1, r1, ..., then the rest
            order = interleave(len(proposed_paths), len(paths))[:batch_size]
            pool_u, pool_paths = np.concatenate([proposed_u, u]), proposed_paths + paths
            u, paths = pool_u[order], [pool_paths[i] for i in order]
        if sized:
            n = affordable_batch([len(p) - 1 for p in paths], deadline - time.perf_counter(), dynamics.sample_step_seconds)
            u, paths = u[:n], paths[:n]
        iteration += 1
        batch_sizes.append(len(paths))
        pred = dynamics.predict(store, paths, grid, carried=carried, deadline=deadline)
        costs = np.full(len(u), np.inf)
        if pred.done.any():
            costs[pred.done] = scorer.l1(pred.heightmaps[pred.done])
        rollouts += int(pred.done.sum())
        if not pred.done.all():
            truncated, stopped_by = True, "budget"
        finite = np.isfinite(costs)
        history.append(float(costs[finite].min()) if finite.any() else float("nan"))
        if finite.any():
            ok = beats_doing_nothing(space.family, costs, pred.holding, current_score)

            def candidate(i: int) -> Candidate:
                return Candidate(space.to_params(u[i]), paths[i], grid.heightmap(pred.heightmaps[i].copy()),
                                 float(costs[i]), "holding" if pred.holding[i] else "empty")  # fmt: skip

            i = int(np.argmin(costs))
            if best is None or costs[i] < best.score:
                best = candidate(i)
            if ok.any():
                j = int(np.flatnonzero(ok)[np.argmin(costs[ok])])
                if accepted is None or costs[j] < accepted.score:
                    accepted = candidate(j)
            # a dump that keeps its load ranks after every dump that pours
            ranked = costs + (pred.holding & (space.family == "dump")) * (abs(current_score) + 1.0)
            mean, std = mppi_update(u, ranked, temperature, space.periodic, min_std, max_std)
        if truncated:
            break
    return decide("mppi", space.family, state, grid, now, current_score, best, accepted, rollouts=rollouts,
                  iterations=iteration, elapsed=time.perf_counter() - t0, history=history, batch_sizes=batch_sizes,
                  stopped_by=stopped_by, truncated_batch=truncated, seed=seed)  # fmt: skip

# -- execution and multi-step tasks -----------------------------------------------------
@dataclass
class Observation:
    """What an executor reports after a motion: the terrain, the scoop state, the tool pose."""

    terrain: TerrainStore | Heightmap
    holding: bool
    tool_pose: np.ndarray | None = None


class Executor(Protocol):
    """Runs a planned tool path on the world (model, simulator or robot) and observes the result.

    ``execute`` must carry what the scoop holds from the current tool pose to the
    path's first pose before running it (the transit between motions).
    """

    def observe(self) -> Observation: ...

    def execute(self, poses: np.ndarray, family: str) -> Observation: ...


class ModelExecutor:
    """Executes paths with the L-GBND model itself, in place on ``store`` (open-loop "world")."""

    def __init__(self, model: LGBND, store: TerrainStore, tool_pose: np.ndarray | None = None,
                 holding: bool = False, hold_threshold: int = 3):  # fmt: skip
        self.model = model
        self.store = store
        self.tool_pose = None if tool_pose is None else np.asarray(tool_pose, np.float64)
        self.holding = bool(holding)
        self.hold_threshold = int(hold_threshold)

    def observe(self) -> Observation:
        return Observation(self.store, self.holding, self.tool_pose)

    def execute(self, poses: np.ndarray, family: str) -> Observation:
        poses = np.asarray(poses, np.float64)
        if self.tool_pose is not None:
            transport(self.store, self.tool_pose, poses[0], self.model.scoop)
        execute(self.model, self.store, poses)
        self.tool_pose = poses[-1].copy()
        self.holding = held_ids(self.store, self.tool_pose, self.model.scoop).size >= self.hold_threshold
        return self.observe()


Planner = Callable[[TerrainStore, str, "np.ndarray | None"], PlanResult]


@dataclass
class TaskResult:
    plans: list[PlanResult]
    l1: list[float]  # observed L1 to the target: before the first trajectory, then after each
    states: list[str]  # scoop state before the first trajectory, then after each
    final: Observation


def run_task(
    executor: Executor,
    target: Heightmap,
    planner: Planner,
    *,
    mask: np.ndarray | None = None,
    max_trajectories: int = 10,
    stop_l1: float | None = None,
    scoop: ScoopGeometry | None = None,
    empty_height: float | None = None,
    depth: float = DEFAULT_DEPTH,
    density: float | None = None,
) -> TaskResult:
    """Plan, execute, observe, replan until ``max_trajectories`` plans or the L1 drops to ``stop_l1``.

    ``planner(store, state, tool_pose)`` returns the next plan, e.g.
    ``lambda s, st, pose: plan_mppi(dyn, s, target, state=st, tool_pose=pose, budget=1)``
    or a :func:`receding_horizon` planner. A plan that does nothing (its verdict is not
    ``"improves"``) is recorded and not executed: the observed L1 stays as it was. The
    observed L1 is the planners' score (:class:`Scorer`); it ignores particles held in the
    scoop, and its ``empty_height`` defaults to the floor of the terrain observed first and
    stays fixed over the task.
    """
    scoop = scoop or ScoopGeometry()
    obs = executor.observe()
    scorer = Scorer.of(target, mask, as_store(obs.terrain, depth, density), empty_height)

    def measure(o: Observation) -> tuple[TerrainStore, str, float]:
        store = as_store(o.terrain, depth, density)
        st = "holding" if o.holding else "empty"
        return store, st, scorer.now(store, carried_particles(store, st, o.tool_pose, scoop))[1]

    store, st, l1 = measure(obs)
    plans, l1s, states = [], [l1], [st]
    for _ in range(int(max_trajectories)):
        if stop_l1 is not None and l1 <= stop_l1:
            break
        plan = planner(store, st, obs.tool_pose)
        if plan.params is not None:
            obs = executor.execute(plan.poses, plan.family)
            store, st, l1 = measure(obs)
        plans.append(plan)
        l1s.append(l1)
        states.append(st)
    return TaskResult(plans, l1s, states, obs)


def receding_horizon(dynamics: Dynamics, target: Heightmap, *, mask: np.ndarray | None = None,
                     workspaces: dict[str, Workspace] | None = None, heuristic_proposals: int = 8,
                     seed: int = 0, **mppi_options) -> Planner:  # fmt: skip
    """An MPPI planner for :func:`run_task` that warm-starts each plan.

    Every plan's first batch holds, before the random samples: the last plan of the same
    family in this task (receding horizon: the next scoop is often next to the last one)
    and the ``heuristic_proposals`` best candidates of the heuristic's DP
    (:func:`lgbnd.heuristic.heuristic_candidates`), so the model ranks the heuristic's
    open-loop volume guesses next to MPPI's own samples. ``workspaces`` maps a scoop state
    to its :class:`Workspace`; ``mppi_options`` go to :func:`plan_mppi` (budget, batch_size, ...).
    """
    last: dict[str, TrajectoryParams] = {}
    count = iter(range(1 << 30))

    def plan(store: TerrainStore, state: str, tool_pose) -> PlanResult:
        ws = (workspaces or {}).get(state) or Workspace.of(target)
        family = STATE_FAMILY[check_state(state)]
        result = plan_mppi(dynamics, store, target, mask=mask, state=state, tool_pose=tool_pose, workspace=ws,
                           proposals=[last[family]] if family in last else [], heuristic_proposals=heuristic_proposals,
                           seed=seed * 1000 + next(count), **mppi_options)  # fmt: skip
        if result.params is not None:
            last[family] = result.params
        return result

    return plan


def verdict_line(verdict: str, current_score: float, score: float, seconds: float,
                 candidate_score: float | None = None) -> str:  # fmt: skip
    """One sentence a person can act on: what a plan is predicted to do, or why it does nothing (scores in m)."""
    now = current_score * 1e3
    if verdict == "improves":
        return (f"verdict: improves by {(current_score - score) * 1e3:.2f} mm (predicted L1 to target "
                f"{score * 1e3:.2f} mm, now {now:.2f} mm)")  # fmt: skip
    if verdict == "no_improvement":
        best = "" if candidate_score is None else f"; best candidate predicted {candidate_score * 1e3:.2f} mm"
        return f"verdict: no improving plan found in {seconds:.1f} s: do nothing (L1 now {now:.2f} mm{best})"
    return (f"verdict: not evaluated: no rollout finished within {seconds:.1f} s: do nothing (L1 now {now:.2f} mm); "
            "give a larger budget")  # fmt: skip


def describe(plan: PlanResult) -> list[str]:
    """Human-readable lines: the verdict, the trajectory with units (if any), rollouts, time."""
    lines = [verdict_line(plan.verdict, plan.current_score, plan.score, plan.elapsed,
                          None if plan.candidate is None else plan.candidate.score)]  # fmt: skip
    shown = plan.params if plan.params is not None else (plan.candidate.params if plan.candidate else None)
    if shown is not None:
        specs = {s.name: s for s in FAMILIES[shown.family]}
        poses = plan.poses if plan.params is not None else plan.candidate.poses
        role = "trajectory" if plan.params is not None else "rejected candidate (not to execute)"
        lines.append(f"planner: {plan.planner}   {role}: {shown.family} ({len(poses) - 1} steps, "
                     f"{(len(poses) - 1) * 0.1:.1f} s of motion)")  # fmt: skip
        for name, value in shown.as_dict().items():
            lines.append(f"  {name:<12} {value:>9.4f} {specs[name].unit:<4} {specs[name].doc}")
    else:
        lines.append(f"planner: {plan.planner}   trajectory: none ({plan.family} searched)")
    sizes = ", ".join(str(b) for b in plan.batch_sizes) if plan.batch_sizes else "-"
    lines.append(f"rollouts: {plan.rollouts} in {plan.iterations} iteration(s) (batches {sizes}), {plan.elapsed:.2f} s "
                 f"(stopped by {plan.stopped_by}{', last batch cut short' if plan.truncated_batch else ''})")  # fmt: skip
    lines.append(f"scoop after: {plan.state_after}")
    return lines


__all__ = [
    "VERDICTS",
    "Candidate",
    "Carried",
    "Dynamics",
    "Executor",
    "Grid",
    "ModelDynamics",
    "ModelExecutor",
    "Observation",
    "ParamSpace",
    "PlanResult",
    "PlanningError",
    "Scorer",
    "TaskResult",
    "Workspace",
    "affordable_batch",
    "beats_doing_nothing",
    "current_heightmap",
    "decide",
    "describe",
    "draw_samples",
    "heightmap_l1",
    "mppi_update",
    "plan_mppi",
    "receding_horizon",
    "run_task",
    "scored_cells",
    "verdict_line",
]
