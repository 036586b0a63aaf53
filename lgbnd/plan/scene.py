"""The planning scene and its score, shared by both planners (MPPI and the heuristic).

The scene: the terrain as a :class:`~lgbnd.model.terrain.TerrainStore` (:func:`as_store`), what
the scoop holds (:func:`carried_particles`), the :class:`Workspace` every pose stays in, and
the surface height under an entry / dump point (:func:`entry_surface`).

Score (:class:`Scorer`, :func:`heightmap_l1`): mean absolute height difference, in metres,
between the predicted heightmap and the target over the *scored cells*: cells where the
mask is true (all cells when no mask is given) and the target is known (target NaN =
"don't care"). A predicted NaN cell has no material at all, so it counts as lying at
``empty_height``, the floor of the material: by default the lowest particle of the
terrain store the plan starts from (everything above it was dug away). The same scorer
gives the L1 "now", every prediction's L1 (both planners) and the observed L1 of a task.
:func:`beats_doing_nothing` is the one rule for whether a candidate is worth executing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from lgbnd.model.rollout import held_ids
from lgbnd.model.terrain import FALLBACK_DENSITY, TerrainStore
from lgbnd.model.tool import ScoopGeometry, tool_particles
from lgbnd.model.trajectory import trajectory_poses
from lgbnd_types import MOTIONS, Grid, Heightmap, TrajectoryParams

STATES = ("empty", "holding")
STATE_FAMILY = {"empty": "pds", "holding": "dump"}
DEFAULT_DEPTH = 0.05  # m, fill depth when a Heightmap is turned into a TerrainStore


class PlanningError(ValueError):
    """Raised for invalid planning input; the message names the offending argument, ``field``
    (when set) the request field a service should blame."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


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

    Like is scored with like: a terrain given as a heightmap (``reference``) becomes particles, and
    the particles' own rendering (max z per cell) lies below the heightmap they fill (by about a
    particle radius: 1.2 mm on 2.5 cm cells, 5 mm on 1 cm cells). ``residual`` is that difference per
    cell; :meth:`rendered` adds it to every rendering of the store's particles, so the terrain now
    scores exactly as the heightmap given (an identical target: 0) and a prediction that moves
    nothing changes nothing.
    """

    target: Heightmap
    cells: np.ndarray  # (ny, nx) bool, from scored_cells
    empty_height: float
    residual: np.ndarray | None = None  # (ny, nx): reference - the store's rendering (0 where either is unknown)

    @classmethod
    def of(cls, target: Heightmap, mask: np.ndarray | None, store: TerrainStore,
           empty_height: float | None = None, reference: Heightmap | None = None) -> "Scorer":
        """Scorer for ``target``/``mask``; ``empty_height`` defaults to the lowest particle of ``store``;
        ``reference``: the heightmap ``store`` was filled from, if it was (see the class)."""
        floor = float(store.positions[:, 2].min()) if empty_height is None else float(empty_height)
        residual = None
        if reference is not None:
            given = target.grid.sample(reference).astype(np.float64)
            own = current_heightmap(store, target.grid).astype(np.float64)
            known = np.isfinite(given) & np.isfinite(own)
            residual = np.where(known, given - np.where(known, own, 0.0), 0.0).astype(np.float32)
        return cls(target, scored_cells(target, mask), floor, residual)

    def rendered(self, heightmaps: np.ndarray) -> np.ndarray:
        """Renderings of the store's particles (one (ny, nx) or a batch) in the frame of the heightmap given."""
        return heightmaps if self.residual is None else (heightmaps + self.residual).astype(np.float32)

    @property
    def grid(self) -> Grid:
        return self.target.grid

    def l1(self, heightmaps: np.ndarray) -> np.ndarray:
        """L1 of one (ny, nx) heightmap (a 0-d array) or of a batch (B, ny, nx)."""
        return heightmap_l1(heightmaps, self.target.data, self.cells, self.empty_height)

    def now(self, store: TerrainStore, carried: "Carried | None" = None) -> tuple[np.ndarray, float]:
        """The terrain's heightmap on the target grid (held material left out) and its L1."""
        hm = self.rendered(current_heightmap(store, self.grid, carried))
        return hm, float(self.l1(hm))



# m (0.01 mm): the smallest drop of the L1 that counts as a gain, the resolution every gain is reported in
# (verdicts, eval plan); the heuristic's cuts of a fraction of a millimetre on a few cells "improved" by
# 0.002 mm and printed "improves by 0.00 mm"
GAIN_RESOLUTION = 1e-5


