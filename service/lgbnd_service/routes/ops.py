"""Operations and catalogue: ``/healthz``, ``/readyz``, ``/metrics``, ``/v1/models``, ``/v1/families``."""

from __future__ import annotations

import anyio
from fastapi import APIRouter, Depends
from fastapi.responses import PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from lgbnd_client.wire import ErrorBody, ModelInfo, ModelsResponse
from lgbnd_service.dependencies import ServiceDep, require_key
from lgbnd_service.errors import ERRORS, error_response
from lgbnd_types import FAMILIES

router = APIRouter(tags=["ops"])
catalogue = APIRouter(prefix="/v1", dependencies=[Depends(require_key)], responses=ERRORS, tags=["models"])


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"model": ErrorBody}})
async def readyz(svc: ServiceDep):
    if svc.load_error is not None:
        return error_response(503, "not_ready", f"default model failed to load: {svc.load_error}", "model")
    backend = svc.backend
    if not backend.ready:
        return error_response(503, "not_ready", backend.not_ready_reason(), "queue_backend",
                              headers={"Retry-After": str(svc.settings.retry_after_s)},
                              retry_after_s=svc.settings.retry_after_s, queue_backend=backend.name,
                              **backend.describe())
    # the device: this process's (in-process backend), or each live worker's (backend.describe(): "devices")
    return {"status": "ready", "model": svc.registry.default, "queue_depth": backend.depth(),
            "queue_backend": backend.name, **(svc.device_info or {}), **backend.describe()}


@router.get("/metrics", response_class=PlainTextResponse)
async def metrics(svc: ServiceDep):
    svc.metrics.queue_depth.set(svc.backend.depth())
    svc.metrics.plans_active.set(svc.plans.active())
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@catalogue.get("/models", response_model=ModelsResponse)
async def models(svc: ServiceDep):
    infos = [await anyio.to_thread.run_sync(svc.registry.info, n) for n in svc.registry.names()]
    return ModelsResponse(models=[ModelInfo(**i) for i in infos])


@catalogue.get("/families")
async def families() -> dict:
    return {
        f: [{"name": s.name, "unit": s.unit, "low": s.low, "high": s.high, "doc": s.doc} for s in specs]
        for f, specs in FAMILIES.items()
    }
