"""Sync and async SDK for the L-GBND planning service (httpx + pydantic + numpy only)."""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import httpx
import numpy as np

from lgbnd_client.wire import (
    PLAN_ID_HEADER,
    SESSION_HEADER,
    ArrayMsg,
    Box2,
    CloudMsg,
    GridSpec,
    HeightmapMsg,
    OutcomeRequest,
    OutcomeResult,
    OutputSpec,
    PlanJob,
    PlanRequest,
    PlanResult,
    Point2,
    PredictRequest,
    PredictResponse,
    TerrainMsg,
    TrajectoryMsg,
    poses_to_array,
    poses_to_msgs,
)
from lgbnd_types import Heightmap, ParticleCloud, PlanVerdict, Pose, TrajectoryParams


# -- errors -------------------------------------------------------------------------
class LGBNDError(Exception):
    """Any error answer of the service: ``status``, ``error`` code, ``message``, offending ``field``."""

    def __init__(self, status: int, error: str, message: str, field: str | None = None, body: Any = None):
        super().__init__(f"{status} {error}: {message}")
        self.status, self.error, self.message, self.field, self.body = status, error, message, field, body


class BadRequest(LGBNDError):
    """4xx: the request is malformed or out of range (``field`` names the culprit)."""


class AuthError(LGBNDError):
    """401: missing or wrong API key."""


class NotFound(LGBNDError):
    """404: unknown model or job."""


class PayloadTooLarge(BadRequest):
    """413: the body exceeds the server's limit."""


class Conflict(BadRequest):
    """409: e.g. a plan whose outcome was reported already."""


class ServiceUnavailable(LGBNDError):
    """503: queue full or not ready (after the client's retries); ``retry_after`` seconds."""

    def __init__(self, *a, retry_after: float | None = None, **kw):
        super().__init__(*a, **kw)
        self.retry_after = retry_after


class Timeout(LGBNDError):
    """408 (the request's own ``timeout_s`` expired) or 504 (the server's limit expired)."""


class ServerError(LGBNDError):
    """5xx other than 503 / 504."""


def _raise_for(resp: httpx.Response) -> None:
    if resp.status_code < 400:
        return
    try:
        body = resp.json()
    except ValueError:
        body = {"error": "http_error", "message": resp.text[:500]}
    if not isinstance(body, dict):
        body = {"message": str(body)}
    s = resp.status_code
    args = (s, str(body.get("error", "http_error")), str(body.get("message", body.get("detail", ""))), body.get("field"))
    if s == 401:
        raise AuthError(*args, body=body)
    if s == 404:
        raise NotFound(*args, body=body)
    if s == 413:
        raise PayloadTooLarge(*args, body=body)
    if s == 409:
        raise Conflict(*args, body=body)
    if s == 503:
        ra = resp.headers.get("Retry-After")
        raise ServiceUnavailable(*args, body=body, retry_after=float(ra) if ra and ra.replace(".", "").isdigit() else None)
    if s in (408, 504):
        raise Timeout(*args, body=body)
    if s >= 500:
        raise ServerError(*args, body=body)
    raise BadRequest(*args, body=body)


# -- results --------------------------------------------------------------------------
@dataclass
class Prediction:
    model: str
    heightmap: Heightmap | None
    cloud: ParticleCloud | None
    steps: list[tuple[Heightmap | None, ParticleCloud | None]] | None
    poses: np.ndarray  # (T+1, 6) x, y, z, yaw, pitch, roll
    roi_sizes: np.ndarray  # (T,)
    num_particles: int
    timing: dict
    raw: PredictResponse = field(repr=False)


@dataclass
class Candidate:
    """The best evaluated trajectory when it was rejected (predicted not to beat doing nothing)."""

    params: TrajectoryParams
    poses: np.ndarray  # (T+1, 6)
    predicted: Heightmap | None
    score: float