def beats_doing_nothing(family: str, scores: np.ndarray, holding_after: np.ndarray, current_score: float,
                        min_gain: float = 0.0) -> np.ndarray:
    """Which candidates are better than doing nothing (the rule both planners use).

    A scoop (pds) must lower the L1 below ``current_score`` by at least ``GAIN_RESOLUTION``
    and by more than ``min_gain`` (m; a margin for the model's error on small gains): a tie,
    or a gain that reads as 0.00 mm, is none. A dump must empty the scoop without raising the
    L1 (dumping on a spoil area leaves the score as it is, and frees the scoop for the next
    scoop). NaN scores (not evaluated) never qualify.
    """
    scores = np.asarray(scores, np.float64)
    finite = np.isfinite(scores)
    if family == "dump":
        return finite & ~np.asarray(holding_after, bool) & (np.where(finite, scores, np.inf) <= current_score)
    gain = current_score - np.where(finite, scores, np.inf)
    return finite & (gain >= GAIN_RESOLUTION) & (gain > min_gain)



def motion_ranges(motions: str, trained: dict[str, dict[str, tuple[float, float]]] | None
                  ) -> dict[str, dict[str, tuple[float, float]]] | None:
    """``plan_mppi``'s ``param_ranges`` for a ``motions`` choice (``lgbnd_types.MOTIONS``): None for
    all, else ``trained``, the box of motions the model's training episodes span
    (``LGBND.trained_motions``, recorded in its checkpoint); a model that records none (an untrained
    one) has no box to keep to, so it is searched over every motion."""
    if motions not in MOTIONS:
        raise PlanningError(f"motions must be one of {MOTIONS}, got {motions!r}", field="motions")
    return None if motions == "all" else trained


@dataclass(frozen=True)
class Carried:
    """Particles held in the scoop (store ids) and the tool pose they are held at."""

    ids: np.ndarray
    pose: np.ndarray  # (6,)


def is_carrying(carried: Carried | None) -> bool:
    """Whether ``carried`` holds any particle (None: nothing held)."""
    return carried is not None and np.asarray(carried.ids).size > 0



# -- the workspace ----------------------------------------------------------------------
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
                 & (tip_y >= self.y_min - tol) & (tip_y <= self.y_max + tol)).all()):
            return False
        if self.tool_box is None:
            return True
        x0, x1, y0, y1 = self.tool_box
        pts = tool_particles(scoop.corner_points(), np.asarray(poses, np.float64))
        x, y = pts[..., 0], pts[..., 1]
        return bool(((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)).all())


# -- the planning frame ------------------------------------------------------------------
LOCAL_FRAME_BEYOND = 1000.0  # m: a target whose origin lies farther than this from 0 is planned near 0


