"""The FastAPI app: ``create_app(settings)``.

Endpoints (OpenAPI at ``/openapi.json``, docs at ``/docs``):

* ``POST /v1/predict`` terrain + trajectory (or explicit poses) -> predicted terrain
* ``POST /v1/plan`` plan and wait; ``POST /v1/plan/jobs`` start a plan job,
  ``GET /v1/plan/jobs/{id}`` progress / result, ``DELETE /v1/plan/jobs/{id}`` cancel
* ``GET /v1/models``, ``GET /v1/families``, ``GET /healthz``, ``GET /readyz``, ``GET /metrics``

Predict jobs go to a ``BatchBackend``: the in-process batcher (default) or, with
``queue_backend="redis"``, the Redis Streams queue served by ``lgbnd worker`` processes. With
``session_log_dir`` set, every predict / plan exchange (errors included) is written to the MCAP
file of its session: the client's ``X-Session-Id`` header, or a generated id, echoed back in
the response's ``X-Session-Id``.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import time
from contextlib import asynccontextmanager

import anyio
from fastapi import Depends, FastAPI, Header, HTTPException, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from lgbnd_client.wire import (
    SESSION_HEADER,
    ErrorBody,
    ModelInfo,
    ModelsResponse,
    PlanJob,
    PlanRequest,
    PlanResult,
    PredictRequest,
    PredictResponse,
)
from lgbnd_service.batching import BatchBackend, InProcessBatcher, QueueFull
from lgbnd_service.config import Settings
from lgbnd_service.engine import RequestError, predict_response, prepare_predict, run_predict_batch
from lgbnd_service.metrics import Metrics
from lgbnd_service.models import ModelRegistry, UnknownModel
from lgbnd_service.plans import PlanManager, prepare_plan
from lgbnd_service.redis_queue import BackendUnavailable, RedisStreamsBackend
from lgbnd_service.session_log import (
    ANONYMOUS_PREFIX,
    SessionLogError,
    SessionLogManager,
    anonymous_session_id,
    check_session_id,
)
from lgbnd_types import FAMILIES

ERRORS = {
    401: {"model": ErrorBody, "description": "missing or wrong API key"},
    404: {"model": ErrorBody, "description": "unknown model or job"},
    413: {"model": ErrorBody, "description": "request body too large"},
    503: {"model": ErrorBody, "description": "queue full (see Retry-After) or not ready"},
    408: {"model": ErrorBody, "description": "the request's own timeout_s expired"},
    504: {"model": ErrorBody, "description": "the server's request timeout expired"},
}
DISCONNECT_POLL_S = 0.05
# routes whose exchanges go to the session log -> the endpoint name in the log's topics
LOGGED_ROUTES = {("POST", "/v1/predict"): "predict", ("POST", "/v1/plan"): "plan", ("POST", "/v1/plan/jobs"): "plan_job"}
log = logging.getLogger("lgbnd.service")


# what an error without a named field is about: the URL, the framing, or the body
DEFAULT_FIELD = {400: "body", 401: "header", 404: "path", 405: "path", 408: "timeout_s", 411: "header", 413: "body",
                 415: "header", 422: "body", 499: "body", 504: "timeout_s"}  # fmt: skip


def _err(status: int, error: str, message: str, field: str | None = None, headers=None, **extra) -> JSONResponse:
    body = {"error": error, "message": message, "field": field, **extra}
    return JSONResponse(body, status_code=status, headers=headers)


class _BodyLimit:
    """ASGI middleware: refuse bodies over ``max_bytes`` (by Content-Length or while streaming)."""

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = -1
                if n > self.max_bytes:
                    msg = f"request body of {n} bytes exceeds the limit of {self.max_bytes}"
                    return await _err(413, "body_too_large", msg, "body")(scope, receive, send)
                if n < 0:
                    return await _err(400, "bad_request", "Content-Length: not a non-negative integer", "header")(
                        scope, receive, send
                    )
        seen = 0
        limit = self.max_bytes

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise HTTPException(413, f"body: request body exceeds the limit of {limit} bytes")
            return message

        await self.app(scope, limited, send)


class _Metrics:
    """ASGI middleware: request counts and latencies by route template."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            name = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(name, scope.get("method", ""), str(status["code"])).inc()
            self.metrics.latency.labels(name).observe(time.perf_counter() - t0)