@dataclass
class Plan(PlanVerdict):
    """A plan from the service. Unless ``verdict == "improves"`` it is to do nothing:
    ``params`` is None, ``poses`` is empty (0, 6) and ``predicted`` is the terrain now."""

    model: str
    family: str  # the family searched: "pds" | "dump"
    verdict: str  # "improves" | "no_improvement" | "not_evaluated"
    params: TrajectoryParams | None  # None: do nothing
    poses: np.ndarray  # (T+1, 6); (0, 6) when doing nothing
    predicted: Heightmap | None
    score: float  # predicted L1 after the plan (m), <= current_score
    current_score: float
    rollouts: int
    iterations: int
    batch_sizes: list[int]
    time_s: float
    score_history: list[float]
    stopped_by: str
    state_after: str
    candidate: Candidate | None  # the best rejected trajectory (verdict "no_improvement")
    rollout_s: float | None  # verdict "not_evaluated": about how long one rollout takes on the worker, s
    first_improving_s: float | None  # when the search found its first improving trajectory, s (None: never)
    screened: int  # trajectories the cheap screen ranked before the model judged the best of them
    raw: PlanResult = field(repr=False)
    plan_id: str | None = None  # its id (the X-Plan-Id header, or the plan job's id): ``report_outcome`` quotes it
    session_id: str | None = None  # the session the plan was answered in (its outcome is reported there)


@dataclass
class Outcome:
    """How an executed plan came out, on its scored cells (m of L1 = mean |terrain - target|)."""

    plan_id: str
    model: str
    predicted_gain: float  # the L1 before - the L1 the plan predicted
    observed_gain: float  # the L1 before - the L1 observed (negative: further from the target)
    prediction_error: float  # mean |observed - predicted|
    made_worse: bool  # the observed L1 rose
    current_score: float
    predicted_score: float
    observed_score: float
    cells: int
    raw: OutcomeResult = field(repr=False)


def _hm(msg: HeightmapMsg | None) -> Heightmap | None:
    return None if msg is None else msg.to_heightmap()


def _cl(msg: CloudMsg | None) -> ParticleCloud | None:
    return None if msg is None else msg.to_cloud()


def to_prediction(r: PredictResponse) -> Prediction:
    steps = None if r.steps is None else [(_hm(s.heightmap), _cl(s.cloud)) for s in r.steps]
    return Prediction(
        r.model, _hm(r.heightmap), _cl(r.cloud), steps, poses_to_array(r.poses), np.asarray(r.roi_sizes, np.int64),
        r.num_particles, r.timing.model_dump(), r,
    )


def to_plan(r: PlanResult) -> Plan:
    nan = float("nan")
    c = r.candidate
    candidate = None if c is None else Candidate(
        TrajectoryParams.from_dict(c.trajectory.family, c.trajectory.params), poses_to_array(c.poses), _hm(c.predicted), c.score)
    return Plan(
        r.model,
        r.family,
        r.verdict,
        None if r.trajectory is None else TrajectoryParams.from_dict(r.trajectory.family, r.trajectory.params),
        poses_to_array(r.poses),
        _hm(r.predicted),
        r.current_score if r.score is None else r.score,
        r.current_score,
        r.rollouts,
        r.iterations,
        list(r.batch_sizes),
        r.time_s,
        [nan if v is None else v for v in r.score_history],
        r.stopped_by,
        r.state_after,
        candidate,
        r.rollout_s,
        r.first_improving_s,
        r.screened,
        r,
    )


def to_outcome(r: OutcomeResult) -> Outcome:
    return Outcome(r.plan_id, r.model, r.predicted_gain, r.observed_gain, r.prediction_error, r.made_worse,
                   r.current_score, r.predicted_score, r.observed_score, r.cells, r)


# -- request building -------------------------------------------------------------------
FLOAT32_EXACT_M = 1000.0  # beyond this distance from the frame's origin float32 positions step by > 0.06 mm