@dataclass(frozen=True)
class LocalFrame:
    """A shift by whole metres in x and y (so every shift is exact in float64) that puts the target's grid
    next to the origin: a map frame such as UTM places a bed hundreds of km out, where the model's
    float32 tool-frame arithmetic and every sum of coordinates would lose precision. Planners move
    their inputs in, plan, and move the plan back out (:meth:`decision_out`)."""

    dx: float
    dy: float

    @classmethod
    def of(cls, target: Heightmap) -> "LocalFrame | None":
        """The frame to plan ``target`` in, or None when it already lies within LOCAL_FRAME_BEYOND of 0."""
        ox, oy = (float(v) for v in target.origin)
        if max(abs(ox), abs(oy)) <= LOCAL_FRAME_BEYOND:
            return None
        return cls(float(math.floor(ox)), float(math.floor(oy)))

    def heightmap(self, hm: Heightmap | None, sign: float = -1.0) -> Heightmap | None:
        if hm is None:
            return None
        return Heightmap(hm.data, hm.resolution, (hm.origin[0] + sign * self.dx, hm.origin[1] + sign * self.dy),
                         hm.frame_id)

    def terrain(self, terrain: TerrainStore | Heightmap) -> TerrainStore | Heightmap:
        if isinstance(terrain, Heightmap):
            return self.heightmap(terrain)
        if isinstance(terrain, TerrainStore):
            return terrain.translated(-self.dx, -self.dy)
        return terrain  # as_store says what is wrong with it

    def workspace(self, ws: Workspace | None) -> Workspace | None:
        if ws is None:
            return None
        box = None if ws.tool_box is None else (ws.tool_box[0] - self.dx, ws.tool_box[1] - self.dx,
                                                ws.tool_box[2] - self.dy, ws.tool_box[3] - self.dy)
        return Workspace(ws.x_min - self.dx, ws.x_max - self.dx, ws.y_min - self.dy, ws.y_max - self.dy, tool_box=box)

    def poses(self, poses: np.ndarray | None, sign: float = -1.0) -> np.ndarray | None:
        if poses is None:
            return None
        out = np.array(poses, np.float64)
        out[..., 0] += sign * self.dx
        out[..., 1] += sign * self.dy
        return out

    def params(self, params: TrajectoryParams | None, sign: float = -1.0) -> TrajectoryParams | None:
        if params is None:
            return None
        values = params.as_dict()  # x, y lead both families
        values["x"] += sign * self.dx
        values["y"] += sign * self.dy
        return TrajectoryParams.from_dict(params.family, values)

    def decision_out(self, plan):
        """A ``PlanDecision`` made in this frame, moved back to the caller's."""
        c = plan.candidate
        if c is not None:
            c = replace(c, params=self.params(c.params, 1.0), poses=self.poses(c.poses, 1.0),
                        predicted=self.heightmap(c.predicted, 1.0))
        return replace(plan, params=self.params(plan.params, 1.0), poses=self.poses(plan.poses, 1.0),
                       predicted=self.heightmap(plan.predicted, 1.0), candidate=c)


# -- helpers shared by the planners -----------------------------------------------------
def as_store(terrain: TerrainStore | Heightmap, depth: float = DEFAULT_DEPTH, density: float | None = None,
             history: int = 3, seed: int = 0) -> TerrainStore:
    """The terrain as a store; a Heightmap is filled ``depth`` deep at ``density`` (None: 5e5 per m^3)."""
    if isinstance(terrain, TerrainStore):
        return terrain
    if isinstance(terrain, Heightmap):
        return TerrainStore.from_heightmap(terrain, depth, density or FALLBACK_DENSITY, history=history, seed=seed)
    raise PlanningError(f"terrain must be a TerrainStore or a Heightmap, got {type(terrain).__name__}")


def planning_terrain(terrain: TerrainStore | Heightmap, target: Heightmap, mask: np.ndarray | None, *,
                     depth: float, density: float | None, history: int = 3, empty_height: float | None = None,
                     reference: Heightmap | None = None) -> tuple[TerrainStore, Scorer]:
    """The store a plan starts from and its scorer, built the same way by both planners, so the same
    input (terrain, fill, reference) scores the same "now". A Heightmap terrain is filled (:func:`as_store`)
    and is its own ``reference``; ``reference`` is the heightmap a TerrainStore was filled from, if it was."""
    store = as_store(terrain, depth, density, history=history)
    if reference is None and isinstance(terrain, Heightmap):
        reference = terrain
    return store, Scorer.of(target, mask, store, empty_height, reference=reference)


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
    if is_carrying(carried):
        ids = np.setdiff1d(ids, carried.ids, assume_unique=True)
    return grid.render(store.positions[ids], radius=store.render_radius) if ids.size else np.full(grid.shape, np.nan, np.float32)


def entry_surface(store: TerrainStore, x: float, y: float, fallback: float, carried: Carried | None = None) -> float:
    """The surface under an entry / dump point by the one rule (``TerrainStore.surface_height``:
    the highest particle within ``ENTRY_RADIUS``, held material left out), as ``/v1/predict``
    and ``lgbnd predict`` see it; ``fallback`` where no terrain lies that close (a planner's
    sample may aim off the material, where ``/v1/predict`` answers an error). Both planners
    pass the scorer's ``empty_height``: a column with no material is empty down to the floor,
    as the score counts an empty cell."""
    z = store.surface_height(x, y, exclude=None if carried is None else carried.ids)
    return z if math.isfinite(z) else float(fallback)


def tool_path(store: TerrainStore, params: TrajectoryParams, fallback: float, carried: Carried | None = None) -> np.ndarray:
    """(T+1, 6) tool poses of ``params``, entering the surface under its x-y (:func:`entry_surface`)."""
    x, y = params.values[0], params.values[1]
    return trajectory_poses(params, entry_surface(store, x, y, fallback, carried))
