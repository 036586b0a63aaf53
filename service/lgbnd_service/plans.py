"""Plan jobs: validated plan requests run by ``lgbnd.planner.plan_mppi`` in a plan worker thread.

Each plan's first batch starts with the heuristic's best candidates (``HEURISTIC_PROPOSALS``),
ranked by the model next to MPPI's samples; batches are sized to the budget left.

Progress (iterations, rollouts, best score so far) is observed by wrapping the planner's
dynamics; a cancelled job stops at its next batched prediction.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import hmac
import math
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from lgbnd_client.wire import (
    CandidateMsg,
    HeightmapMsg,
    PlanJob,
    PlanProgress,
    PlanRequest,
    PlanResult,
    TrajectoryMsg,
    WireError,
    poses_to_msgs,
)
from lgbnd_service.batching import QueueFull
from lgbnd_service.config import Settings
from lgbnd_service.engine import RequestError, terrain_cloud
from lgbnd_types import Heightmap, boxes_overlap


HEURISTIC_PROPOSALS = 8  # the heuristic's best candidates, rolled out first in every plan


class PlanCancelled(RuntimeError):
    pass


@dataclass
class PlanSpec:
    model: str
    positions: np.ndarray
    frame_id: str
    target: Heightmap
    mask: np.ndarray | None
    state: str
    tool_pose: np.ndarray | None
    budget: float
    batch_size: int
    iterations: int | None
    seed: int
    workspace: tuple[float, float, float, float] | None
    tool_box: tuple[float, float, float, float] | None
    encoding: str


def prepare_plan(req: PlanRequest, model_name: str, model, settings: Settings) -> PlanSpec:
    cloud, _ = terrain_cloud(req.terrain, settings, model.fill_density)
    try:
        target = req.target.to_heightmap("target", settings.max_heightmap_cells)
        mask = None
        if req.mask is not None:
            mask = req.mask.to_numpy("mask", settings.max_heightmap_cells)
            if mask.shape != target.shape:
                raise RequestError("mask", f"has shape {list(mask.shape)}, the target {list(target.shape)}")
            if not np.isfinite(mask).all():
                raise RequestError("mask", "contains NaN or inf")
    except WireError as e:
        raise RequestError(e.field, e.message) from None
    cells = np.isfinite(target.data) & (True if mask is None else mask != 0)
    if not cells.any():
        raise RequestError("mask" if mask is not None else "target.data", "selects no cell with a known target height")
    if target.frame_id != cloud.frame_id:
        raise RequestError("target.frame_id", f"is {target.frame_id!r} but the terrain is in {cloud.frame_id!r}")
    if req.budget_s > settings.max_plan_budget_s:
        raise RequestError("budget_s", f"{req.budget_s:g} s exceeds the limit {settings.max_plan_budget_s:g} s")
    if req.batch_size > settings.max_plan_batch:
        raise RequestError("batch_size", f"{req.batch_size} exceeds the limit {settings.max_plan_batch}")
    # every MPPI iteration predicts batch_size heightmaps on the target grid: bound that before it runs
    values = req.batch_size * target.data.size
    if values > settings.max_output_values:
        raise RequestError("batch_size", f"{req.batch_size} heightmaps of the target's {target.data.size} cells are "
                           f"{values} numbers per iteration, more than the limit {settings.max_output_values}")
    terrain_box = cloud.extent

    def fmt(b) -> str:
        return f"x {b[0]:g}..{b[1]:g}, y {b[2]:g}..{b[3]:g} m"

    if not boxes_overlap(target.extent, terrain_box):  # nothing to score: the plan would run over empty ground
        raise RequestError("target.origin", f"the target grid ({fmt(target.extent)}) does not overlap the terrain "
                           f"({fmt(terrain_box)})")
    for name, b in (("workspace", req.workspace), ("tool_box", req.tool_box)):
        if b is not None and not boxes_overlap((b.x_min, b.x_max, b.y_min, b.y_max), terrain_box):
            raise RequestError(name, f"({fmt((b.x_min, b.x_max, b.y_min, b.y_max))}) does not overlap the terrain "
                               f"({fmt(terrain_box)})")

    def box(b):
        return None if b is None else (b.x_min, b.x_max, b.y_min, b.y_max)

    pose = None if req.tool_pose is None else req.tool_pose.to_array()
    return PlanSpec(
        model=model_name,
        positions=np.asarray(cloud.positions, np.float64),
        frame_id=cloud.frame_id,
        target=target,
        mask=None if mask is None else mask != 0,
        state=req.scoop,
        tool_pose=pose,
        budget=req.budget_s,
        batch_size=req.batch_size,
        iterations=req.iterations,
        seed=req.seed,
        workspace=box(req.workspace),
        tool_box=box(req.tool_box),
        encoding=req.encoding,
    )


def _finite_or_none(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


class _ProgressDynamics:
    """Wraps planner dynamics: counts rollouts, tracks the best score, honours cancellation."""

    def __init__(self, inner, job: "_PlanJobRecord", scorer):
        self.inner = inner
        self.scoop = inner.scoop
        self.model = getattr(inner, "model", None)
        self.job = job
        self.scorer = scorer  # lgbnd.planner.Scorer: the planner's own score

    @property
    def sample_step_seconds(self):
        """The inner dynamics' cost estimate (the planner sizes its batches with it)."""
        return self.inner.sample_step_seconds

    def predict(self, store, paths, grid, **kw):
        if self.job.cancel_requested:
            raise PlanCancelled("the plan was cancelled")
        pred = self.inner.predict(store, paths, grid, **kw)
        prog = self.job.progress
        prog.iterations += 1
        done = int(pred.done.sum())
        prog.rollouts += done
        if done:
            best = float(self.scorer.l1(pred.heightmaps[pred.done]).min())
            if prog.best_score is None or best < prog.best_score:
                prog.best_score = best
        prog.elapsed_s = time.time() - self.job.started_at
        return pred