def positions_dtype(terrain) -> str:
    """The wire dtype that keeps ``terrain``'s coordinates to well under 1 mm: float32 near the frame's
    origin, float64 at survey-grid coordinates (float32 steps by 25 cm at 4,000 km)."""
    if isinstance(terrain, Heightmap):
        ny, nx = terrain.shape
        far = max(abs(terrain.origin[0]) + nx * terrain.resolution, abs(terrain.origin[1]) + ny * terrain.resolution)
    else:
        pos = terrain.positions if isinstance(terrain, ParticleCloud) else np.asarray(terrain)
        far = float(np.abs(pos).max()) if pos.size else 0.0
    return "float64" if far > FLOAT32_EXACT_M else "float32"


def terrain_msg(terrain, encoding: str = "base64", fill_depth: float = 0.05, density: float | None = None, seed: int = 0):
    """A Heightmap, a ParticleCloud or an (N, 3) array as a TerrainMsg."""
    if isinstance(terrain, Heightmap):
        return TerrainMsg(heightmap=HeightmapMsg.from_heightmap(terrain, encoding), fill_depth=fill_depth, density=density, seed=seed)
    if isinstance(terrain, np.ndarray):
        terrain = ParticleCloud(terrain)
    if isinstance(terrain, ParticleCloud):
        return TerrainMsg(cloud=CloudMsg.from_cloud(terrain, encoding, positions_dtype(terrain)), fill_depth=fill_depth, density=density, seed=seed)
    raise TypeError(f"terrain must be a Heightmap, a ParticleCloud or an (N, 3) array, got {type(terrain).__name__}")


def predict_request(
    terrain,
    trajectory: TrajectoryParams | None = None,
    poses: np.ndarray | Sequence[Pose] | None = None,
    *,
    heightmap: bool = True,
    cloud: bool = False,
    per_step: bool = False,
    grid: tuple[float, tuple[float, float], tuple[int, int]] | None = None,
    model: str | None = None,
    encoding: str = "base64",
    fill_depth: float = 0.05,
    density: float | None = None,
    seed: int = 0,
    timeout_s: float | None = None,
    cloud_dtype: str | None = None,
    precision: str = "fp32",
) -> PredictRequest:
    """``cloud_dtype``: of returned particle positions (None: ``positions_dtype(terrain)``);
    ``precision``: the GNN arithmetic, "fp32" (exact) or "bf16"."""
    traj = None
    if trajectory is not None:
        traj = TrajectoryMsg(family=trajectory.family, params=trajectory.as_dict())
    spec = None
    if grid is not None:
        res, (ox, oy), (ny, nx) = grid
        spec = GridSpec(resolution=res, origin=Point2(x=ox, y=oy), shape=[ny, nx])
    return PredictRequest(
        model=model,
        terrain=terrain_msg(terrain, encoding, fill_depth, density, seed),
        trajectory=traj,
        poses=None if poses is None else poses_to_msgs(poses),
        output=OutputSpec(heightmap=heightmap, cloud=cloud, per_step=per_step, grid=spec, encoding=encoding,
                          cloud_dtype=cloud_dtype or positions_dtype(terrain)),
        precision=precision,
        timeout_s=timeout_s,
    )


