"""Redis Streams job queue: ``RedisStreamsBackend`` (API side) and ``Worker`` (model side).

Keys (``P`` = the key prefix, default ``lgbnd``; ``M`` = a model name):

* ``P:jobs:M``      stream of jobs for model M, consumer group ``workers``. Entry fields:
  ``id`` (job id), ``r`` (reply stream of the submitting API), ``dl`` (deadline, unix seconds),
  ``t`` (enqueue time, unix seconds), ``c`` (cost), ``v`` (codec version), ``p`` (payload,
  ``jobcodec`` bytes).
* ``P:result:JOB``  the encoded result envelope, ``SET NX EX result_ttl`` (first write wins,
  so a duplicate delivery is harmless).
* ``P:replies:API`` small notification stream per API instance (``id`` = job id); the API's
  reader task XREADs it, GETs the result keys and resolves the waiting futures. A reader that
  was disconnected resumes from its last seen entry, so no notification is lost.
* ``P:cancel:JOB``  set by the API when a request is cancelled or timed out; workers drop
  such jobs (and jobs past their deadline) before they cost model time.
* ``P:dead:M``      dead-letter stream: jobs delivered more than ``max_deliveries`` times.
* ``P:worker:W``    heartbeat (JSON: models, pid, host) with a TTL; ``P:workers`` is the set
  of worker ids (stale members are skipped and removed).

Delivery is at least once. Each worker refreshes the idle time of the entries it is running
(``XCLAIM ... JUSTID`` from its heartbeat thread), so ``claim_idle_s`` only has to cover a
few missed heartbeats, not the longest batch: entries of a worker that died (SIGKILL, OOM,
lost node) go idle and another worker's reclaimer takes them over with ``XAUTOCLAIM``. A
job whose delivery count exceeds ``max_deliveries`` (it crashed or failed its worker that
many times) is moved to the dead-letter stream and its request gets a ``JobFailed`` error.
Jobs re-delivered after a failure run one at a time, so a poison job does not drag its batch
mates to the dead letter. The job stream is trimmed only below the oldest pending entry
(``XTRIM MINID``): unprocessed jobs are never dropped; the API answers ``QueueFull`` instead
once the stream holds ``max_stream_len`` entries.

If Redis goes away, ``submit`` raises ``BackendUnavailable`` (a ``QueueFull``, so the API
answers 503 with Retry-After); accepted jobs keep waiting until their deadline and are
re-sent when Redis comes back without them (a restarted Redis has a new ``run_id``).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from lgbnd_service import jobcodec
from lgbnd_service.batching import BatchBackend, Hooks, QueueFull, Runner, Ticket

GROUP = "workers"


class BackendUnavailable(QueueFull):
    """Redis (or a worker for the model) is not reachable: the API answers 503 + Retry-After."""

    def __init__(self, message: str, retry_after: int = 1):
        super().__init__(retry_after)
        self.args = (message,)
        self.message = message

    def __str__(self) -> str:
        return self.message


class JobFailed(RuntimeError):
    """The job was moved to the dead-letter stream after failing on ``deliveries`` deliveries."""

    def __init__(self, message: str, deliveries: int = 0):
        super().__init__(message)
        self.deliveries = deliveries


jobcodec.register(JobFailed)
jobcodec.register(BackendUnavailable)


class Keys:
    def __init__(self, prefix: str = "lgbnd"):
        self.prefix = prefix

    def jobs(self, model: str) -> str:
        return f"{self.prefix}:jobs:{model}"

    def dead(self, model: str) -> str:
        return f"{self.prefix}:dead:{model}"

    def result(self, job_id: str) -> str:
        return f"{self.prefix}:result:{job_id}"

    def cancel(self, job_id: str) -> str:
        return f"{self.prefix}:cancel:{job_id}"

    def replies(self, api_id: str) -> str:
        return f"{self.prefix}:replies:{api_id}"

    def worker(self, worker_id: str) -> str:
        return f"{self.prefix}:worker:{worker_id}"

    @property
    def workers(self) -> str:
        return f"{self.prefix}:workers"


def result_envelope(value: Any) -> bytes:
    """What a worker stores for one job: the result or the exception, plus its clocks."""
    ok = not isinstance(value, BaseException)
    return jobcodec.encode({"ok": ok, "value": value, "clock": (time.perf_counter(), time.time())})


def _to_local_clock(value: Any, clock, fields: tuple[str, ...]) -> None:
    """Move ``time.perf_counter()`` stamps (e.g. ``started``) from the worker's clock to ours."""
    if not fields or clock is None:
        return
    w_perf, w_wall = clock
    shift = (time.perf_counter() - time.time()) - (w_perf - w_wall)
    for name in fields:
        v = getattr(value, name, None)
        if isinstance(v, float):
            try:
                setattr(value, name, v + shift)
            except Exception:  # noqa: BLE001 - a frozen value: leave it
                pass


