"""The FastAPI app: ``create_app(settings)`` assembles the service, its routers and middleware.

Endpoints (OpenAPI at ``/openapi.json``, docs at ``/docs``), one router module each:

* ``routes.predict``  ``POST /v1/predict`` terrain + trajectory (or explicit poses) -> predicted terrain
* ``routes.plan``     ``POST /v1/plan`` plan and wait; ``POST /v1/plan/jobs`` start a plan job,
  ``GET /v1/plan/jobs/{id}`` progress / result, ``DELETE /v1/plan/jobs/{id}`` cancel
* ``routes.sessions`` ``POST /v1/sessions/{id}/outcome`` the terrain observed after a plan -> its outcome
* ``routes.ops``      ``GET /v1/models``, ``GET /v1/families``, ``GET /healthz``, ``GET /readyz``, ``GET /metrics``

Every model call (predict batches and plans) goes to the ``BatchBackend``: the in-process batcher
(default) or, with ``queue_backend="redis"``, the Redis Streams queue served by ``lgbnd worker``
processes; then this process never imports torch. With ``session_log_dir`` set, every predict /
plan exchange (errors included) is written to the MCAP file of its session: the client's
``X-Session-Id`` header, or a generated id, echoed back in the response's ``X-Session-Id``.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager

import anyio
from fastapi import Depends, FastAPI
from fastapi.responses import JSONResponse

from lgbnd_service.batching import BatchBackend
from lgbnd_service.config import Settings
from lgbnd_service.dependencies import require_key
from lgbnd_service.errors import install_error_handlers
from lgbnd_service.middleware import BodyLimit, RequestMetrics
from lgbnd_service.models import RANDOM_INIT, UNTRAINED_HEADER
from lgbnd_service.routes import ops, plan, predict, sessions
from lgbnd_service.service import Service, key_owner  # noqa: F401 (key_owner: re-exported)
from lgbnd_service.session_log import SessionLogManager

DESCRIPTION = (
    "Terrain prediction and excavation planning with Localized Graph-Based Neural Dynamics. "
    "SI units, z up, right-handed; every terrain names its frame_id. Arrays travel as base64 of "
    "little-endian bytes (C order) with shape and dtype, or as plain JSON lists (null = NaN). "
    "Heightmap data[iy][ix], rows along y; origin = the grid's min-x, min-y corner. Particle "
    "positions are float32 unless output.cloud_dtype asks for float64 (survey-grid coordinates)."
)


class UntrainedNotice:
    """ASGI middleware: every response of a service serving random weights (allow_random_init) carries
    the ``X-LGBND-Untrained`` header, errors and /readyz included, so no client takes them for a model."""

    NOTE = (f"model {RANDOM_INIT!r} has random, untrained weights (allow_random_init: no checkpoint in models_dir); "
            "its predictions and plans say nothing about real terrain").encode()

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_noted(message):
            if message["type"] == "http.response.start":
                headers = [*message.get("headers", []), (UNTRAINED_HEADER.lower().encode(), self.NOTE)]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_noted)


@asynccontextmanager
async def lifespan(app: FastAPI):
    svc: Service = app.state.service
    settings = svc.settings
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
    await anyio.to_thread.run_sync(svc.startup)  # so /readyz means "ready to predict"
    idle = asyncio.create_task(svc.close_idle_sessions(), name="lgbnd-session-idle") if svc.sessions else None
    try:
        yield
    finally:
        svc.plans.shutdown()
        await svc.backend.stop()
        if idle is not None:
            idle.cancel()
        if svc.background:  # plan jobs finishing now still get their result logged
            _, pending = await asyncio.wait(set(svc.background), timeout=2)
            for t in pending:
                t.cancel()
        if svc.sessions is not None:
            await anyio.to_thread.run_sync(svc.sessions.close_all)


def mount_docs(app: FastAPI, require_auth: bool) -> None:
    """Swagger UI from the installed swagger-ui-bundle, so /docs works offline."""
    from fastapi.openapi.docs import get_swagger_ui_html
    from fastapi.staticfiles import StaticFiles
    from swagger_ui_bundle import swagger_ui_path

    deps = [Depends(require_key)] if require_auth else []
    if app.openapi_url is None:  # docs_require_key with auth on: the schema needs the key too

        @app.get("/openapi.json", include_in_schema=False, dependencies=deps)
        async def openapi_json():
            return JSONResponse(app.openapi())

    app.mount("/docs/assets", StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False, dependencies=deps)
    async def docs():
        return get_swagger_ui_html(openapi_url="/openapi.json", title=app.title + " - docs",
                                   swagger_js_url="/docs/assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs/assets/swagger-ui.css",
                                   swagger_favicon_url="/docs/assets/favicon-32x32.png")


def create_app(settings: Settings | None = None, backend: BatchBackend | None = None) -> FastAPI:
    """The app; a ``models_dir`` that is missing or holds no checkpoint raises ``NoCheckpoint`` (naming it)
    here, before anything serves, unless ``settings.allow_random_init``."""
    settings = settings or Settings.from_env()
    app = FastAPI(
        title="L-GBND planning service",
        version="1.0.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served by mount_docs from local assets (robots' networks are often offline)
        redoc_url=None,
        openapi_url=None if settings.docs_require_key and settings.api_keys else "/openapi.json",
    )
    app.state.service = Service(settings, backend)
    install_error_handlers(app)
    mount_docs(app, settings.docs_require_key)
    for router in (ops.router, ops.catalogue, predict.router, plan.router, sessions.router):
        app.include_router(router)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestMetrics, metrics=app.state.service.metrics)
    if app.state.service.registry.untrained:  # outermost: on every response
        app.add_middleware(UntrainedNotice)
    return app