def plan_request(
    terrain,
    target: Heightmap,
    mask: np.ndarray | None = None,
    *,
    scoop: str = "empty",
    tool_pose: Pose | np.ndarray | None = None,
    budget: float | None = None,
    batch_size: int = 64,
    iterations: int | None = None,
    seed: int = 0,
    workspace: tuple[float, float, float, float] | None = None,
    tool_box: tuple[float, float, float, float] | None = None,
    model: str | None = None,
    encoding: str = "base64",
    fill_depth: float = 0.05,
    density: float | None = None,
    precision: str = "fp32",
    motions: str = "trained",
    screen: int = 8,
) -> PlanRequest:
    def box(b):
        return None if b is None else Box2(x_min=b[0], x_max=b[1], y_min=b[2], y_max=b[3])

    return PlanRequest(
        model=model,
        terrain=terrain_msg(terrain, encoding, fill_depth, density),
        target=HeightmapMsg.from_heightmap(target, encoding),
        mask=None if mask is None else ArrayMsg.from_numpy(np.asarray(mask, np.uint8), encoding, dtype="uint8"),
        scoop=scoop,
        tool_pose=None if tool_pose is None else poses_to_msgs([tool_pose])[0],
        budget_s=budget,
        batch_size=batch_size,
        iterations=iterations,
        seed=seed,
        workspace=box(workspace),
        tool_box=box(tool_box),
        encoding=encoding,
        precision=precision,
        motions=motions,
        screen=screen,
    )


def outcome_request(plan: "Plan | str", observed_terrain, *, encoding: str = "base64", fill_depth: float = 0.05,
                    density: float | None = None, seed: int = 0) -> OutcomeRequest:
    """The report of an executed ``plan`` (a ``Plan`` or its ``plan_id``): the terrain observed after it
    (a Heightmap, a ParticleCloud or an (N, 3) array, in the plan's frame)."""
    plan_id = plan if isinstance(plan, str) else plan.plan_id
    if not plan_id:
        raise ValueError("report_outcome: the plan has no plan_id (only plans answered by the service have one)")
    return OutcomeRequest(plan_id=plan_id, terrain=terrain_msg(observed_terrain, encoding, fill_depth, density, seed))


# -- clients ----------------------------------------------------------------------------
def _answered_plan(resp: httpx.Response) -> Plan:
    """The plan of a POST /v1/plan answer, with its id and session from the answer's headers."""
    plan = to_plan(PlanResult.model_validate(resp.json()))
    plan.plan_id, plan.session_id = resp.headers.get(PLAN_ID_HEADER), resp.headers.get(SESSION_HEADER)
    return plan


def _finished_plan(job: PlanJob, end: float, timeout: float, session_id: str | None) -> Plan | None:
    """A polled job's plan once done (its id is the job's); None while it runs (until ``end``, a
    ``time.monotonic()``)."""
    if job.state == "done":
        plan = to_plan(job.result)
        plan.plan_id, plan.session_id = job.id, session_id
        return plan
    if job.state in ("failed", "cancelled"):
        raise LGBNDError(409, job.state, job.error or job.state)
    if time.monotonic() > end:
        raise TimeoutError(f"plan job {job.id} still {job.state} after {timeout} s")
    return None


class _Base:
    def __init__(self, url: str, api_key: str | None, retries: int, backoff: float, max_backoff: float,
                 session_id: str | None = None):
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.retries = int(retries)
        self.backoff = float(backoff)
        self.max_backoff = float(max_backoff)
        self.session_id = session_id

    def _headers(self) -> dict:
        h = {"Content-Type": "application/json"}
        if self.api_key:
            h["X-API-Key"] = self.api_key
        if self.session_id:
            h[SESSION_HEADER] = self.session_id
        return h

    def _adopt_session(self, resp: httpx.Response) -> None:
        """Without a session id of its own, the client keeps the one the server started for it."""
        if self.session_id is None and resp.status_code < 400 and resp.headers.get(SESSION_HEADER):
            self.session_id = resp.headers[SESSION_HEADER]

    def _outcome_path(self, plan) -> str:
        """Where to report ``plan``: the session it was answered in (else this client's)."""
        sid = getattr(plan, "session_id", None) or self.session_id
        if not sid:
            raise ValueError("report_outcome: no session id: give the client one, or plan with it first")
        return f"/v1/sessions/{sid}/outcome"

    def _delay(self, attempt: int, err: ServiceUnavailable) -> float:
        d = min(self.max_backoff, self.backoff * 2**attempt) * (0.5 + random.random() / 2)
        return max(d, err.retry_after or 0.0) if err.retry_after is not None else d