# -- API side ----------------------------------------------------------------------------
@dataclass
class _Outstanding:
    ticket: Ticket
    job_id: str
    fields: dict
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
        return {"workers": self.held_models(), "prefix": self.keys.prefix}

    def held_models(self) -> dict[str, int]:
        """Models held by live workers -> number of such workers (as of the last refresh)."""
        return dict(self._models)

    def submit(self, key: str, payload: Any, cost: int, timeout_s: float) -> Ticket:
        if not self._connected:
            self.hooks.dropped("unavailable")
            raise BackendUnavailable(
                f"the job queue (Redis at {self._safe_url()}) is unavailable: {self.last_error}", self.retry_after_s
            )
        if self.check_workers and self._models.get(key, 0) == 0:
            self.hooks.dropped("no_worker")
            raise BackendUnavailable(f"no live worker holds model {key!r}", self.retry_after_s)
        if len(self._jobs) >= self.queue_size or self._stream_len.get(key, 0) >= self.max_stream_len:
            self.hooks.dropped("queue_full")
            raise QueueFull(self.retry_after_s)
        loop = asyncio.get_running_loop()
        ticket = Ticket(key, payload, int(cost), time.monotonic() + timeout_s, loop.create_future())
        job_id = uuid.uuid4().hex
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
        self._jobs[job_id] = _Outstanding(ticket, job_id, fields)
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
                    pipe.xadd(self.keys.jobs(o.ticket.key), o.fields)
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
                        if job_id in self._jobs:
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
                if _is_connection_error(e):
                    self._disconnected(e)
                else:
                    self.last_error = f"{type(e).__name__}: {e}"
                    await asyncio.sleep(0.1)
            self._expire()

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
            _to_local_clock(value, env.get("clock"), self.clock_fields)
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
        if ids:
            beats = await self._r.mget([self.keys.worker(w) for w in ids])
            stale = []
            for w, beat in zip(ids, beats):
                if beat is None:
                    stale.append(w)
                    continue
                try:
                    for m in json.loads(beat).get("models", []):
                        models[m] = models.get(m, 0) + 1
                except (ValueError, AttributeError):
                    continue
            if stale:
                await self._r.srem(self.keys.workers, *stale)
        self._models = models
        keys = sorted(set(models) | {o.ticket.key for o in self._jobs.values()})
        if keys:
            pipe = self._r.pipeline(transaction=False)
            for m in keys:
                pipe.xlen(self.keys.jobs(m))
            self._stream_len = dict(zip(keys, await pipe.execute()))


def _is_connection_error(e: BaseException) -> bool:
    import redis.exceptions as rex

    return isinstance(e, (rex.ConnectionError, rex.TimeoutError, ConnectionError, OSError))


# -- worker side -------------------------------------------------------------------------
@dataclass
class WorkerConfig:
    url: str = "redis://127.0.0.1:6379/0"
    prefix: str = "lgbnd"
    models: tuple[str, ...] = ()
    max_batch_size: int = 32
    max_batch_cost: int = 400_000
    batch_window_ms: float = 5.0  # after the first job, wait this long for more
    block_ms: int = 1000  # XREADGROUP BLOCK while idle
    heartbeat_s: float = 1.0
    worker_ttl_s: float = 5.0
    claim_idle_s: float = 10.0  # an entry not refreshed for this long belongs to a dead worker
    reclaim_every_s: float = 1.0
    max_deliveries: int = 3
    result_ttl_s: int = 300
    reply_maxlen: int = 10_000
    dead_maxlen: int = 10_000
    worker_id: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}")


@dataclass
class _StreamEntry:
    model: str
    entry_id: str
    fields: dict
    deliveries: int = 1

    @property
    def id(self) -> str:
        return self.fields.get(b"id", b"").decode()


