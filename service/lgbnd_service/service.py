"""What an app instance holds (``Service``): settings, models' metadata, the batching backend, plan
jobs, session logs, metrics; and the request helpers around it (API keys, session ids)."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging

import anyio
from fastapi import Request

from lgbnd_client.wire import SESSION_HEADER
from lgbnd_service.batching import BackendUnavailable, BatchBackend, InProcessBatcher
from lgbnd_service.config import Settings
from lgbnd_service.engine import RequestError
from lgbnd_service.metrics import Metrics
from lgbnd_service.models import ModelMeta, ModelRegistry
from lgbnd_service.plans import PlanManager
from lgbnd_service.redis_queue.backend import RedisStreamsBackend
from lgbnd_service.runner import ModelRunner
from lgbnd_service.session_log import ANONYMOUS_PREFIX, SessionLogError, SessionLogManager, anonymous_session_id, check_session_id

log = logging.getLogger("lgbnd.service")


class Service:
    """Everything an app instance holds: settings, models, batcher, plan jobs, metrics."""

    def __init__(self, settings: Settings, backend: BatchBackend | None = None):
        self.settings = settings
        self.metrics = Metrics()
        self.in_process = backend is None and settings.queue_backend == "inprocess"  # models load in this process
        # where this process's models run (/readyz says): resolved before anything loads, so CUDA asked for and
        # missing refuses the start in one line; None where the models run elsewhere (Redis workers)
        self.device, self.device_info = None, None
        if self.in_process:
            from lgbnd.model.machine import DEVICE_ENV, check_shards, describe_device, resolve_device

            self.device = resolve_device(settings.device, DEVICE_ENV)
            if settings.plan_shards > 1 and self.device.type != "cpu":  # shards are CPU processes
                raise ValueError(f"LGBND_PLAN_SHARDS={settings.plan_shards} splits plans over CPU processes: give 1 "
                                 f"with {DEVICE_ENV}={settings.device}")
            check_shards(settings.plan_shards, "LGBND_PLAN_SHARDS")
            self.device_info = describe_device(self.device)
        self.registry = ModelRegistry(settings.models_dir, settings.default_model, settings.allow_random_init,
                                      remote_meta=None if self.in_process else self._worker_meta,
                                      device=self.device or "cpu")
        self.backend = backend or self._make_backend(settings)
        self.plans = PlanManager(self.backend, settings, self.metrics)
        self.load_error: str | None = None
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
            ModelRunner(self.registry, plan_shards=settings.plan_shards),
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
            anonymous = anonymous_session_id(given_key(request), request.client.host if request.client else None)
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
                           body: bytes | None = None) -> None:
        """Write one request / response pair to the session's MCAP file (off the event loop).
        ``response``: the JSON bytes sent, or a decoded body. A failing log never fails the request."""
        if self.sessions is None:
            return
        sid = getattr(request.state, "session_id", None)
        if sid is None:
            return
        raw = body if body is not None else raw_body(request)
        sessions = self.sessions

        def write() -> None:
            resp = json.loads(response) if isinstance(response, (bytes, bytearray, str)) else response
            sessions.get(sid).log_exchange(endpoint, decode_body(raw), resp, status, request_id=request_id)

        try:
            await anyio.to_thread.run_sync(write)
        except Exception as e:  # noqa: BLE001 - logged and counted, the answer still goes out
            self.metrics.session_log_errors.inc()
            log.warning("session log %s: could not log a %s exchange: %s: %s", sid, endpoint, type(e).__name__, e)

    async def log_outcome(self, session_id: str, outcome: dict, observed, terrain: dict | None) -> None:
        """Write a reported plan outcome and the observed terrain to the session's MCAP file (off the event
        loop); like ``log_exchange``, a failing log is counted and never fails the answer."""
        if self.sessions is None:
            return
        sessions = self.sessions
        try:
            await anyio.to_thread.run_sync(lambda: sessions.get(session_id).log_outcome(outcome, observed, terrain))
        except Exception as e:  # noqa: BLE001 - logged and counted, the answer still goes out
            self.metrics.session_log_errors.inc()
            log.warning("session log %s: could not log an outcome: %s: %s", session_id, type(e).__name__, e)

    async def close_idle_sessions(self) -> None:
        every = max(0.5, min(30.0, self.settings.session_idle_close_s / 4))
        while True:
            await asyncio.sleep(every)
            if self.sessions is not None:
                try:
                    await anyio.to_thread.run_sync(self.sessions.close_idle)
                except Exception as e:  # noqa: BLE001
                    log.warning("session logs: close_idle failed: %s", e)

    def _worker_meta(self, name: str) -> ModelMeta | None:
        """Metadata of a model without config.json (random init), as a worker published it."""
        published = getattr(self.backend, "model_meta", lambda n: None)(name)
        if published is None:
            return None
        return ModelMeta(name, int(published["history"]), published["reach"], float(published["fill_density"]),
                         dict(published.get("config") or {}))

    def startup(self) -> None:
        """Ready the default model: load it here (in-process), or read its metadata (the workers load it)."""
        try:
            if self.in_process:
                import torch

                torch.set_num_threads(max(1, self.settings.torch_threads))
                self.registry.get(None)
                if self.settings.plan_shards > 1:
                    self.backend.runner.prepare_plans(None)
            else:
                self.registry.meta(None)
        except BackendUnavailable:  # random init: its metadata comes with the first worker's heartbeat
            pass
        except Exception as e:  # noqa: BLE001 - reported by /readyz
            self.load_error = str(e)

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


def raw_body(request: Request) -> bytes | None:
    """The request body if it was read (the endpoint's parse caches it)."""
    raw = getattr(request.state, "raw_body", None)
    return raw if raw is not None else getattr(request, "_body", None)


def given_key(request: Request) -> str | None:
    key = request.headers.get("X-API-Key")
    if key:
        return key
    scheme, _, token = request.headers.get("Authorization", "").partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def decode_body(raw: bytes | None) -> dict:
    if raw is None:
        return {}
    try:
        body = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        return {"unparsed_body": raw[:4096].decode("utf-8", "replace")}
    return body if isinstance(body, dict) else {"unparsed_body": body}


def key_owner(key: str | None) -> str | None:
    """Who owns a plan job: a digest of the caller's API key (None with auth off). The key itself is not kept."""
    return None if key is None else hashlib.sha256(key.encode()).hexdigest()
