"""The Redis key schema of the job queue, and what every side stores under it.

Keys (``P`` = the key prefix, default ``lgbnd``; ``M`` = a model name):

* ``P:jobs:M``      stream of predict jobs for model M, consumer group ``workers``. Entry fields:
  ``id`` (job id), ``r`` (reply stream of the submitting API), ``dl`` (deadline, unix seconds),
  ``t`` (enqueue time, unix seconds), ``c`` (cost), ``v`` (codec version), ``p`` (payload,
  ``jobcodec`` bytes).
* ``P:plans:M``     stream of plan jobs for model M (same group and fields); a worker takes one
  at a time, so a long plan never holds back other workers' share.
* ``P:result:JOB``  the encoded result envelope, ``SET NX EX result_ttl`` (first write wins,
  so a duplicate delivery is harmless).
* ``P:replies:API`` small notification stream per API instance: ``id`` = job id, and for a plan's
  progress report also ``progress`` (JSON). The API's reader task XREADs it, GETs the result keys
  and resolves the waiting futures. A reader that was disconnected resumes from its last seen
  entry, so no notification is lost.
* ``P:cancel:JOB``  set by the API when a request is cancelled or timed out; workers drop
  such jobs (and jobs past their deadline) before they cost model time, and a running plan
  stops at its next batched prediction.
* ``P:dead:M``      dead-letter stream: jobs delivered more than ``max_deliveries`` times.
* ``P:worker:W``    heartbeat (JSON: models, their metadata, pid, host) with a TTL; ``P:workers``
  is the set of worker ids (stale members are skipped and removed).
"""

from __future__ import annotations

import time
from typing import Any

from lgbnd_service import jobcodec
from lgbnd_service.batching import BackendUnavailable

GROUP = "workers"
PREDICT, PLAN = "jobs", "plans"  # the two job stream kinds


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
        return f"{self.prefix}:{PREDICT}:{model}"

    def plans(self, model: str) -> str:
        return f"{self.prefix}:{PLAN}:{model}"

    def stream(self, kind: str, model: str) -> str:
        return f"{self.prefix}:{kind}:{model}"

    def parse_stream(self, key: str) -> tuple[str, str]:
        """``(kind, model)`` of a job stream key."""
        kind, _, model = key[len(self.prefix) + 1 :].partition(":")
        return kind, model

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


def to_local_clock(value: Any, clock, fields: tuple[str, ...]) -> None:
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


def is_connection_error(e: BaseException) -> bool:
    import redis.exceptions as rex

    return isinstance(e, (rex.ConnectionError, rex.TimeoutError, ConnectionError, OSError))


def safe_url(url: str) -> str:
    """A Redis URL fit to print: its credentials hidden."""
    head, at, tail = url.rpartition("@")
    return ("redis://***@" + tail) if at else url


def text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)