class Worker:
    """Consumes the job streams of ``config.models`` and answers them with ``runner``.

    ``runner(model, payloads) -> results`` is the same callable the in-process batcher uses.
    ``run_forever`` returns when ``stop()`` is called (e.g. from a SIGTERM handler): the batch
    in progress finishes and is acknowledged first.
    """

    def __init__(self, runner: Runner, config: WorkerConfig, decode_hook: Callable[[Any, dict], Any] | None = None):
        import redis

        if not config.models:
            raise ValueError("a worker needs at least one model")
        self.runner = runner
        self.cfg = config
        self.keys = Keys(config.prefix)
        self.r = redis.Redis.from_url(config.url, socket_connect_timeout=2, socket_timeout=max(5, config.block_ms / 1e3 + 5))
        self.decode_hook = decode_hook or rebase_arrival
        self._stop = threading.Event()
        self._inflight: dict[str, list[str]] = {}  # model -> entry ids being run
        self._lock = threading.Lock()
        self._last_reclaim = 0.0
        self._groups_ok = False
        self._rr = 0
        self.stats = {"batches": 0, "jobs": 0, "dropped": 0, "dead": 0, "reclaimed": 0, "errors": 0}

    def stop(self) -> None:
        self._stop.set()

    # -- setup / heartbeat ----------------------------------------------------------------
    def _ensure_groups(self) -> None:
        import redis

        for m in self.cfg.models:
            try:
                self.r.xgroup_create(self.keys.jobs(m), GROUP, id="0", mkstream=True)
            except redis.ResponseError as e:
                if "BUSYGROUP" not in str(e):
                    raise
        self._groups_ok = True

    def _beat(self) -> None:
        info = json.dumps({"models": list(self.cfg.models), "pid": os.getpid(), "host": socket.gethostname(),
                           "max_batch_size": self.cfg.max_batch_size, "time": time.time()})  # fmt: skip
        pipe = self.r.pipeline(transaction=False)
        pipe.set(self.keys.worker(self.cfg.worker_id), info, px=int(self.cfg.worker_ttl_s * 1000))
        pipe.sadd(self.keys.workers, self.cfg.worker_id)
        with self._lock:
            inflight = {m: list(ids) for m, ids in self._inflight.items() if ids}
        for m, ids in inflight.items():  # keep our running entries fresh: only dead workers' go idle
            pipe.xclaim(self.keys.jobs(m), GROUP, self.cfg.worker_id, 0, ids, justid=True)
        pipe.execute()

    def _heartbeat_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._beat()
            except Exception:  # noqa: BLE001 - Redis away: the main loop reports and retries
                pass
            self._stop.wait(self.cfg.heartbeat_s)

    def _goodbye(self) -> None:
        try:
            pipe = self.r.pipeline(transaction=False)
            pipe.delete(self.keys.worker(self.cfg.worker_id))
            pipe.srem(self.keys.workers, self.cfg.worker_id)
            pipe.execute()
        except Exception:  # noqa: BLE001
            pass

    # -- main loop --------------------------------------------------------------------------
    def run_forever(self) -> None:
        hb = threading.Thread(target=self._heartbeat_loop, name="lgbnd-worker-heartbeat", daemon=True)
        hb.start()
        backoff = 0.1
        try:
            while not self._stop.is_set():
                try:
                    if not self._groups_ok:
                        self._ensure_groups()
                        self._beat()
                    self.run_once()
                    backoff = 0.1
                except Exception as e:  # noqa: BLE001
                    import redis

                    if isinstance(e, redis.ResponseError) and "NOGROUP" in str(e):
                        self._groups_ok = False  # Redis restarted empty: recreate the groups
                        continue
                    if _is_connection_error(e):
                        self._groups_ok = False
                        self._stop.wait(backoff)
                        backoff = min(2.0, backoff * 2)
                        continue
                    raise
        finally:
            self._stop.set()
            self._goodbye()

    def run_once(self) -> int:
        """Reclaim if due, read one batch (of one model), run and answer it. Returns jobs handled."""
        now = time.monotonic()
        if now - self._last_reclaim >= self.cfg.reclaim_every_s:
            self._last_reclaim = now
            claimed = self.reclaim()
            if claimed:
                for job in claimed:  # re-delivered jobs run alone: a poison job fails by itself
                    self._process([job])
                return len(claimed)
        jobs = self._read_batch()
        if jobs:
            self._process(jobs)
        return len(jobs)

    def _read_batch(self) -> list[_StreamEntry]:
        models = list(self.cfg.models)
        self._rr = (self._rr + 1) % len(models)
        models = models[self._rr :] + models[: self._rr]  # fairness between models
        streams = {self.keys.jobs(m): ">" for m in models}
        resp = self.r.xreadgroup(GROUP, self.cfg.worker_id, streams, count=self.cfg.max_batch_size, block=self.cfg.block_ms)
        if not resp:
            return []
        key, entries = resp[0]
        key = key.decode() if isinstance(key, bytes) else key
        model = key[len(self.keys.jobs("")) :]
        jobs = [_StreamEntry(model, _s(eid), f) for eid, f in entries]
        # the batching window: poll without BLOCK (Redis times blocked reads out only at its
        # cron resolution, ~100 ms at hz 10, far coarser than a few-ms window)
        deadline = time.monotonic() + self.cfg.batch_window_ms / 1e3
        while len(jobs) < self.cfg.max_batch_size:
            more = self.r.xreadgroup(GROUP, self.cfg.worker_id, {key: ">"}, count=self.cfg.max_batch_size - len(jobs))
            if more and more[0][1]:
                jobs += [_StreamEntry(model, _s(eid), f) for eid, f in more[0][1]]
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(left, 0.001))
        return jobs

    def _process(self, jobs: list[_StreamEntry]) -> None:
        model = jobs[0].model
        stream = self.keys.jobs(model)
        with self._lock:
            self._inflight[model] = [j.entry_id for j in jobs]
        try:
            # drop jobs past their deadline or cancelled by their API: they never cost model time
            now = time.time()
            cancelled = self.r.mget([self.keys.cancel(j.id) for j in jobs])
            live, dropped = [], []
            for j, c in zip(jobs, cancelled):
                try:
                    expired = now > float(j.fields.get(b"dl", b"inf"))
                except ValueError:
                    expired = False
                (dropped if (c is not None or expired) else live).append(j)
            if dropped:
                self.stats["dropped"] += len(dropped)
                self.r.xack(stream, GROUP, *[j.entry_id for j in dropped])
            # decode; an undecodable job is answered with its error at once
            payloads, runnable, answers = [], [], []
            for j in live:
                try:
                    if j.fields.get(b"v", b"").decode() != str(jobcodec.VERSION):
                        raise jobcodec.CodecError(f"job encoding version {j.fields.get(b'v')!r} not supported")
                    payloads.append(self.decode_hook(jobcodec.decode(j.fields[b"p"]), j.fields))
                    runnable.append(j)
                except Exception as e:  # noqa: BLE001
                    answers.append((j, e))
            self._answer(stream, answers)
            # split by cost bound, run each sub-batch in one runner call
            for group in _split_by_cost(runnable, payloads, self.cfg.max_batch_cost):
                self._run_and_answer(stream, model, group)
        finally:
            with self._lock:
                self._inflight.pop(model, None)

    def _run_and_answer(self, stream: str, model: str, group: list[tuple[_StreamEntry, Any]]) -> None:
        try:
            results = self.runner(model, [p for _, p in group])
            if len(results) != len(group):
                raise RuntimeError(f"runner returned {len(results)} results for {len(group)} jobs")
        except Exception:  # noqa: BLE001 - the batch failed as a whole
            self.stats["errors"] += 1
            if len(group) > 1:
                for item in group:  # isolate the culprit
                    self._run_and_answer(stream, model, [item])
            # a single failing job stays pending (not acked): redelivered after claim_idle_s,
            # dead-lettered after max_deliveries
            else:
                with self._lock:
                    ids = self._inflight.get(model, [])
                    if group[0][0].entry_id in ids:
                        ids.remove(group[0][0].entry_id)
            return
        self.stats["batches"] += 1
        self.stats["jobs"] += len(group)
        self._answer(stream, [(j, r) for (j, _), r in zip(group, results)])

    def _answer(self, stream: str, answers: list[tuple[_StreamEntry, Any]], dead: bool = False) -> None:
        """Store each result (first write wins), notify its API, acknowledge — in one round trip."""
        if not answers:
            return
        pipe = self.r.pipeline(transaction=False)
        for j, value in answers:
            try:
                blob = result_envelope(value)
            except Exception as e:  # noqa: BLE001 - an unencodable result becomes an error
                blob = result_envelope(RuntimeError(f"worker could not encode the result: {e}"))
            pipe.set(self.keys.result(j.id), blob, nx=True, ex=self.cfg.result_ttl_s)
            reply = j.fields.get(b"r")
            if reply:
                pipe.xadd(reply, {"id": j.id}, maxlen=self.cfg.reply_maxlen, approximate=True)
                pipe.expire(reply, max(60, 2 * self.cfg.result_ttl_s))
            if dead:
                fields = dict(j.fields)
                fields.update({b"deliveries": str(j.deliveries), b"worker": self.cfg.worker_id, b"error": str(value)})
                pipe.xadd(self.keys.dead(j.model), fields, maxlen=self.cfg.dead_maxlen, approximate=True)
        pipe.xack(stream, GROUP, *[j.entry_id for j, _ in answers])
        pipe.execute()

    # -- reclaim / trim -----------------------------------------------------------------------
    def reclaim(self) -> list[_StreamEntry]:
        """Take over entries idle past ``claim_idle_s``; dead-letter the over-delivered; trim."""
        claimed: list[_StreamEntry] = []
        idle_ms = int(self.cfg.claim_idle_s * 1000)
        for m in self.cfg.models:
            stream = self.keys.jobs(m)
            resp = self.r.xautoclaim(stream, GROUP, self.cfg.worker_id, idle_ms, "0-0", count=self.cfg.max_batch_size)
            entries = resp[1] if len(resp) > 1 else []
            entries = [(eid, f) for eid, f in entries if f]
            if entries:
                ids = {_s(eid) for eid, _ in entries}
                pend = self.r.xpending_range(stream, GROUP, min="-", max="+", count=10_000, consumername=self.cfg.worker_id)
                counts = {_s(p["message_id"]): int(p["times_delivered"]) for p in pend if _s(p["message_id"]) in ids}
                dead = []
                for eid, f in entries:
                    job = _StreamEntry(m, _s(eid), f, counts.get(_s(eid), 1))
                    if job.deliveries > self.cfg.max_deliveries:
                        dead.append(job)
                    else:
                        claimed.append(job)
                if dead:
                    self.stats["dead"] += len(dead)
                    err = [(j, JobFailed(f"job {j.id} failed on {j.deliveries - 1} deliveries; moved to the dead-letter "
                                         f"stream {self.keys.dead(m)}", j.deliveries - 1)) for j in dead]  # fmt: skip
                    self._answer(stream, err, dead=True)
            self.trim(m)
        self.stats["reclaimed"] += len(claimed)
        return claimed

    def trim(self, model: str) -> int:
        """Remove acknowledged entries only: everything below the oldest pending / undelivered one."""
        stream = self.keys.jobs(model)
        groups = self.r.xinfo_groups(stream)
        g = next((g for g in groups if _s(g["name"]) == GROUP), None)
        if g is None:
            return 0
        if int(g["pending"]) > 0:
            minid = _s(self.r.xpending(stream, GROUP)["min"])
        else:
            minid = _s(g["last-delivered-id"])
        if minid in ("0-0", "None"):
            return 0
        return int(self.r.xtrim(stream, minid=minid, approximate=False))


