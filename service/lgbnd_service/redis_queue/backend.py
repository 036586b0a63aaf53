"""The API side of the Redis Streams job queue: ``RedisStreamsBackend`` (a ``BatchBackend``).

``submit`` / ``submit_plan`` XADD a job to its model's predict / plan stream (see ``keys``); a
reader task resolves the futures from this API's reply stream, and hands plan progress reports
to the job's ``on_progress``. If Redis goes away, ``submit`` raises ``BackendUnavailable`` (a
``QueueFull``, so the API answers 503 with Retry-After); accepted jobs keep waiting until their
deadline and are re-sent when Redis comes back without them (a restarted Redis has a new
``run_id``). This module never imports torch: model metadata the workers publish in their
heartbeats (``model_meta``) covers models without a config.json.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable

from lgbnd.model.machine import device_label
from lgbnd_service import jobcodec
from lgbnd_service.batching import BackendUnavailable, BatchBackend, Hooks, QueueFull, Ticket
from lgbnd_service.redis_queue.keys import Keys, is_connection_error, to_local_clock


@dataclass
class _Outstanding:
    ticket: Ticket
    job_id: str
    fields: dict
    stream: str
    sent_run_id: str | None = None  # the Redis run the job was XADDed to (None: not yet sent)


class RedisStreamsBackend(BatchBackend):
    """``BatchBackend`` over Redis Streams. Create and ``await start()`` inside the event loop.

    ``required_models``: ``ready`` is True only while a live worker holds each of them (empty:
    while any worker is alive). ``clock_fields``: float attributes of results holding a
    ``time.perf_counter()`` stamp of the worker, rebased onto this process's clock.
    """

    def __init__(
        self,
        url: str = "redis://127.0.0.1:6379/0",
        prefix: str = "lgbnd",
        required_models: tuple[str, ...] | list[str] = (),
        queue_size: int = 256,
        max_stream_len: int = 10_000,
        retry_after_s: int = 1,
        result_ttl_s: int = 300,
        refresh_s: float = 0.5,
        hooks: Hooks | None = None,
        clock_fields: tuple[str, ...] = ("started",),
        check_workers: bool = True,
        client=None,
    ):
        self.url = url
        self.keys = Keys(prefix)
        self.required_models = tuple(required_models)
        self.queue_size = int(queue_size)
        self.max_stream_len = int(max_stream_len)
        self.retry_after_s = retry_after_s
        self.result_ttl_s = int(result_ttl_s)
        self.refresh_s = refresh_s
        self.hooks = hooks or Hooks()
        self.clock_fields = tuple(clock_fields)
        self.check_workers = check_workers
        self.api_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._client = client
        self._r = None
        self._jobs: dict[str, _Outstanding] = {}
        self._connected = False
        self._run_id: str | None = None
        self._last_reply = "0-0"
        self._models: dict[str, int] = {}  # model -> live workers holding it
        self._meta: dict[str, dict] = {}  # model -> metadata a live worker published
        self._devices: dict[str, int] = {}  # device a live worker runs on ("cuda:0 (NVIDIA ...)") -> such workers
        self._stream_len: dict[str, int] = {}
        self._tasks: list[asyncio.Task] = []
        self._send_wakeup: asyncio.Event | None = None
        self.last_error: str | None = None
        self._stopping = False

    # -- interface ---------------------------------------------------------------------
    async def start(self) -> None:
        import redis.asyncio as aioredis

        self._r = self._client or aioredis.Redis.from_url(
            self.url, socket_connect_timeout=2, socket_timeout=5, health_check_interval=10
        )
        self._send_wakeup = asyncio.Event()
        self._stopping = False
        try:
            await self._connect()
            await self._refresh_workers()
        except Exception as e:  # noqa: BLE001 - start anyway; the refresh loop reconnects
            self._disconnected(e)
        self._tasks = [
            asyncio.create_task(self._refresh_loop(), name="lgbnd-redis-refresh"),
            asyncio.create_task(self._reply_loop(), name="lgbnd-redis-replies"),
            asyncio.create_task(self._send_loop(), name="lgbnd-redis-send"),
        ]

    async def stop(self) -> None:
        self._stopping = True  # redis-py may turn a cancelled read into an error: the loops check this
        for t in self._tasks:
            t.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=5)
        self._tasks = []
        for o in list(self._jobs.values()):
            o.ticket.cancel()
        self._jobs.clear()
        if self._r is not None and self._client is None:
            try:
                await self._r.aclose()
            except Exception:  # noqa: BLE001
                pass

    @property
    def ready(self) -> bool:
        if not self._connected:
            return False
        if not self.check_workers:
            return True
        if self.required_models:
            return all(self._models.get(m, 0) > 0 for m in self.required_models)
        return bool(self._models)

    def depth(self) -> int:
        return len(self._jobs)

    name = "redis"

    def not_ready_reason(self) -> str:
        if not self._connected:
            return f"the job queue (Redis at {self._safe_url()}) is unavailable: {self.last_error or 'not connected yet'}"
        missing = [m for m in self.required_models if self._models.get(m, 0) == 0]
        if missing:
            return f"no live worker holds model(s) {missing} (start `lgbnd worker --prefix {self.keys.prefix}`)"
        return "no live worker" if not self._models else "ready"

    def describe(self) -> dict:
        return {"workers": self.held_models(), "devices": dict(self._devices), "prefix": self.keys.prefix}

    def held_models(self) -> dict[str, int]:
        """Models held by live workers -> number of such workers (as of the last refresh)."""
        return dict(self._models)

    def model_meta(self, name: str) -> dict | None:
        """A model's metadata (``ModelMeta.to_dict()``) as published by a live worker, if any."""
        return self._meta.get(name)

    def submit(self, key: str, payload: Any, cost: int, timeout_s: float) -> Ticket:
        return self._enqueue(self.keys.jobs(key), key, payload, cost, timeout_s, None)

    def submit_plan(self, key: str, payload: Any, timeout_s: float, on_progress: Callable[[dict], None],
                    job_id: str | None = None) -> Ticket:
        return self._enqueue(self.keys.plans(key), key, payload, 0, timeout_s, on_progress, job_id)

    def _enqueue(self, stream: str, key: str, payload: Any, cost: int, timeout_s: float, on_progress,
                 job_id: str | None = None) -> Ticket:
        if not self._connected:
            self.hooks.dropped("unavailable")
            raise BackendUnavailable(
                f"the job queue (Redis at {self._safe_url()}) is unavailable: {self.last_error}", self.retry_after_s
            )
        if self.check_workers and self._models.get(key, 0) == 0:
            self.hooks.dropped("no_worker")
            raise BackendUnavailable(f"no live worker holds model {key!r}", self.retry_after_s)
        if len(self._jobs) >= self.queue_size or self._stream_len.get(stream, 0) >= self.max_stream_len:
            self.hooks.dropped("queue_full")
            raise QueueFull(self.retry_after_s)
        loop = asyncio.get_running_loop()
        ticket = Ticket(key, payload, int(cost), time.monotonic() + timeout_s, loop.create_future(), on_progress=on_progress)
        job_id = job_id or uuid.uuid4().hex
        now = time.time()
        fields = {
            "id": job_id,
            "r": self.keys.replies(self.api_id),
            "dl": repr(now + timeout_s),
            "t": repr(now),
            "c": str(int(cost)),
            "v": str(jobcodec.VERSION),
            "p": jobcodec.encode(payload),
        }
        self._jobs[job_id] = _Outstanding(ticket, job_id, fields, stream)
        ticket.future.add_done_callback(lambda f, j=job_id: self._on_done(j, f))
        self.hooks.depth(len(self._jobs))
        self._send_wakeup.set()
        return ticket

    # -- internals ------------------------------------------------------------------------
    def _safe_url(self) -> str:
        head, at, tail = self.url.rpartition("@")
        return ("redis://***@" + tail) if at else self.url

    def _disconnected(self, e: BaseException) -> None:
        self._connected = False
        self.last_error = f"{type(e).__name__}: {e}"

    async def _connect(self) -> None:
        info = await self._r.info("server")
        run_id = info.get("run_id")
        if run_id != self._run_id:
            if self._run_id is not None:  # Redis restarted: its streams (and our jobs) are gone
                self._last_reply = "0-0"
            self._run_id = run_id
        self._connected = True
        self.last_error = None

    def _on_done(self, job_id: str, fut: asyncio.Future) -> None:
        o = self._jobs.pop(job_id, None)
        self.hooks.depth(len(self._jobs))
        if o is not None and (fut.cancelled() or isinstance(fut.exception(), TimeoutError)):
            self.hooks.dropped("cancelled" if fut.cancelled() else "timeout")
            if o.sent_run_id is not None and self._connected:
                asyncio.ensure_future(self._mark_cancelled(job_id))

    async def _mark_cancelled(self, job_id: str) -> None:
        try:
            await self._r.set(self.keys.cancel(job_id), 1, ex=self.result_ttl_s)
        except Exception:  # noqa: BLE001 - best effort; the deadline still drops it
            pass

    async def _send_loop(self) -> None:
        while not self._stopping:
            await self._send_wakeup.wait()
            self._send_wakeup.clear()
            if not self._connected:
                continue
            todo = [o for o in self._jobs.values() if o.sent_run_id != self._run_id and not o.ticket.future.done()]
            if not todo:
                continue
            run_id = self._run_id
            try:
                pipe = self._r.pipeline(transaction=False)
                for o in todo:
                    pipe.xadd(o.stream, o.fields)
                await pipe.execute()
                for o in todo:
                    o.sent_run_id = run_id
            except Exception as e:  # noqa: BLE001 - Redis went away: resend after reconnect
                self._disconnected(e)

    async def _reply_loop(self) -> None:
        stream = self.keys.replies(self.api_id)
        while not self._stopping:
            if not self._connected:
                await asyncio.sleep(0.1)
                continue
            try:
                resp = await self._r.xread({stream: self._last_reply}, count=256, block=250)
                ids = []
                for _, entries in resp or []:
                    for entry_id, f in entries:
                        self._last_reply = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                        job_id = f.get(b"id", b"").decode()
                        if job_id not in self._jobs:
                            continue
                        if b"progress" in f:
                            self._progress(job_id, f[b"progress"])
                        else:
                            ids.append(job_id)
                if ids:
                    pipe = self._r.pipeline(transaction=False)
                    for j in ids:
                        pipe.get(self.keys.result(j))
                    for j in ids:
                        pipe.unlink(self.keys.result(j))
                    blobs = (await pipe.execute())[: len(ids)]
                    for j, blob in zip(ids, blobs):
                        self._deliver(j, blob)
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001
                if is_connection_error(e):
                    self._disconnected(e)
                else:
                    self.last_error = f"{type(e).__name__}: {e}"
                    await asyncio.sleep(0.1)
            self._expire()

    def _progress(self, job_id: str, raw: bytes) -> None:
        o = self._jobs.get(job_id)
        if o is None or o.ticket.on_progress is None or o.ticket.future.done():
            return
        try:
            report = json.loads(raw)
        except ValueError:
            return
        if isinstance(report, dict):
            o.ticket.on_progress(report)

    def _deliver(self, job_id: str, blob: bytes | None) -> None:
        o = self._jobs.get(job_id)
        if o is None or blob is None or o.ticket.future.done():
            return
        try:
            env = jobcodec.decode(blob)
        except jobcodec.CodecError as e:
            o.ticket.future.set_exception(e)
            return
        value = env["value"]
        if env.get("ok"):
            to_local_clock(value, env.get("clock"), self.clock_fields)
            o.ticket.future.set_result(value)
        else:
            o.ticket.future.set_exception(value if isinstance(value, BaseException) else RuntimeError(str(value)))

    def _expire(self) -> None:
        now = time.monotonic()
        for o in list(self._jobs.values()):
            if now > o.ticket.deadline and not o.ticket.future.done():
                o.ticket.future.set_exception(TimeoutError("the request timed out in the queue"))

    async def _refresh_loop(self) -> None:
        while not self._stopping:
            try:
                if not self._connected:
                    await self._connect()
                    self._send_wakeup.set()
                else:
                    old = self._run_id
                    await self._connect()
                    if old != self._run_id:
                        self._send_wakeup.set()
                await self._refresh_workers()
                await self._r.expire(self.keys.replies(self.api_id), max(60, 2 * self.result_ttl_s))
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001
                self._disconnected(e)
            self._expire()
            await asyncio.sleep(self.refresh_s)

    async def _refresh_workers(self) -> None:
        ids = [m.decode() for m in await self._r.smembers(self.keys.workers)]
        models: dict[str, int] = {}
        meta: dict[str, dict] = {}
        devices: dict[str, int] = {}
        if ids:
            beats = await self._r.mget([self.keys.worker(w) for w in ids])
            stale = []
            for w, beat in zip(ids, beats):
                if beat is None:
                    stale.append(w)
                    continue
                try:
                    info = json.loads(beat)
                    for m in info.get("models", []):
                        models[m] = models.get(m, 0) + 1
                    meta.update(info.get("meta") or {})
                    if info.get("device"):  # Worker._beat
                        label = device_label(info)
                        devices[label] = devices.get(label, 0) + 1
                except (ValueError, AttributeError, TypeError):
                    continue
            if stale:
                await self._r.srem(self.keys.workers, *stale)
        self._models = models
        self._devices = devices
        self._meta.update(meta)
        streams = sorted({self.keys.jobs(m) for m in models} | {o.stream for o in self._jobs.values()})
        if streams:
            pipe = self._r.pipeline(transaction=False)
            for st in streams:
                pipe.xlen(st)
            self._stream_len = dict(zip(streams, await pipe.execute()))