class Service:
    """Everything an app instance holds: settings, models, batcher, plan jobs, metrics."""

    def __init__(self, settings: Settings, backend: BatchBackend | None = None):
        self.settings = settings
        self.metrics = Metrics()
        self.registry = ModelRegistry(settings.models_dir, settings.default_model, settings.allow_random_init)
        self.backend = backend or self._make_backend(settings)
        self.plans = PlanManager(self.registry, settings, self.metrics)
        self.keys = tuple(k.encode() for k in settings.api_keys)
        self.sessions: SessionLogManager | None = None  # opened in the lifespan when session_log_dir is set
        self.background: set[asyncio.Task] = set()  # plan jobs waiting to log their final result

    def _make_backend(self, settings: Settings) -> BatchBackend:
        if settings.queue_backend == "redis":  # lgbnd worker processes run the batches
            return RedisStreamsBackend(
                settings.redis_url,
                prefix=settings.redis_prefix,
                required_models=(self.registry.default,),
                queue_size=settings.queue_size,
                retry_after_s=settings.retry_after_s,
                hooks=self.metrics,
            )
        return InProcessBatcher(
            self._run_batch,
            max_batch_size=settings.max_batch_size if settings.batching else 1,
            max_wait_ms=settings.max_wait_ms,
            max_batch_particles=settings.max_batch_particles,
            queue_size=settings.queue_size,
            retry_after_s=settings.retry_after_s,
            hooks=self.metrics,
        )

    # -- session logs --------------------------------------------------------------------
    def session_id(self, request: Request) -> str:
        """The request's session: its valid ``X-Session-Id``, or a new id (kept on the request)."""
        sid = getattr(request.state, "session_id", None)
        if sid is None:
            given = request.headers.get(SESSION_HEADER)
            # clients without a session share one per key and address (not a file per request)
            anonymous = anonymous_session_id(_given_key(request), request.client.host if request.client else None)
            try:
                sid = check_session_id(given) if given else anonymous
            except SessionLogError as e:
                raise RequestError(SESSION_HEADER, str(e)) from None
            if sid.startswith(ANONYMOUS_PREFIX):  # the server's ids: a client only ever gets its own (after a
                sid = anonymous  # restart or an address change, too), never another client's file
            request.state.session_id = sid
            if getattr(request.state, "raw_body", None) is None:  # for handlers that get a fresh Request
                request.state.raw_body = getattr(request, "_body", None)
        return sid

    async def log_exchange(self, request: Request, endpoint: str, response, status: int, request_id: str | None = None,
                           body: bytes | None = None) -> None:  # fmt: skip
        """Write one request / response pair to the session's MCAP file (off the event loop).
        ``response``: the JSON bytes sent, or a decoded body. A failing log never fails the request."""
        if self.sessions is None:
            return
        sid = getattr(request.state, "session_id", None)
        if sid is None:
            return
        raw = body if body is not None else _raw_body(request)
        sessions = self.sessions

        def write() -> None:
            resp = json.loads(response) if isinstance(response, (bytes, bytearray, str)) else response
            sessions.get(sid).log_exchange(endpoint, _decode_body(raw), resp, status, request_id=request_id)

        try:
            await anyio.to_thread.run_sync(write)
        except Exception as e:  # noqa: BLE001 - logged and counted, the answer still goes out
            self.metrics.session_log_errors.inc()
            log.warning("session log %s: could not log a %s exchange: %s: %s", sid, endpoint, type(e).__name__, e)

    async def close_idle_sessions(self) -> None:
        every = max(0.5, min(30.0, self.settings.session_idle_close_s / 4))
        while True:
            await asyncio.sleep(every)
            if self.sessions is not None:
                try:
                    await anyio.to_thread.run_sync(self.sessions.close_idle)
                except Exception as e:  # noqa: BLE001
                    log.warning("session logs: close_idle failed: %s", e)

    def _run_batch(self, model_name: str, jobs: list) -> list:
        return run_predict_batch(self.registry.get(model_name), jobs)

    def check_key(self, given: str | None) -> bool:
        if not self.keys:
            return True
        if not given:
            return False
        g = given.encode()
        ok = False
        for k in self.keys:  # compare with every key: no early exit
            ok |= hmac.compare_digest(k, g)
        return ok


