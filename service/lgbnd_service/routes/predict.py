"""``POST /v1/predict``: terrain + trajectory (or explicit poses) -> predicted terrain."""

from __future__ import annotations

import asyncio
import time

import anyio
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response

from lgbnd_client.wire import SESSION_HEADER
from lgbnd_client.wire import PredictRequest, PredictResponse
from lgbnd_service.dependencies import ServiceDep, SessionHeader, require_key
from lgbnd_service.engine import RequestError, predict_response, prepare_predict
from lgbnd_service.errors import ERRORS

DISCONNECT_POLL_S = 0.05
router = APIRouter(prefix="/v1", dependencies=[Depends(require_key)], responses=ERRORS)


async def wait_for_ticket(svc, request: Request, ticket, timeout: float, status: int):
    """The ticket's result; cancels it when the client goes away or ``timeout`` passes."""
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


@router.post("/predict", response_model=PredictResponse, tags=["predict"])
async def predict(req: PredictRequest, request: Request, svc: ServiceDep, _sid: SessionHeader = None):
    """Predict the terrain after a trajectory (family + parameters) or an explicit pose sequence."""
    settings = svc.settings
    sid = svc.session_id(request)
    name = svc.registry.resolve(req.model)
    meta = await anyio.to_thread.run_sync(svc.registry.meta, name)
    job = await anyio.to_thread.run_sync(prepare_predict, req, name, meta, settings)
    timeout = min(req.timeout_s or settings.request_timeout_s, settings.request_timeout_s)
    # the caller's own deadline expiring is a 408; the server's limit expiring is a 504
    status = 408 if req.timeout_s is not None and req.timeout_s <= settings.request_timeout_s else 504
    ticket = svc.backend.submit(name, job, job.cost, timeout)
    try:
        outcome = await wait_for_ticket(svc, request, ticket, timeout, status)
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
