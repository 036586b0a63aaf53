"""ASGI middleware of the app: the body-size limit and request metrics."""

from __future__ import annotations

import time

from fastapi import HTTPException

from lgbnd_service.errors import error_response
from lgbnd_service.metrics import Metrics


class BodyLimit:
    """Refuse bodies over ``max_bytes`` (by Content-Length or while streaming)."""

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
                    return await error_response(413, "body_too_large", msg, "body")(scope, receive, send)
                if n < 0:
                    return await error_response(400, "bad_request", "Content-Length: not a non-negative integer",
                                                "header")(scope, receive, send)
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


class RequestMetrics:
    """Request counts and latencies by route template."""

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