_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key (when the server has keys)")
_bearer = HTTPBearer(auto_error=False, description="API key as a bearer token")


def _raw_body(request: Request) -> bytes | None:
    """The request body if it was read (the endpoint's parse caches it)."""
    raw = getattr(request.state, "raw_body", None)
    return raw if raw is not None else getattr(request, "_body", None)


def _given_key(request: Request) -> str | None:
    key = request.headers.get("X-API-Key")
    if key:
        return key
    scheme, _, token = request.headers.get("Authorization", "").partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def _decode_body(raw: bytes | None) -> dict:
    if raw is None:
        return {}
    try:
        body = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        return {"unparsed_body": raw[:4096].decode("utf-8", "replace")}
    return body if isinstance(body, dict) else {"unparsed_body": body}


def _session_header(
    x_session_id: str | None = Header(
        None,
        alias=SESSION_HEADER,
        description="session to log this exchange to (MCAP file per session); letters, digits, '.', '_', '-'; "
        "at most 128 characters. Without it the server starts a new session; the id is returned in X-Session-Id",
    ),
) -> str | None:
    return x_session_id


def _field(error: dict) -> str:
    if error.get("type") == "json_invalid":  # loc is ("body", byte offset): the body is what is broken
        return "body"
    parts = [str(p) for p in error.get("loc", ()) if p not in ("body",)]
    return ".".join(parts) or "body"


def key_owner(key: str | None) -> str | None:
    """Who owns a plan job: a digest of the caller's API key (None with auth off). The key itself is not kept."""
    return None if key is None else hashlib.sha256(key.encode()).hexdigest()


