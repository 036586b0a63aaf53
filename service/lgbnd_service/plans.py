"""Plan jobs, API side: ``prepare_plan`` validates a request into a ``PlanSpec`` (numpy only),
``PlanManager`` keeps the jobs of this API and sends each through the batching backend
(``submit_plan``) to the runner that owns the models (``lgbnd_service.runner``): in this
process, or on an ``lgbnd worker``. Progress reports and the result come back through the
backend; cancelling a job cancels its ticket (in Redis mode: the job's cancel key, which the
worker checks before each batched prediction).
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from lgbnd_client.wire import PlanJob, PlanProgress, PlanRequest, PlanResult, WireError
from lgbnd_service.batching import BatchBackend, QueueFull
from lgbnd_service.config import Settings
from lgbnd_service.engine import RequestError, terrain_cloud
from lgbnd_service.outcomes import RecentPlans, kept_plan
from lgbnd_types import Heightmap, boxes_overlap


log = logging.getLogger("lgbnd.service")


class PlanCancelled(RuntimeError):
    """The plan stopped because its job was cancelled."""


class PlanFailed(RuntimeError):
    """A plan the runner could not finish: ``status`` and ``field`` for the error answer."""

    def __init__(self, message: str, status: int = 500, field: str | None = None):
        super().__init__(message)
        self.status = status
        self.field = field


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
    precision: str = "fp32"  # the GNN arithmetic of the rollouts (lgbnd_types.PRECISIONS)
    motions: str = "trained"  # the motions MPPI searches (lgbnd_types.MOTIONS)
    screen: int = 8  # draws per scoop the model judges (lgbnd.plan.mppi.SCREEN; 1: no screen)
    accepted_at: float = 0.0  # unix time the API accepted the job: the budget counts from here (0: from the start)
    # the heightmap ``positions`` were filled from, when the terrain came as one: the planner scores like with
    # like (lgbnd.plan.Scorer: the terrain now scores exactly as this heightmap)
    reference: Heightmap | None = None


def prepare_plan(req: PlanRequest, model_name: str, meta, settings: Settings) -> PlanSpec:
    """Validate and convert a request for a model (``meta``: a ``ModelMeta`` or a loaded model: its fill density)."""
    if req.scoop == "holding" and req.tool_pose is None:  # else the planner would dump an empty scoop
        raise RequestError("tool_pose", "is required with scoop 'holding': where the scoop is now (the material "
                           "inside it is what it holds)")
    cloud, _ = terrain_cloud(req.terrain, settings, meta.fill_density)
    reference = (None if req.terrain.heightmap is None  # parsed (and checked) by terrain_cloud already
                 else req.terrain.heightmap.to_heightmap("terrain.heightmap", settings.max_heightmap_cells))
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
    budget = settings.default_plan_budget_s if req.budget_s is None else req.budget_s
    if budget > settings.max_plan_budget_s:
        given = "" if req.budget_s is not None else " (the server's default, LGBND_PLAN_BUDGET_S)"
        raise RequestError("budget_s", f"{budget:g} s{given} exceeds the limit {settings.max_plan_budget_s:g} s")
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
        budget=budget,
        batch_size=req.batch_size,
        iterations=req.iterations,
        seed=req.seed,
        workspace=box(req.workspace),
        tool_box=box(req.tool_box),
        encoding=req.encoding,
        precision=req.precision,
        motions=req.motions,
        screen=req.screen,
        reference=reference,
    )


@dataclass
class PlanJobState:
    """One plan job as this API keeps it."""

    id: str
    spec: PlanSpec
    state: str = "queued"
    progress: PlanProgress = field(default_factory=PlanProgress)
    result: PlanResult | None = None
    error: str | None = None
    error_status: int = 500
    error_field: str | None = None  # the request field a failed plan blames
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None  # when a runner started it (the latest delivery's start)
    finished_at: float | None = None
    owner: str | None = None  # digest of the API key that created it (None: auth off)
    session_id: str | None = None  # the session it was planned in (its outcome is reported there)
    ticket: object | None = None  # the backend's Ticket
    finished: asyncio.Event = field(default_factory=asyncio.Event)

    def view(self) -> PlanJob:
        # elapsed_s only grows: while running the time since the start (reports come only between batches),
        # once finished the time from the start to the finish (``PlanManager._finish``)
        progress = self.progress.model_copy()
        if self.state == "running" and self.started_at is not None:
            progress.elapsed_s = max(progress.elapsed_s, time.time() - self.started_at)
        return PlanJob(
            id=self.id,
            state=self.state,
            progress=progress,
            result=self.result,
            error=self.error,
            created_at=self.created_at,
            started_at=self.started_at,
            finished_at=self.finished_at,
        )


class PlanManager:
    """The plan jobs of this API; every plan runs where the backend runs models."""

    def __init__(self, backend: BatchBackend, settings: Settings, hooks=None):
        self.backend = backend
        self.settings = settings
        self.hooks = hooks
        self._jobs: collections.OrderedDict[str, PlanJobState] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.recent = RecentPlans()  # improves plans a client may report the outcome of

    def shutdown(self) -> None:
        for job in list(self._jobs.values()):
            if job.ticket is not None:
                job.ticket.cancel()

    def active(self) -> int:
        return sum(j.state in ("queued", "running") for j in self._jobs.values())

    def submit(self, spec: PlanSpec, owner: str | None = None, session_id: str | None = None) -> PlanJobState:
        """Accept a plan job (in the event loop); raises ``QueueFull`` / ``BackendUnavailable``."""
        with self._lock:
            if self.active() >= self.settings.plan_queue_size:
                if self.hooks:
                    self.hooks.dropped("plan_queue_full")
                raise QueueFull(self.settings.retry_after_s)
            job = PlanJobState(uuid.uuid4().hex, spec, owner=owner, session_id=session_id)
            spec.accepted_at = job.created_at
            # the budget, then the server's timeout for finding a worker, reclaiming a dead one's job, answering
            job.ticket = self.backend.submit_plan(spec.model, spec, spec.budget + self.settings.request_timeout_s,
                                                  lambda p, j=job: self._progress(j, p), job_id=job.id)
            self._jobs[job.id] = job
            while len(self._jobs) > self.settings.plan_jobs_kept:  # forget the oldest finished jobs
                old = next((k for k, j in self._jobs.items() if j.finished_at is not None), None)
                if old is None:
                    break
                del self._jobs[old]
        job.ticket.future.add_done_callback(lambda f, j=job: self._finish(j, f))
        return job

    def get(self, job_id: str, owner: str | None = None) -> PlanJobState | None:
        """The job, if ``owner`` created it: another key's job is indistinguishable from none."""
        job = self._jobs.get(job_id)
        if job is None or not hmac.compare_digest(job.owner or "", owner or ""):
            return None
        return job

    def cancel(self, job_id: str, owner: str | None = None) -> PlanJobState | None:
        job = self.get(job_id, owner)
        if job is not None and job.finished_at is None and job.ticket is not None:
            job.ticket.cancel()
        return job

    async def wait(self, job: PlanJobState) -> PlanJobState:
        await job.finished.wait()
        return job

    def _progress(self, job: PlanJobState, report: dict) -> None:
        if job.finished_at is not None:
            return
        job.state = "running"
        job.started_at = report.get("started_at", job.started_at)
        job.progress = PlanProgress(**{k: report[k] for k in ("iterations", "rollouts", "best_score", "elapsed_s")
                                       if k in report})

    def _finish(self, job: PlanJobState, fut: asyncio.Future) -> None:
        from lgbnd_service.jobcodec import RemoteJobError

        state = "failed"
        if fut.cancelled():
            state, job.error = "cancelled", "the plan was cancelled"
        else:
            e = fut.exception()
            if e is None:
                job.result = PlanResult.model_validate_json(fut.result())
                job.progress.elapsed_s = job.result.time_s
                job.progress.rollouts = job.result.rollouts
                job.progress.iterations = job.result.iterations
                state = "done"
            elif isinstance(e, PlanCancelled):
                state, job.error = "cancelled", str(e)
            elif isinstance(e, PlanFailed):
                job.error, job.error_status, job.error_field = str(e), e.status, e.field
            elif isinstance(e, TimeoutError):
                job.error, job.error_status, job.error_field = (
                    f"plan: no result within {self.settings.request_timeout_s:g} s after the budget (no worker "
                    "finished it)", 504, "budget_s")
            elif isinstance(e, QueueFull):
                job.error, job.error_status = f"plan: {e}", 503
            else:  # e.g. JobFailed (dead-lettered) or a worker's unexpected error
                kind = e.type if isinstance(e, RemoteJobError) else type(e).__name__
                job.error = f"plan failed on the worker: {kind}: {getattr(e, 'message', e)}"
        job.state = state
        job.finished_at = time.time()
        if job.started_at is not None:  # it ran until now: what a running job's view counted up to (see view)
            job.progress.elapsed_s = max(job.progress.elapsed_s, job.finished_at - job.started_at)
        job.finished.set()
        if self.hooks:
            self.hooks.plan_finished(state, job.finished_at - job.created_at)
        if state == "done" and job.session_id is not None:
            try:
                plan = kept_plan(job)
                if plan is not None:
                    self.recent.remember(plan)
            except Exception as e:  # noqa: BLE001 - the plan was answered; only its outcome cannot be reported
                log.warning("plan %s: not kept for an outcome report: %s: %s", job.id, type(e).__name__, e)
