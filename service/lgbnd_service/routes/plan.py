"""Plans: ``POST /v1/plan`` (plan and wait), ``POST /v1/plan/jobs`` (start a job),
``GET /v1/plan/jobs/{id}`` (live progress / result), ``DELETE /v1/plan/jobs/{id}`` (cancel)."""

from __future__ import annotations

import asyncio
import json

import anyio
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse, Response

from lgbnd_client.wire import PLAN_ID_HEADER, SESSION_HEADER
from lgbnd_client.wire import PlanJob, PlanRequest, PlanResult
from lgbnd_service.dependencies import JobId, Owner, ServiceDep, SessionHeader, require_key
from lgbnd_service.errors import ERRORS, error_response
from lgbnd_service.plans import PlanJobState, prepare_plan
from lgbnd_service.routes.predict import DISCONNECT_POLL_S
from lgbnd_service.service import raw_body

router = APIRouter(prefix="/v1/plan", dependencies=[Depends(require_key)], responses=ERRORS, tags=["plan"])


async def start_plan(svc, req: PlanRequest, owner: str | None, session_id: str) -> PlanJobState:
    name = svc.registry.resolve(req.model)
    meta = await anyio.to_thread.run_sync(svc.registry.meta, name)
    spec = await anyio.to_thread.run_sync(prepare_plan, req, name, meta, svc.settings)
    return svc.plans.submit(spec, owner=owner, session_id=session_id)


def plan_answer(job: PlanJobState) -> tuple[bytes, int]:
    if job.state == "done":
        return job.result.model_dump_json().encode(), 200
    if job.state == "cancelled":
        return error_response(409, "cancelled", job.error or "the plan was cancelled", "job_id").body, 409
    field = job.error_field or ("queue_backend" if job.error_status in (503, 504) else "server")
    return error_response(job.error_status, "plan_failed", job.error or "plan failed", field).body, job.error_status


@router.post("", response_model=PlanResult, responses={200: {"headers": {PLAN_ID_HEADER: {
    "description": "the plan's id: quote it in POST /v1/sessions/{session_id}/outcome", "schema": {"type": "string"}}}}})
async def plan(req: PlanRequest, request: Request, svc: ServiceDep, owner: Owner, _sid: SessionHeader = None):
    """Plan the next trajectory (MPPI within ``budget_s``) and wait for the result."""
    sid = svc.session_id(request)
    job = await start_plan(svc, req, owner, sid)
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
    data, status = plan_answer(job)
    await svc.log_exchange(request, "plan", data, status, request_id=job.id)
    # the plan's id (its request id in the session log): an outcome report quotes it
    return Response(data, status_code=status, media_type="application/json",
                    headers={SESSION_HEADER: sid, PLAN_ID_HEADER: job.id})


@router.post("/jobs", response_model=PlanJob, status_code=202)
async def plan_job(req: PlanRequest, request: Request, svc: ServiceDep, owner: Owner, _sid: SessionHeader = None):
    """Start a plan job; poll ``GET /v1/plan/jobs/{id}`` for progress and the result.

    The session log gets the job's final answer (result or error), logged when it finishes."""
    sid = svc.session_id(request)
    job = await start_plan(svc, req, owner, sid)
    if svc.sessions is not None:
        body = raw_body(request)

        async def log_when_finished() -> None:
            await svc.plans.wait(job)
            data, status = plan_answer(job)
            await svc.log_exchange(request, "plan_job", data, status, request_id=job.id, body=body)

        task = asyncio.create_task(log_when_finished(), name=f"lgbnd-plan-log-{job.id}")
        svc.background.add(task)
        task.add_done_callback(svc.background.discard)
    return JSONResponse(json.loads(job.view().model_dump_json()), status_code=202, headers={SESSION_HEADER: sid})


@router.get("/jobs/{job_id}", response_model=PlanJob)
async def get_plan_job(job_id: JobId, svc: ServiceDep, owner: Owner):
    job = svc.plans.get(job_id, owner)
    if job is None:
        raise HTTPException(404, f"job_id: no plan job {job_id!r}")
    return Response(job.view().model_dump_json().encode(), media_type="application/json")


@router.delete("/jobs/{job_id}", response_model=PlanJob)
async def cancel_plan_job(job_id: JobId, svc: ServiceDep, owner: Owner):
    job = svc.plans.cancel(job_id, owner)
    if job is None:
        raise HTTPException(404, f"job_id: no plan job {job_id!r}")
    return Response(job.view().model_dump_json().encode(), media_type="application/json")