def plan_message(model: str, res, encoding: str) -> PlanResult:
    """The wire form of an ``lgbnd.plan_result.PlanDecision``."""

    def heightmap(hm):
        return None if hm is None else HeightmapMsg.from_heightmap(hm, encoding)

    c = res.candidate
    return PlanResult(
        model=model,
        planner=res.planner,
        family=res.family,
        verdict=res.verdict,
        trajectory=None if res.params is None else TrajectoryMsg(family=res.family, params=res.params.as_dict()),
        poses=poses_to_msgs(res.poses),
        predicted=heightmap(res.predicted),
        score=_finite_or_none(res.score),
        current_score=float(res.current_score),
        rollouts=res.rollouts,
        iterations=res.iterations,
        batch_sizes=list(res.batch_sizes),
        time_s=res.elapsed,
        score_history=[_finite_or_none(v) for v in res.history],
        stopped_by=res.stopped_by,
        state_after=res.state_after,
        candidate=None if c is None else CandidateMsg(
            trajectory=TrajectoryMsg(family=c.params.family, params=c.params.as_dict()),
            poses=poses_to_msgs(c.poses), predicted=heightmap(c.predicted), score=float(c.score),
            state_after=c.state_after),  # fmt: skip
        seed=res.seed,
    )


@dataclass
class _PlanJobRecord:
    id: str
    spec: PlanSpec
    state: str = "queued"
    progress: PlanProgress = field(default_factory=PlanProgress)
    result: PlanResult | None = None
    error: str | None = None
    error_status: int = 500
    error_field: str | None = None  # the request field a failed plan blames
    created_at: float = field(default_factory=time.time)
    started_at: float = 0.0
    finished_at: float | None = None
    cancel_requested: bool = False
    owner: str | None = None  # digest of the API key that created it (None: auth off)
    waiters: list = field(default_factory=list)  # (loop, future) pairs

    def view(self) -> PlanJob:
        return PlanJob(
            id=self.id,
            state=self.state,
            progress=self.progress.model_copy(),
            result=self.result,
            error=self.error,
            created_at=self.created_at,
            finished_at=self.finished_at,
        )