class Client(_Base):
    """``Client("http://127.0.0.1:8000", api_key=...)``; retries 503 with exponential backoff.

    ``session_id``: sent as ``X-Session-Id``, so the server logs this client's predict / plan
    exchanges to that session's MCAP file. Without one the client keeps the id the server
    assigns in its first successful answer (``client.session_id``).
    """

    def __init__(self, url: str, api_key: str | None = None, *, timeout: float = 120.0, retries: int = 4,
                 backoff: float = 0.25, max_backoff: float = 8.0, transport: httpx.BaseTransport | None = None,
                 session_id: str | None = None):
        super().__init__(url, api_key, retries, backoff, max_backoff, session_id)
        self._http = httpx.Client(timeout=timeout, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, body: bytes | None = None, timeout: float | None = None) -> Any:
        resp = self.send(method, path, body, timeout)
        return resp.json() if resp.content else None

    def send(self, method: str, path: str, body: bytes | None = None, timeout: float | None = None) -> httpx.Response:
        """The successful answer (503s retried, errors raised typed), headers and all."""
        for attempt in range(self.retries + 1):
            kw = {} if timeout is None else {"timeout": timeout}
            resp = self._http.request(method, self.url + path, content=body, headers=self._headers(), **kw)
            self._adopt_session(resp)
            try:
                _raise_for(resp)
            except ServiceUnavailable as e:
                if attempt >= self.retries:
                    raise
                time.sleep(self._delay(attempt, e))
                continue
            return resp
        raise AssertionError("unreachable")

    def predict(self, terrain, trajectory: TrajectoryParams | None = None, poses=None, **kw) -> Prediction:
        """Predicted terrain after ``trajectory`` (or explicit ``poses``); see ``predict_request``."""
        req = predict_request(terrain, trajectory, poses, **kw)
        return to_prediction(PredictResponse.model_validate(self.request("POST", "/v1/predict", _dump(req))))

    def plan(self, terrain, target: Heightmap, mask=None, **kw) -> Plan:
        """Plan the next trajectory and wait; see ``plan_request``."""
        req = plan_request(terrain, target, mask, **kw)
        return _answered_plan(self.send("POST", "/v1/plan", _dump(req)))

    def report_outcome(self, plan: Plan | str, observed_terrain, **kw) -> Outcome:
        """After executing ``plan`` (a ``Plan`` with verdict improves, or its ``plan_id``): the terrain
        observed, compared by the service with what the plan predicted; see ``outcome_request``.
        ``NotFound`` for a plan the session does not keep, ``Conflict`` for one reported already."""
        body = _dump(outcome_request(plan, observed_terrain, **kw))
        return to_outcome(OutcomeResult.model_validate(self.request("POST", self._outcome_path(plan), body)))

    def start_plan(self, terrain, target: Heightmap, mask=None, **kw) -> PlanJob:
        req = plan_request(terrain, target, mask, **kw)
        return PlanJob.model_validate(self.request("POST", "/v1/plan/jobs", _dump(req)))

    def plan_job(self, job_id: str) -> PlanJob:
        return PlanJob.model_validate(self.request("GET", f"/v1/plan/jobs/{job_id}"))

    def cancel_plan(self, job_id: str) -> PlanJob:
        return PlanJob.model_validate(self.request("DELETE", f"/v1/plan/jobs/{job_id}"))

    def wait_plan(self, job_id: str, poll: float = 0.2, timeout: float = 600.0) -> Plan:
        """Poll the job every ``poll`` s until it is done (its plan), failed or cancelled (``LGBNDError``
        409), or ``timeout`` s have passed (``TimeoutError``)."""
        end = time.monotonic() + timeout
        while True:
            plan = _finished_plan(self.plan_job(job_id), end, timeout, self.session_id)
            if plan is not None:
                return plan
            time.sleep(poll)

    def models(self) -> list[dict]:
        return self.request("GET", "/v1/models")["models"]

    def health(self) -> dict:
        return self.request("GET", "/healthz")

    def ready(self) -> dict:
        return self.request("GET", "/readyz")


