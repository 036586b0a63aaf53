"""The endpoints' dependencies, as ``Annotated`` aliases (FastAPI's layout): the service, the API-key
check, the session header, the plan job's owner and id, a session id in a path."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, HTTPException, Path, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from lgbnd_client.wire import SESSION_HEADER
from lgbnd_service.service import Service, given_key, key_owner
from lgbnd_service.session_log import SESSION_PATTERN

_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key (when the server has keys)")
_bearer = HTTPBearer(auto_error=False, description="API key as a bearer token")


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def require_key(
    svc: ServiceDep,
    key: Annotated[str | None, Depends(_api_key)],
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    given = key or (bearer.credentials if bearer is not None else None)
    if not svc.check_key(given):
        raise HTTPException(401, "authorization: missing or invalid API key", headers={"WWW-Authenticate": "Bearer"})


def job_owner(request: Request, svc: ServiceDep) -> str | None:
    """Who owns a plan job: a digest of the caller's API key (None with auth off)."""
    return key_owner(given_key(request)) if svc.keys else None


SessionHeader = Annotated[str | None, Header(
    alias=SESSION_HEADER,
    description="session to log this exchange to (MCAP file per session); letters, digits, '.', '_', '-'; "
    "at most 128 characters. Without it the server starts a new session; the id is returned in X-Session-Id")]
Owner = Annotated[str | None, Depends(job_owner)]
JobId = Annotated[str, Path(pattern=r"^[0-9a-f]{32}$", description="job id from POST /v1/plan/jobs")]
SessionId = Annotated[str, Path(pattern=SESSION_PATTERN.pattern, description="the session a plan was answered in "
                                "(the X-Session-Id of its request, or the id the server returned in that header)")]