def _s(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _split_by_cost(jobs: list[_StreamEntry], payloads: list, bound: int):
    group, cost = [], 0
    for j, p in zip(jobs, payloads):
        c = int(j.fields.get(b"c", b"0") or 0)
        if group and cost + c > bound:
            yield group
            group, cost = [], 0
        group.append((j, p))
        cost += c
    if group:
        yield group


def rebase_arrival(payload: Any, fields: dict) -> Any:
    """A payload's ``arrived`` (``perf_counter`` of the API) becomes the worker's clock reading
    at the job's enqueue time, so queue times measured on the worker include the Redis hop."""
    if isinstance(getattr(payload, "arrived", None), float):
        try:
            enq = float(fields.get(b"t", b"nan"))
            payload.arrived = time.perf_counter() - (time.time() - enq)
        except (ValueError, AttributeError):
            pass
    return payload


# -- runners ------------------------------------------------------------------------------
def synthetic_runner(model: str, payloads: list) -> list:
    """A cheap deterministic runner for tests and benchmarks (no torch).

    Each payload is a dict: ``x`` (number), optional ``poison`` (the whole batch raises),
    ``sleep`` (seconds per batch; the max over the batch), ``sleep_per_job`` and ``blob`` (an
    array, echoed back). Returns ``{"y": 2 * x, "model": model, "worker": pid, "batch": n}`` per job.
    """
    if any(p.get("poison") for p in payloads):
        raise RuntimeError("poison job")
    time.sleep(max(p.get("sleep", 0.0) for p in payloads) + sum(p.get("sleep_per_job", 0.0) for p in payloads))
    out = [{"y": 2 * p["x"], "model": model, "worker": os.getpid(), "batch": len(payloads)} for p in payloads]
    for o, p in zip(out, payloads):
        if "blob" in p:  # echo an array back: a result as big as a predicted heightmap / cloud
            o["blob"] = p["blob"]
    return out


def predict_runner(models_dir, default: str | None = None, allow_random_init: bool = True, threads: int = 1) -> tuple[Runner, list[str]]:
    """The service's batched predict runner over a ``ModelRegistry`` of ``models_dir``."""
    import torch

    from lgbnd_service.engine import run_predict_batch
    from lgbnd_service.models import ModelRegistry

    torch.set_num_threads(threads)
    registry = ModelRegistry(models_dir, default=default, allow_random_init=allow_random_init)

    def runner(model: str, payloads: list) -> list:
        return run_predict_batch(registry.get(model), payloads)

    return runner, registry.names()
