"""The model side of the Redis Streams job queue: ``Worker`` consumes the job streams.

Delivery is at least once. Each worker refreshes the idle time of the entries it is running
(``XCLAIM ... JUSTID`` from its heartbeat thread), so ``claim_idle_s`` only has to cover a
few missed heartbeats, not the longest batch or plan: entries of a worker that died (SIGKILL,
OOM, lost node) go idle and another worker's reclaimer takes them over with ``XAUTOCLAIM``. A
job whose delivery count exceeds ``max_deliveries`` (it crashed or failed its worker that
many times) is moved to the dead-letter stream and its request gets a ``JobFailed`` error.
Jobs re-delivered after a failure run one at a time, so a poison job does not drag its batch
mates to the dead letter. A job stream is trimmed only below the oldest pending entry
(``XTRIM MINID``): unprocessed jobs are never dropped.

Plan jobs (``P:plans:M``) are read one at a time and run by the runner's ``run_plan`` with a
context that XADDs progress reports to the API's reply stream and reads the job's cancel key.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from lgbnd_service import jobcodec
from lgbnd_service.batching import PlanRunner, Runner
from lgbnd_service.redis_queue.keys import (GROUP, PLAN, PREDICT, JobFailed, Keys, is_connection_error, result_envelope,
                                            safe_url)
from lgbnd_service.redis_queue.keys import text as _s


MAX_BACKOFF_S = 2.0  # the longest wait between two tries to reach Redis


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
    wait_note_s: float = 10.0  # while Redis cannot be reached, say so again this often
    result_ttl_s: int = 300
    reply_maxlen: int = 10_000
    dead_maxlen: int = 10_000
    # where the runner's models run, as ``lgbnd.model.machine.describe_device`` says ("cuda:0", "NVIDIA ...");
    # in every heartbeat, so /readyz lists the devices serving (None: the runner did not say)
    device: str | None = None
    device_name: str | None = None
    worker_id: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}")


@dataclass
class StreamEntry:
    """One job as a worker read it from its stream."""

    model: str
    entry_id: str
    fields: dict
    deliveries: int = 1
    kind: str = PREDICT

    @property
    def id(self) -> str:
        return self.fields.get(b"id", b"").decode()


class Worker:
    """Consumes the job streams of ``config.models`` and answers them with ``runner``.

    ``runner(model, payloads) -> results`` is the same callable the in-process batcher uses;
    ``plan_runner`` (default: ``runner.run_plan`` if it has one) runs plan jobs, else the worker
    serves predicts only. ``run_forever`` returns when ``stop()`` is called (e.g. from a SIGTERM
    handler): the batch or plan in progress finishes and is acknowledged first.
    """

    def __init__(self, runner: Runner, config: WorkerConfig, decode_hook: Callable[[Any, dict], Any] | None = None,
                 plan_runner: PlanRunner | None = None, log: Callable[[str], None] | None = None):
        import redis

        if not config.models:
            raise ValueError("a worker needs at least one model")
        self.runner = runner
        self.plan_runner = plan_runner or getattr(runner, "run_plan", None)
        self.log = log or (lambda msg: print(f"lgbnd worker {config.worker_id}: {msg}", file=sys.stderr, flush=True))
        self.cfg = config
        self.keys = Keys(config.prefix)
        self.r = redis.Redis.from_url(config.url, socket_connect_timeout=2, socket_timeout=max(5, config.block_ms / 1e3 + 5))
        self.decode_hook = decode_hook or rebase_arrival
        self._stop = threading.Event()
        self._inflight: dict[str, list[str]] = {}  # stream -> entry ids being run
        self._lock = threading.Lock()
        self._last_reclaim = 0.0
        self._groups_ok = False
        self._rr = 0
        self.stats = {"batches": 0, "jobs": 0, "plans": 0, "dropped": 0, "dead": 0, "reclaimed": 0, "errors": 0}
        self._meta = self._published_meta()

    def _kinds(self) -> tuple[str, ...]:
        return (PREDICT, PLAN) if self.plan_runner is not None else (PREDICT,)

    def _published_meta(self) -> dict:
        """Model metadata for the API (which does not load models), when the runner knows it."""
        meta_of = getattr(self.runner, "meta", None)
        if meta_of is None:
            return {}
        out = {}
        for m in self.cfg.models:
            try:
                out[m] = meta_of(m).to_dict()
            except Exception:  # noqa: BLE001 - a model whose metadata fails is reported by its jobs
                pass
        return out

    def stop(self) -> None:
        self._stop.set()

    # -- setup / heartbeat ----------------------------------------------------------------
    def _ensure_groups(self) -> None:
        import redis

        for m in self.cfg.models:
            for kind in self._kinds():
                try:
                    self.r.xgroup_create(self.keys.stream(kind, m), GROUP, id="0", mkstream=True)
                except redis.ResponseError as e:
                    if "BUSYGROUP" not in str(e):
                        raise
        self._groups_ok = True

    def _beat(self) -> None:
        info = json.dumps({"models": list(self.cfg.models), "pid": os.getpid(), "host": socket.gethostname(),
                           "max_batch_size": self.cfg.max_batch_size, "plans": self.plan_runner is not None,
                           "device": self.cfg.device, "device_name": self.cfg.device_name,
                           "meta": self._meta, "time": time.time()})
        pipe = self.r.pipeline(transaction=False)
        pipe.set(self.keys.worker(self.cfg.worker_id), info, px=int(self.cfg.worker_ttl_s * 1000))
        pipe.sadd(self.keys.workers, self.cfg.worker_id)
        with self._lock:
            inflight = {m: list(ids) for m, ids in self._inflight.items() if ids}
        for stream, ids in inflight.items():  # keep our running entries fresh: only dead workers' go idle
            pipe.xclaim(stream, GROUP, self.cfg.worker_id, 0, ids, justid=True)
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
        # Redis out of reach is waited for (it may start after the worker, or restart), and said so: at once,
        # every ``wait_note_s`` while it lasts, and when it ends, so a worker never sits silent
        connected, waiting_since, next_note = False, None, 0.0
        url = safe_url(self.cfg.url)
        try:
            while not self._stop.is_set():
                try:
                    if not self._groups_ok:
                        self._ensure_groups()
                        self._beat()
                        if waiting_since is not None:
                            self.log(f"connected to Redis at {url} after {time.monotonic() - waiting_since:.1f} s")
                            waiting_since = None
                        connected = True
                    self.run_once()
                    backoff = 0.1
                except Exception as e:  # noqa: BLE001
                    import redis

                    if isinstance(e, redis.ResponseError) and "NOGROUP" in str(e):
                        self._groups_ok = False  # Redis restarted empty: recreate the groups
                        continue
                    if is_connection_error(e):
                        self._groups_ok = False
                        now = time.monotonic()
                        if waiting_since is None:
                            waiting_since, next_note = now, now + self.cfg.wait_note_s
                            self.log(f"{'lost' if connected else 'waiting for'} Redis at {url} ({e}); retrying "
                                     f"every {MAX_BACKOFF_S:g} s or sooner until it answers")
                        elif now >= next_note:
                            next_note = now + self.cfg.wait_note_s
                            self.log(f"still waiting for Redis at {url} after {now - waiting_since:.0f} s ({e})")
                        self._stop.wait(backoff)
                        backoff = min(MAX_BACKOFF_S, backoff * 2)
                        continue
                    raise
        finally:
            self._stop.set()
            self._goodbye()

    def run_once(self) -> int:
        """Reclaim if due, else read jobs (a predict batch per model, at most one plan each), run and
        answer them. Returns jobs handled."""
        now = time.monotonic()
        if now - self._last_reclaim >= self.cfg.reclaim_every_s:
            self._last_reclaim = now
            claimed = self.reclaim()
            if claimed:
                for job in claimed:  # re-delivered jobs run alone: a poison job fails by itself
                    self._process([job])
                return len(claimed)
        groups = self._read()
        for jobs in groups:
            self._process(jobs)
        return sum(len(g) for g in groups)

    def _read(self) -> list[list[StreamEntry]]:
        models = list(self.cfg.models)
        self._rr = (self._rr + 1) % len(models)
        models = models[self._rr :] + models[: self._rr]  # fairness between models
        # COUNT 1 per stream: a worker never holds plans (or predicts) that it is not about to run
        streams = {self.keys.stream(kind, m): ">" for m in models for kind in self._kinds()}
        resp = self.r.xreadgroup(GROUP, self.cfg.worker_id, streams, count=1, block=self.cfg.block_ms)
        groups = []
        for key, entries in resp or []:
            key = _s(key)
            kind, model = self.keys.parse_stream(key)
            jobs = [StreamEntry(model, _s(eid), f, kind=kind) for eid, f in entries]
            if jobs and kind == PREDICT:
                jobs = self._fill_batch(key, model, jobs)
            if jobs:
                groups.append(jobs)
        return groups

    def _fill_batch(self, key: str, model: str, jobs: list[StreamEntry]) -> list[StreamEntry]:
        # the batching window: poll without BLOCK (Redis times blocked reads out only at its
        # cron resolution, ~100 ms at hz 10, far coarser than a few-ms window)
        deadline = time.monotonic() + self.cfg.batch_window_ms / 1e3
        while len(jobs) < self.cfg.max_batch_size:
            more = self.r.xreadgroup(GROUP, self.cfg.worker_id, {key: ">"}, count=self.cfg.max_batch_size - len(jobs))
            if more and more[0][1]:
                jobs += [StreamEntry(model, _s(eid), f) for eid, f in more[0][1]]
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(left, 0.001))
        return jobs

    def _process(self, jobs: list[StreamEntry]) -> None:
        model, kind = jobs[0].model, jobs[0].kind
        stream = self.keys.stream(kind, model)
        with self._lock:
            self._inflight[stream] = [j.entry_id for j in jobs]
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
            if kind == PLAN:
                for j, p in zip(runnable, payloads):
                    self._run_plan(stream, j, p)
                return
            # split by cost bound, run each sub-batch in one runner call
            for group in _split_by_cost(runnable, payloads, self.cfg.max_batch_cost):
                self._run_batch(stream, model, group)
        finally:
            with self._lock:
                self._inflight.pop(stream, None)

    def _run_plan(self, stream: str, job: StreamEntry, spec: Any) -> None:
        again = f" (delivery {job.deliveries})" if job.deliveries > 1 else ""
        self.log(f"plan job {job.id} for model {job.model}: running{again}")
        t0 = time.monotonic()
        try:
            result = self.plan_runner(job.model, spec, _RedisPlanContext(self, job))
        except Exception as e:  # noqa: BLE001 - stays pending: redelivered, then dead-lettered
            self.stats["errors"] += 1
            self.log(f"plan job {job.id}: the runner failed: {type(e).__name__}: {e}")
            return
        self.stats["plans"] += 1
        outcome = type(result).__name__ if isinstance(result, BaseException) else "done"
        self.log(f"plan job {job.id}: {outcome} in {time.monotonic() - t0:.2f} s")
        self._answer(stream, [(job, result)])

    def _run_batch(self, stream: str, model: str, group: list[tuple[StreamEntry, Any]]) -> None:
        try:
            results = self.runner(model, [p for _, p in group])
            if len(results) != len(group):
                raise RuntimeError(f"runner returned {len(results)} results for {len(group)} jobs")
        except Exception:  # noqa: BLE001 - the batch failed as a whole
            self.stats["errors"] += 1
            if len(group) > 1:
                for item in group:  # isolate the culprit
                    self._run_batch(stream, model, [item])
            # a single failing job stays pending (not acked): redelivered after claim_idle_s,
            # dead-lettered after max_deliveries
            else:
                with self._lock:
                    ids = self._inflight.get(stream, [])
                    if group[0][0].entry_id in ids:
                        ids.remove(group[0][0].entry_id)
            return
        self.stats["batches"] += 1
        self.stats["jobs"] += len(group)
        self._answer(stream, [(j, r) for (j, _), r in zip(group, results)])

    def _answer(self, stream: str, answers: list[tuple[StreamEntry, Any]], dead: bool = False) -> None:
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
    def reclaim(self) -> list[StreamEntry]:
        """Take over entries idle past ``claim_idle_s``; dead-letter the over-delivered; trim."""
        claimed: list[StreamEntry] = []
        idle_ms = int(self.cfg.claim_idle_s * 1000)
        for m, kind in [(m, kind) for m in self.cfg.models for kind in self._kinds()]:
            stream = self.keys.stream(kind, m)
            resp = self.r.xautoclaim(stream, GROUP, self.cfg.worker_id, idle_ms, "0-0", count=self.cfg.max_batch_size)
            entries = resp[1] if len(resp) > 1 else []
            entries = [(eid, f) for eid, f in entries if f]
            if entries:
                ids = {_s(eid) for eid, _ in entries}
                pend = self.r.xpending_range(stream, GROUP, min="-", max="+", count=10_000, consumername=self.cfg.worker_id)
                counts = {_s(p["message_id"]): int(p["times_delivered"]) for p in pend if _s(p["message_id"]) in ids}
                dead = []
                for eid, f in entries:
                    job = StreamEntry(m, _s(eid), f, counts.get(_s(eid), 1), kind)
                    if job.deliveries > self.cfg.max_deliveries:
                        dead.append(job)
                    else:
                        claimed.append(job)
                if dead:
                    self.stats["dead"] += len(dead)
                    err = [(j, JobFailed(f"job {j.id} failed on {j.deliveries - 1} deliveries; moved to the dead-letter "
                                         f"stream {self.keys.dead(m)}", j.deliveries - 1)) for j in dead]
                    self._answer(stream, err, dead=True)
            self.trim(stream)
        self.stats["reclaimed"] += len(claimed)
        return claimed

    def trim(self, stream: str) -> int:
        """Remove acknowledged entries only: everything below the oldest pending / undelivered one."""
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


def _split_by_cost(jobs: list[StreamEntry], payloads: list, bound: int):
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




class _RedisPlanContext:
    """A plan running on this worker: progress goes to its API's reply stream, cancellation is its
    cancel key (checked before each batched prediction: one GET, well under a millisecond)."""

    def __init__(self, worker: Worker, job: StreamEntry):
        self.worker = worker
        self.job = job

    def report(self, progress: dict) -> None:
        reply = self.job.fields.get(b"r")
        if not reply:
            return
        try:
            self.worker.r.xadd(reply, {"id": self.job.id, "progress": json.dumps(progress)},
                               maxlen=self.worker.cfg.reply_maxlen, approximate=True)
        except Exception:  # noqa: BLE001 - a lost report is not worth failing the plan for
            pass

    def cancelled(self) -> bool:
        try:
            if self.worker.r.exists(self.worker.keys.cancel(self.job.id)):
                return True
            return time.time() > float(self.job.fields.get(b"dl", b"inf"))
        except Exception:  # noqa: BLE001 - Redis away: keep planning, the answer is retried later
            return False