def create_app(settings: Settings | None = None, backend: BatchBackend | None = None) -> FastAPI:
    settings = settings or Settings.from_env()
    svc = Service(settings, backend)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        import torch

        torch.set_num_threads(max(1, settings.torch_threads))
        if settings.session_log_dir is not None:
            svc.sessions = SessionLogManager(
                settings.session_log_dir,
                idle_close_s=settings.session_idle_close_s,
                max_open=settings.session_max_open,
                max_files=settings.session_max_files,
                max_bytes=settings.session_max_bytes,
                max_age_s=settings.session_max_age_s,
                max_file_bytes=settings.session_max_file_bytes,
            )
        await svc.backend.start()
        try:  # load the default model now so /readyz means "ready to predict"
            await anyio.to_thread.run_sync(svc.registry.get, None)
        except Exception as e:  # noqa: BLE001 - reported by /readyz
            svc.load_error = str(e)
        idle = asyncio.create_task(svc.close_idle_sessions(), name="lgbnd-session-idle") if svc.sessions else None
        try:
            yield
        finally:
            await svc.backend.stop()
            svc.plans.shutdown()
            if idle is not None:
                idle.cancel()
            if svc.background:  # plan jobs finishing now still get their result logged
                _, pending = await asyncio.wait(set(svc.background), timeout=2)
                for t in pending:
                    t.cancel()
            if svc.sessions is not None:
                await anyio.to_thread.run_sync(svc.sessions.close_all)

    svc.load_error = None
    app = FastAPI(
        title="L-GBND planning service",
        version="1.0.0",
        description=(
            "Terrain prediction and excavation planning with Localized Graph-Based Neural Dynamics. "
            "SI units, z up, right-handed; every terrain names its frame_id. Arrays travel as base64 of "
            "little-endian bytes (C order) with shape and dtype, or as plain JSON lists (null = NaN). "
            "Heightmap data[iy][ix], rows along y; origin = the grid's min-x, min-y corner."
        ),
        lifespan=lifespan,
        docs_url=None,  # served below from local assets (robots' networks are often offline)
        redoc_url=None,
        openapi_url=None if settings.docs_require_key and settings.api_keys else "/openapi.json",
    )
    app.state.service = svc

    async def auth(
        request: Request,
        key: str | None = Depends(_api_key),
        bearer: HTTPAuthorizationCredentials | None = Depends(_bearer),
    ) -> None:
        given = key or (bearer.credentials if bearer is not None else None)
        if not svc.check_key(given):
            raise HTTPException(401, "authorization: missing or invalid API key", headers={"WWW-Authenticate": "Bearer"})

    # -- errors ------------------------------------------------------------------
    async def _logged(request: Request, resp: JSONResponse) -> JSONResponse:
        """Error answers of the logged routes go to the session log too (not 401s: no unauthenticated
        writes to disk) and carry the session id, unless the session id itself is the error."""
        path = getattr(request.scope.get("route"), "path", None) or request.url.path
        endpoint = LOGGED_ROUTES.get((request.method, path))
        if endpoint is None or resp.status_code == 401 or not svc.check_key(_given_key(request)):
            return resp  # (a malformed body fails before the auth dependency runs: check the key here)
        try:
            sid = svc.session_id(request)
        except RequestError:
            return resp
        resp.headers[SESSION_HEADER] = sid
        await svc.log_exchange(request, endpoint, resp.body, resp.status_code)
        return resp

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg")), "type": str(e.get("type"))} for e in exc.errors()]
        first = exc.errors()[0] if exc.errors() else {}
        field = _field(first)
        return await _logged(request, _err(422, "validation_error", f"{field}: {first.get('msg', 'invalid request')}", field,
                                           detail=errors))  # fmt: skip

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = str(exc.detail)
        head = detail.split(":", 1)[0]  # our messages start with the field ("job_id: no plan job ...")
        field = head if ":" in detail and " " not in head.strip() else DEFAULT_FIELD.get(exc.status_code, "body")
        codes = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 408: "timeout",
                 413: "body_too_large", 504: "timeout"}
        return await _logged(request, _err(exc.status_code, codes.get(exc.status_code, "http_error"), detail, field,
                                           headers=exc.headers))  # fmt: skip

    @app.exception_handler(RequestError)
    async def _request_error(request: Request, exc: RequestError):
        return await _logged(request, _err(exc.status, "invalid_request", str(exc), exc.field))

    @app.exception_handler(UnknownModel)
    async def _unknown_model(request: Request, exc: UnknownModel):
        return await _logged(request, _err(404, "unknown_model", str(exc), "model"))

    @app.exception_handler(QueueFull)
    async def _queue_full(request: Request, exc: QueueFull):
        code = "unavailable" if isinstance(exc, BackendUnavailable) else "queue_full"
        return await _logged(request, _err(503, code, str(exc), None, headers={"Retry-After": str(exc.retry_after)}))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        return await _logged(request, _err(500, "internal_error", f"internal error: {type(exc).__name__}: {exc}"))

    # -- docs: Swagger UI from the installed swagger-ui-bundle, so /docs works offline ----------
    docs_deps = [Depends(auth)] if settings.docs_require_key else []
    if app.openapi_url is None:  # docs_require_key with auth on: the schema needs the key too

        @app.get("/openapi.json", include_in_schema=False, dependencies=docs_deps)
        async def openapi_json():
            return JSONResponse(app.openapi())

    from fastapi.openapi.docs import get_swagger_ui_html
    from fastapi.staticfiles import StaticFiles
    from swagger_ui_bundle import swagger_ui_path

    app.mount("/docs/assets", StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False, dependencies=docs_deps)
    async def docs():
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=app.title + " - docs",
            swagger_js_url="/docs/assets/swagger-ui-bundle.js",
            swagger_css_url="/docs/assets/swagger-ui.css",
            swagger_favicon_url="/docs/assets/favicon-32x32.png",
        )

    # -- health / metrics ------------------------------------------------------------
    @app.get("/healthz", tags=["ops"])
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"], responses={503: {"model": ErrorBody}})
    async def readyz():
        if svc.load_error is not None:
            return _err(503, "not_ready", f"default model failed to load: {svc.load_error}")
        if not svc.backend.ready:
            return _err(503, "not_ready", svc.backend.not_ready_reason(), headers={"Retry-After": str(settings.retry_after_s)},
                        queue_backend=svc.backend.name, **svc.backend.describe())  # fmt: skip
        return {"status": "ready", "model": svc.registry.default, "queue_depth": svc.backend.depth(),
                "queue_backend": svc.backend.name, **svc.backend.describe()}  # fmt: skip

    @app.get("/metrics", tags=["ops"], response_class=PlainTextResponse)
    async def metrics():
        svc.metrics.queue_depth.set(svc.backend.depth())
        svc.metrics.plans_active.set(svc.plans.active())
        return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    # -- v1 ----------------------------------------------------------------------
    v1 = dict(dependencies=[Depends(auth)], responses=ERRORS)

    @app.get("/v1/models", response_model=ModelsResponse, tags=["models"], **v1)
    async def models():
        infos = [await anyio.to_thread.run_sync(svc.registry.info, n) for n in svc.registry.names()]
        return ModelsResponse(models=[ModelInfo(**i) for i in infos])

    @app.get("/v1/families", tags=["models"], **v1)
    async def families() -> dict:
        return {
            f: [{"name": s.name, "unit": s.unit, "low": s.low, "high": s.high, "doc": s.doc} for s in specs]
            for f, specs in FAMILIES.items()
        }

    async def _wait(request: Request, ticket, timeout: float, status: int):
        end = time.monotonic() + timeout
        while True:
            done, _ = await asyncio.wait({ticket.future}, timeout=DISCONNECT_POLL_S)
            if done:
                return ticket.future.result()
            if await request.is_disconnected():
                ticket.cancel()
                raise HTTPException(499, "client disconnected")
            if time.monotonic() > end:
                ticket.cancel()
                svc.metrics.dropped("timeout")
                raise HTTPException(status, f"timeout_s: the prediction did not finish within {timeout:g} s")

    @app.post("/v1/predict", response_model=PredictResponse, tags=["predict"], **v1)
    async def predict(req: PredictRequest, request: Request, _sid: str | None = Depends(_session_header)):
        """Predict the terrain after a trajectory (family + parameters) or an explicit pose sequence."""
        sid = svc.session_id(request)
        name = svc.registry.resolve(req.model)
        model = await anyio.to_thread.run_sync(svc.registry.get, name)
        job = await anyio.to_thread.run_sync(prepare_predict, req, name, model, settings)
        timeout = min(req.timeout_s or settings.request_timeout_s, settings.request_timeout_s)
        # the caller's own deadline expiring is a 408; the server's limit expiring is a 504
        status = 408 if req.timeout_s is not None and req.timeout_s <= settings.request_timeout_s else 504
        ticket = svc.backend.submit(name, job, job.cost, timeout)
        try:
            outcome = await _wait(request, ticket, timeout, status)
        except TimeoutError:
            raise HTTPException(status, "timeout_s: the request timed out in the queue") from None
        except (RequestError, HTTPException):
            raise
        except ValueError as e:
            raise RequestError("body", str(e)) from None

        def render() -> bytes:
            return predict_response(job, outcome, time.perf_counter()).model_dump_json().encode()

        data = await anyio.to_thread.run_sync(render)
        await svc.log_exchange(request, "predict", data, 200)
        return Response(data, media_type="application/json", headers={SESSION_HEADER: sid})

    async def _start_plan(req: PlanRequest, request: Request):
        name = svc.registry.resolve(req.model)
        model = await anyio.to_thread.run_sync(svc.registry.get, name)
        spec = await anyio.to_thread.run_sync(prepare_plan, req, name, model, settings)
        return svc.plans.submit(spec, owner=key_owner(_given_key(request)) if svc.keys else None)

    def _plan_answer(job) -> tuple[bytes, int]:
        if job.state == "done":
            return job.result.model_dump_json().encode(), 200
        if job.state == "cancelled":
            return _err(409, "cancelled", job.error or "the plan was cancelled").body, 409
        return _err(job.error_status, "plan_failed", job.error or "plan failed", job.error_field).body, job.error_status

    @app.post("/v1/plan", response_model=PlanResult, tags=["plan"], **v1)
    async def plan(req: PlanRequest, request: Request, _sid: str | None = Depends(_session_header)):
        """Plan the next trajectory (MPPI within ``budget_s``) and wait for the result."""
        sid = svc.session_id(request)
        job = await _start_plan(req, request)
        waiter = asyncio.ensure_future(svc.plans.wait(job))
        try:
            while not waiter.done():
                await asyncio.wait({waiter}, timeout=DISCONNECT_POLL_S * 4)
                if not waiter.done() and await request.is_disconnected():
                    svc.plans.cancel(job.id, job.owner)
                    raise HTTPException(499, "client disconnected")
        finally:
            if not waiter.done():
                waiter.cancel()
        data, status = _plan_answer(job)
        await svc.log_exchange(request, "plan", data, status, request_id=job.id)
        return Response(data, status_code=status, media_type="application/json", headers={SESSION_HEADER: sid})

    @app.post("/v1/plan/jobs", response_model=PlanJob, status_code=202, tags=["plan"], **v1)
    async def plan_job(req: PlanRequest, request: Request, _sid: str | None = Depends(_session_header)):
        """Start a plan job; poll ``GET /v1/plan/jobs/{id}`` for progress and the result.

        The session log gets the job's final answer (result or error), logged when it finishes."""
        sid = svc.session_id(request)
        job = await _start_plan(req, request)
        if svc.sessions is not None:
            body = _raw_body(request)

            async def log_when_finished() -> None:
                await svc.plans.wait(job)
                data, status = _plan_answer(job)
                await svc.log_exchange(request, "plan_job", data, status, request_id=job.id, body=body)

            task = asyncio.create_task(log_when_finished(), name=f"lgbnd-plan-log-{job.id}")
            svc.background.add(task)
            task.add_done_callback(svc.background.discard)
        return JSONResponse(json.loads(job.view().model_dump_json()), status_code=202, headers={SESSION_HEADER: sid})

    def _owner(request: Request) -> str | None:
        return key_owner(_given_key(request)) if svc.keys else None

    job_id_path = Path(pattern=r"^[0-9a-f]{32}$", description="job id from POST /v1/plan/jobs")

    @app.get("/v1/plan/jobs/{job_id}", response_model=PlanJob, tags=["plan"], **v1)
    async def get_plan_job(request: Request, job_id: str = job_id_path):
        job = svc.plans.get(job_id, _owner(request))
        if job is None:
            raise HTTPException(404, f"job_id: no plan job {job_id!r}")
        if job.state == "running":
            job.progress.elapsed_s = time.time() - job.started_at
        return Response(job.view().model_dump_json().encode(), media_type="application/json")

    @app.delete("/v1/plan/jobs/{job_id}", response_model=PlanJob, tags=["plan"], **v1)
    async def cancel_plan_job(request: Request, job_id: str = job_id_path):
        job = svc.plans.cancel(job_id, _owner(request))
        if job is None:
            raise HTTPException(404, f"job_id: no plan job {job_id!r}")
        return Response(job.view().model_dump_json().encode(), media_type="application/json")

    app.add_middleware(_BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(_Metrics, metrics=svc.metrics)
    return app
