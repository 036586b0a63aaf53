"""Plan outcomes: what a plan predicted against the terrain the client observed after executing it.

``RecentPlans`` keeps, per session, the last plans this API answered with ``improves``: the plan's
target grid, its scored cells with their target and predicted heights, the floor the planner counts
an empty cell at (the lowest particle of the terrain it planned on) and the L1 before. Only the
scored cells are kept (12 bytes each), within ``PLANS_PER_SESSION`` per session and ``MAX_BYTES``
in all, so a report needs no model and no copy of the request.

``measure_outcome`` renders the observed terrain on the plan's target grid by the planner's rule
(``lgbnd.plan.Scorer``: a heightmap is filled into particles as requests are, then max z per cell;
a cell without material counts at the floor) and scores it against the prediction (prediction
error) and the target (observed gain = L1 before - observed L1). It uses numpy and the shared types
only, so an API in front of Redis workers stays torch-free; tests/test_outcomes.py checks it
against the library's ``Scorer``.
"""

from __future__ import annotations

import collections
import hmac
from dataclasses import dataclass

import numpy as np

from lgbnd_client.wire import OutcomeResult, TerrainMsg
from lgbnd_service.config import Settings
from lgbnd_service.engine import RequestError, terrain_cloud
from lgbnd_types import Grid, Heightmap

PLANS_PER_SESSION = 32  # the plans of a session a client can still report on
MAX_BYTES = 256 << 20  # all sessions' kept plans together; beyond it the oldest plans are forgotten
# m: the planner's gain resolution (lgbnd.plan.scene.GAIN_RESOLUTION): an observed L1 that rose by less
# than this is no worse (a re-observed untouched terrain must not count as made worse)
WORSE_BY = 1e-5


@dataclass
class KeptPlan:
    """What an ``improves`` plan predicted, on its scored cells only."""

    plan_id: str
    session_id: str
    owner: str | None  # digest of the API key that planned it (None: auth off)
    model: str
    grid: Grid  # the target grid (with the plan's frame_id)
    cells: np.ndarray  # flat indices (int32) of the scored cells in the grid
    target: np.ndarray  # float32 target heights at the cells
    predicted: np.ndarray  # float32 predicted heights at the cells, empty cells already at the floor
    empty_height: float  # m: where a cell with no material counts as lying
    current_score: float  # the L1 before the plan
    predicted_score: float  # the L1 predicted after it
    # the plan's terrain came as a heightmap, so the planner scored like with like (lgbnd.plan.Scorer's
    # reference): an observed heightmap is then scored as given, not through particles
    heightmap_terrain: bool = False
    reported: bool = False  # an outcome was measured (or is being measured) for it

    @property
    def nbytes(self) -> int:
        return self.cells.nbytes + self.target.nbytes + self.predicted.nbytes


def kept_plan(job) -> KeptPlan | None:
    """The record of a finished plan job (``plans.PlanJobState``) if its answer was ``improves``."""
    res = job.result
    if res is None or res.verdict != "improves" or res.predicted is None or res.score is None:
        return None
    spec = job.spec
    target = spec.target
    cells = np.isfinite(target.data) & (True if spec.mask is None else spec.mask)  # lgbnd.plan.scored_cells
    flat = np.flatnonzero(cells).astype(np.int32)
    floor = float(spec.positions[:, 2].min())  # lgbnd.plan.Scorer.of: the lowest particle planned on
    predicted = res.predicted.to_heightmap("predicted").data.reshape(-1)[flat].astype(np.float64)
    predicted = np.where(np.isnan(predicted), floor, predicted)
    return KeptPlan(
        plan_id=job.id, session_id=job.session_id, owner=job.owner, model=res.model,
        grid=Grid(target.resolution, target.origin, target.shape, spec.frame_id), cells=flat,
        target=target.data.reshape(-1)[flat].astype(np.float32), predicted=predicted.astype(np.float32),
        empty_height=floor, current_score=float(res.current_score), predicted_score=float(res.score),
        heightmap_terrain=getattr(spec, "reference", None) is not None)


class UnknownSession(LookupError):
    pass


class UnknownPlan(LookupError):
    pass


class AlreadyReported(RuntimeError):
    pass