class AsyncClient(_Base):
    """The async twin of ``Client`` (``await client.predict(...)``)."""

    def __init__(self, url: str, api_key: str | None = None, *, timeout: float = 120.0, retries: int = 4,
                 backoff: float = 0.25, max_backoff: float = 8.0, transport: httpx.AsyncBaseTransport | None = None,
                 session_id: str | None = None):
        super().__init__(url, api_key, retries, backoff, max_backoff, session_id)
        self._http = httpx.AsyncClient(timeout=timeout, transport=transport, limits=httpx.Limits(max_connections=256))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def request(self, method: str, path: str, body: bytes | None = None, timeout: float | None = None) -> Any:
        resp = await self.send(method, path, body, timeout)
        return resp.json() if resp.content else None

    async def send(self, method: str, path: str, body: bytes | None = None, timeout: float | None = None) -> httpx.Response:
        """As ``Client.send``."""
        for attempt in range(self.retries + 1):
            kw = {} if timeout is None else {"timeout": timeout}
            resp = await self._http.request(method, self.url + path, content=body, headers=self._headers(), **kw)
            self._adopt_session(resp)
            try:
                _raise_for(resp)
            except ServiceUnavailable as e:
                if attempt >= self.retries:
                    raise
                await asyncio.sleep(self._delay(attempt, e))
                continue
            return resp
        raise AssertionError("unreachable")

    async def predict(self, terrain, trajectory: TrajectoryParams | None = None, poses=None, **kw) -> Prediction:
        req = predict_request(terrain, trajectory, poses, **kw)
        return to_prediction(PredictResponse.model_validate(await self.request("POST", "/v1/predict", _dump(req))))

    async def plan(self, terrain, target: Heightmap, mask=None, **kw) -> Plan:
        req = plan_request(terrain, target, mask, **kw)
        return _answered_plan(await self.send("POST", "/v1/plan", _dump(req)))

    async def report_outcome(self, plan: Plan | str, observed_terrain, **kw) -> Outcome:
        """As ``Client.report_outcome``."""
        body = _dump(outcome_request(plan, observed_terrain, **kw))
        return to_outcome(OutcomeResult.model_validate(await self.request("POST", self._outcome_path(plan), body)))

    async def start_plan(self, terrain, target: Heightmap, mask=None, **kw) -> PlanJob:
        req = plan_request(terrain, target, mask, **kw)
        return PlanJob.model_validate(await self.request("POST", "/v1/plan/jobs", _dump(req)))

    async def plan_job(self, job_id: str) -> PlanJob:
        return PlanJob.model_validate(await self.request("GET", f"/v1/plan/jobs/{job_id}"))

    async def cancel_plan(self, job_id: str) -> PlanJob:
        return PlanJob.model_validate(await self.request("DELETE", f"/v1/plan/jobs/{job_id}"))

    async def wait_plan(self, job_id: str, poll: float = 0.2, timeout: float = 600.0) -> Plan:
        """As ``Client.wait_plan``, without blocking the event loop while it waits."""
        end = time.monotonic() + timeout
        while True:
            plan = _finished_plan(await self.plan_job(job_id), end, timeout, self.session_id)
            if plan is not None:
                return plan
            await asyncio.sleep(poll)

    async def models(self) -> list[dict]:
        return (await self.request("GET", "/v1/models"))["models"]

    async def health(self) -> dict:
        return await self.request("GET", "/healthz")

    async def ready(self) -> dict:
        return await self.request("GET", "/readyz")


def _dump(req) -> bytes:
    return req.model_dump_json(exclude_none=True).encode()
