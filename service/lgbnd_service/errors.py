"""The error envelope (``ErrorBody``: error, message, field) and the app's exception handlers.

``field`` always names what the error is about: a request field, ``header`` / ``body`` / ``path``
for the framing, ``queue`` for a full queue and ``queue_backend`` for an unreachable one (both 503
with Retry-After and ``retry_after_s``), ``model`` for a model that failed to load.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lgbnd_client.wire import SESSION_HEADER
from lgbnd_client.wire import ErrorBody
from lgbnd_service.batching import BackendUnavailable, QueueFull
from lgbnd_service.engine import RequestError
from lgbnd_service.models import UnknownModel

ERRORS = {
    401: {"model": ErrorBody, "description": "missing or wrong API key"},
    404: {"model": ErrorBody, "description": "unknown model or job"},
    413: {"model": ErrorBody, "description": "request body too large"},
    503: {"model": ErrorBody, "description": "queue full or job queue unavailable (see Retry-After), or not ready"},
    408: {"model": ErrorBody, "description": "the request's own timeout_s expired"},
    504: {"model": ErrorBody, "description": "the server's request timeout expired"},
}
# what an error without a named field is about: the URL, the framing, or the body
DEFAULT_FIELD = {400: "body", 401: "header", 404: "path", 405: "path", 408: "timeout_s", 411: "header", 413: "body",
                 415: "header", 422: "body", 499: "body", 500: "server", 503: "queue", 504: "timeout_s"}
HTTP_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 408: "timeout",
              413: "body_too_large", 504: "timeout"}
# routes whose exchanges go to the session log -> the endpoint name in the log's topics
LOGGED_ROUTES = {("POST", "/v1/predict"): "predict", ("POST", "/v1/plan"): "plan", ("POST", "/v1/plan/jobs"): "plan_job"}


def error_response(status: int, error: str, message: str, field: str | None = None, headers=None, **extra) -> JSONResponse:
    field = field or DEFAULT_FIELD.get(status, "body")
    return JSONResponse({"error": error, "message": message, "field": field, **extra}, status_code=status, headers=headers)


def unavailable(exc: QueueFull) -> JSONResponse:
    """503 for a full (``queue``) or unreachable (``queue_backend``) job queue."""
    code, field = ("unavailable", "queue_backend") if isinstance(exc, BackendUnavailable) else ("queue_full", "queue")
    return error_response(503, code, str(exc), field, headers={"Retry-After": str(exc.retry_after)},
                          retry_after_s=exc.retry_after)


def _validation_field(error: dict) -> str:
    if error.get("type") == "json_invalid":  # loc is ("body", byte offset): the body is what is broken
        return "body"
    parts = [str(p) for p in error.get("loc", ()) if p not in ("body",)]
    return ".".join(parts) or "body"


async def _logged(request: Request, resp: JSONResponse) -> JSONResponse:
    """Error answers of the logged routes go to the session log too (not 401s: no unauthenticated
    writes to disk) and carry the session id, unless the session id itself is the error."""
    from lgbnd_service.service import given_key

    svc = request.app.state.service
    path = getattr(request.scope.get("route"), "path", None) or request.url.path
    endpoint = LOGGED_ROUTES.get((request.method, path))
    if endpoint is None or resp.status_code == 401 or not svc.check_key(given_key(request)):
        return resp  # (a malformed body fails before the auth dependency runs: check the key here)
    try:
        sid = svc.session_id(request)
    except RequestError:
        return resp
    resp.headers[SESSION_HEADER] = sid
    await svc.log_exchange(request, endpoint, resp.body, resp.status_code)
    return resp


async def on_validation_error(request: Request, exc: RequestValidationError):
    errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg")), "type": str(e.get("type"))}
              for e in exc.errors()]
    first = exc.errors()[0] if exc.errors() else {}
    field = _validation_field(first)
    msg = f"{field}: {first.get('msg', 'invalid request')}"
    return await _logged(request, error_response(422, "validation_error", msg, field, detail=errors))


async def on_http_error(request: Request, exc: StarletteHTTPException):
    detail = str(exc.detail)
    head = detail.split(":", 1)[0]  # our messages start with the field ("job_id: no plan job ...")
    field = head if ":" in detail and " " not in head.strip() else None
    code = HTTP_CODES.get(exc.status_code, "http_error")
    return await _logged(request, error_response(exc.status_code, code, detail, field, headers=exc.headers))


async def on_request_error(request: Request, exc: RequestError):
    return await _logged(request, error_response(exc.status, "invalid_request", str(exc), exc.field))


async def on_unknown_model(request: Request, exc: UnknownModel):
    return await _logged(request, error_response(404, "unknown_model", str(exc), "model"))


async def on_queue_full(request: Request, exc: QueueFull):
    return await _logged(request, unavailable(exc))


async def on_internal_error(request: Request, exc: Exception):
    return await _logged(request, error_response(500, "internal_error", f"internal error: {type(exc).__name__}: {exc}"))


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestError, on_request_error)
    app.add_exception_handler(UnknownModel, on_unknown_model)
    app.add_exception_handler(QueueFull, on_queue_full)
    app.add_exception_handler(Exception, on_internal_error)