class RecentPlans:
    """The recent ``improves`` plans of every session, bounded; used from the event loop only."""

    def __init__(self, per_session: int = PLANS_PER_SESSION, max_bytes: int = MAX_BYTES):
        self.per_session = int(per_session)
        self.max_bytes = int(max_bytes)
        # session id -> plan id -> plan, oldest first; sessions in order of their latest plan
        self._sessions: collections.OrderedDict[str, collections.OrderedDict[str, KeptPlan]] = collections.OrderedDict()
        self.nbytes = 0

    def __len__(self) -> int:
        return sum(len(p) for p in self._sessions.values())

    def remember(self, plan: KeptPlan) -> None:
        plans = self._sessions.setdefault(plan.session_id, collections.OrderedDict())
        self._sessions.move_to_end(plan.session_id)
        plans[plan.plan_id] = plan
        self.nbytes += plan.nbytes
        while len(plans) > self.per_session:
            self._forget(plan.session_id, next(iter(plans)))
        while self.nbytes > self.max_bytes and len(self._sessions) > 0:  # the least recently planning session first
            oldest = next(iter(self._sessions))
            self._forget(oldest, next(iter(self._sessions[oldest])))

    def _forget(self, session_id: str, plan_id: str) -> None:
        plans = self._sessions[session_id]
        self.nbytes -= plans.pop(plan_id).nbytes
        if not plans:
            del self._sessions[session_id]

    def claim(self, session_id: str, plan_id: str, owner: str | None) -> KeptPlan:
        """The plan to measure, marked reported (so a second report is refused even while this one runs).
        Another key's session or plan is indistinguishable from none."""
        plans = self._sessions.get(session_id)
        mine = plans is not None and any(hmac.compare_digest(p.owner or "", owner or "") for p in plans.values())
        if not mine:
            raise UnknownSession(f"session_id: no plan answered with improves is kept for session {session_id!r} "
                                 f"(the last {self.per_session} of a session are kept, in the API that answered them)")
        plan = plans.get(plan_id)
        if plan is None or not hmac.compare_digest(plan.owner or "", owner or ""):
            raise UnknownPlan(f"plan_id: session {session_id!r} has no plan {plan_id!r} answered with improves "
                              f"(the last {self.per_session} are kept)")
        if plan.reported:
            raise AlreadyReported(f"plan_id: the outcome of plan {plan_id!r} was reported already")
        plan.reported = True
        return plan

    def release(self, plan: KeptPlan) -> None:
        """A report that failed (bad terrain): the plan can be reported again."""
        plan.reported = False


@dataclass
class Measured:
    result: OutcomeResult
    observed: Heightmap  # the observed terrain rendered on the plan's target grid


def measure_outcome(plan: KeptPlan, terrain: TerrainMsg, settings: Settings, fill_density: float) -> Measured:
    """Score the observed ``terrain`` (the request's terrain message) against ``plan``; a ``RequestError``
    naming the field for a terrain in another frame or one that covers none of the scored cells."""
    kind = "heightmap" if terrain.heightmap is not None else "cloud"
    given = terrain.heightmap.frame_id if terrain.heightmap is not None else terrain.cloud.frame_id
    if given != plan.grid.frame_id:
        raise RequestError(f"terrain.{kind}.frame_id", f"is {given!r} but the plan is in {plan.grid.frame_id!r}")
    cloud, _ = terrain_cloud(terrain, settings, fill_density)
    if plan.heightmap_terrain and terrain.heightmap is not None:  # like with like: as the plan's "now" was scored
        rendered = plan.grid.sample(terrain.heightmap.to_heightmap("terrain.heightmap", settings.max_heightmap_cells))
    else:
        from lgbnd.model.terrain import render_radius

        rendered = plan.grid.render(cloud.positions, radius=render_radius(cloud.positions))  # as the planner renders
    at = rendered.reshape(-1)[plan.cells].astype(np.float64)
    if np.isnan(at).all():
        where = "origin" if kind == "heightmap" else "positions"
        raise RequestError(f"terrain.{kind}.{where}", f"covers none of the plan's {plan.cells.size} scored cells "
                           f"(its target grid: x {plan.grid.lo[0]:g}..{plan.grid.hi[0]:g}, "
                           f"y {plan.grid.lo[1]:g}..{plan.grid.hi[1]:g} m)")
    at = np.where(np.isnan(at), plan.empty_height, at)  # no material: dug down to the floor, as the planner counts it
    observed_score = float(np.abs(at - plan.target.astype(np.float64)).mean())
    prediction_error = float(np.abs(at - plan.predicted.astype(np.float64)).mean())
    observed_gain = plan.current_score - observed_score
    result = OutcomeResult(
        plan_id=plan.plan_id, model=plan.model, cells=int(plan.cells.size),
        predicted_gain=plan.current_score - plan.predicted_score, observed_gain=observed_gain,
        prediction_error=prediction_error, made_worse=observed_gain <= -WORSE_BY,
        current_score=plan.current_score, predicted_score=plan.predicted_score, observed_score=observed_score)
    return Measured(result, plan.grid.heightmap(rendered))
