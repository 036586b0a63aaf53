"""Sessions: ``POST /v1/sessions/{session_id}/outcome`` (the terrain observed after executing a plan ->
how the plan's prediction held up). No model runs: the plan's prediction was kept when it was answered."""

from __future__ import annotations

import json

import anyio
from fastapi import APIRouter, Depends
from fastapi.responses import Response

from lgbnd_client.wire import SESSION_HEADER, ErrorBody, OutcomeRequest, OutcomeResult
from lgbnd_service.dependencies import Owner, ServiceDep, SessionId, require_key
from lgbnd_service.errors import ERRORS, error_response
from lgbnd_service.outcomes import AlreadyReported, UnknownPlan, UnknownSession, measure_outcome

router = APIRouter(prefix="/v1/sessions", dependencies=[Depends(require_key)], responses=ERRORS, tags=["sessions"])


@router.post("/{session_id}/outcome", response_model=OutcomeResult, responses={
    404: {"model": ErrorBody, "description": "no such session or plan kept (field session_id / plan_id)"},
    409: {"model": ErrorBody, "description": "the plan's outcome was reported already"}})
async def report_outcome(session_id: SessionId, req: OutcomeRequest, svc: ServiceDep, owner: Owner):
    """After executing an ``improves`` plan of this session: the terrain observed, scored on the plan's cells
    against its prediction (``prediction_error``) and its target (``observed_gain`` next to ``predicted_gain``)."""
    recent = svc.plans.recent
    try:
        plan = recent.claim(session_id, req.plan_id, owner)
    except (UnknownSession, UnknownPlan) as e:
        return error_response(404, "not_found", str(e), "session_id" if isinstance(e, UnknownSession) else "plan_id")
    except AlreadyReported as e:
        return error_response(409, "already_reported", str(e), "plan_id")
    try:
        meta = await anyio.to_thread.run_sync(svc.registry.meta, plan.model)  # its fill density, as a request's
        measured = await anyio.to_thread.run_sync(measure_outcome, plan, req.terrain, svc.settings, meta.fill_density)
    except BaseException:
        recent.release(plan)  # a refused report (e.g. a terrain in another frame) can be sent again
        raise
    result = measured.result
    svc.metrics.outcome(result)
    await svc.log_outcome(session_id, result.model_dump(mode="json"), measured.observed,
                          json.loads(req.terrain.model_dump_json(exclude_none=True)))
    return Response(result.model_dump_json().encode(), media_type="application/json",
                    headers={SESSION_HEADER: session_id})