class PlanManager:
    def __init__(self, registry, settings: Settings, hooks=None):
        self.registry = registry
        self.settings = settings
        self.hooks = hooks
        self._jobs: collections.OrderedDict[str, _PlanJobRecord] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lgbnd-plan")
        self._dynamics_by_model: dict[str, object] = {}  # model name -> lgbnd.planner.ModelDynamics (plan thread only)

    def shutdown(self) -> None:
        for job in list(self._jobs.values()):
            job.cancel_requested = True
        self._executor.shutdown(wait=False, cancel_futures=True)

    def active(self) -> int:
        return sum(j.state in ("queued", "running") for j in self._jobs.values())

    def submit(self, spec: PlanSpec, owner: str | None = None) -> _PlanJobRecord:
        with self._lock:
            if self.active() >= self.settings.plan_queue_size:
                if self.hooks:
                    self.hooks.dropped("plan_queue_full")
                raise QueueFull(self.settings.retry_after_s)
            job = _PlanJobRecord(uuid.uuid4().hex, spec, owner=owner)
            self._jobs[job.id] = job
            while len(self._jobs) > self.settings.plan_jobs_kept:  # forget the oldest finished jobs
                old = next((k for k, j in self._jobs.items() if j.finished_at is not None), None)
                if old is None:
                    break
                del self._jobs[old]
        self._executor.submit(self._run, job)
        return job

    def get(self, job_id: str, owner: str | None = None) -> _PlanJobRecord | None:
        """The job, if ``owner`` created it: another key's job is indistinguishable from none."""
        job = self._jobs.get(job_id)
        if job is None or not hmac.compare_digest(job.owner or "", owner or ""):
            return None
        return job

    def cancel(self, job_id: str, owner: str | None = None) -> _PlanJobRecord | None:
        job = self.get(job_id, owner)
        if job is not None and job.finished_at is None:
            job.cancel_requested = True
        return job

    async def wait(self, job: _PlanJobRecord) -> _PlanJobRecord:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with self._lock:
            if job.finished_at is not None:
                return job
            job.waiters.append((loop, fut))
        await fut
        return job

    def _finish(self, job: _PlanJobRecord, state: str) -> None:
        with self._lock:
            job.state = state
            job.finished_at = time.time()
            waiters, job.waiters = job.waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(lambda f=fut: f.done() or f.set_result(None))
        if self.hooks:
            self.hooks.plan_finished(state, job.finished_at - job.created_at)

    def _dynamics(self, name: str, model):
        """One ModelDynamics per model, kept across jobs: its cost estimate sizes the next job's first batch."""
        from lgbnd.planner import ModelDynamics

        dyn = self._dynamics_by_model.get(name)
        if dyn is None or dyn.model is not model:
            dyn = self._dynamics_by_model[name] = ModelDynamics(model)
        return dyn

    def _run(self, job: _PlanJobRecord) -> None:
        from lgbnd.planner import PlanningError, Scorer, Workspace, plan_mppi
        from lgbnd.terrain import TerrainStore

        if job.cancel_requested:
            self._finish(job, "cancelled")
            return
        job.state = "running"
        job.started_at = time.time()
        spec = job.spec
        try:
            model = self.registry.get(spec.model)
            store = TerrainStore(spec.positions, history=model.history, frame_id=spec.frame_id)
            dyn = _ProgressDynamics(self._dynamics(spec.model, model), job, Scorer.of(spec.target, spec.mask, store))
            res = plan_mppi(
                dyn,
                store,
                spec.target,
                mask=spec.mask,
                state=spec.state,
                budget=spec.budget,
                batch_size=spec.batch_size,
                seed=spec.seed,
                iterations=spec.iterations,
                workspace=Workspace(*(spec.workspace or spec.target.extent), tool_box=spec.tool_box),
                tool_pose=spec.tool_pose,
                heuristic_proposals=HEURISTIC_PROPOSALS,
            )
            job.result = plan_message(spec.model, res, spec.encoding)
            job.progress.elapsed_s = res.elapsed
            job.progress.rollouts = res.rollouts
            job.progress.iterations = res.iterations
            self._finish(job, "done")
        except PlanCancelled as e:
            job.error = str(e)
            self._finish(job, "cancelled")
        except (PlanningError, ValueError) as e:
            job.error, job.error_status = f"plan: {e}", 422
            job.error_field = getattr(e, "field", None) or "body"
            self._finish(job, "failed")
        except Exception as e:  # noqa: BLE001 - one job fails, the server keeps going
            job.error = f"internal error: {type(e).__name__}: {e}"
            self._finish(job, "failed")
