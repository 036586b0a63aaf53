"""Queue / batcher backends: the one seam between the endpoints and the models.

Every model call goes through a ``BatchBackend``: predict jobs (``submit``, batched) and plan
jobs (``submit_plan``, one at a time, with progress reports and cancellation). Two backends:

* ``InProcessBatcher`` groups queued predict jobs of the same model into batches (at most
  ``max_batch_size`` jobs and ``max_batch_particles`` summed job costs, waiting at most
  ``max_wait_ms`` for more after the first) and hands each batch to the runner in one model
  thread, off the event loop; plan jobs run in a plan thread of their own.
* ``lgbnd_service.redis_queue.RedisStreamsBackend`` XADDs jobs to Redis Streams served by
  ``lgbnd worker`` processes and resolves the futures from a reply stream.

Both hand jobs to the same runner (``lgbnd_service.runner.ModelRunner``): ``runner(key,
payloads)`` for a predict batch, ``runner.run_plan(key, payload, context)`` for a plan.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import concurrent.futures
import time
from dataclasses import dataclass, field
import threading
from typing import Any, Callable, Protocol


class QueueFull(RuntimeError):
    """The bounded queue is full; the caller should retry after ``retry_after`` seconds."""

    def __init__(self, retry_after: int):
        super().__init__("the request queue is full; retry later")
        self.retry_after = retry_after


class BackendUnavailable(QueueFull):
    """The job queue (or a worker for the model) is not reachable: the API answers 503 + Retry-After."""

    def __init__(self, message: str, retry_after: int = 1):
        super().__init__(retry_after)
        self.args = (message,)
        self.message = message

    def __str__(self) -> str:
        return self.message


@dataclass(eq=False)  # identity: tickets live in sets
class Ticket:
    key: str  # jobs batch together only with the same key (the model name)
    payload: Any
    cost: int
    deadline: float  # time.monotonic() after which the job is dropped unrun
    future: asyncio.Future
    enqueued: float = field(default_factory=time.monotonic)
    on_progress: Callable[[dict], None] | None = None  # plan jobs: called in the event loop per report

    def cancel(self) -> None:
        if not self.future.done():
            self.future.cancel()


# runner(key, payloads) -> one result or exception per payload (runs in a worker thread)
Runner = Callable[[str, list], list]


class PlanContext(Protocol):
    """What a running plan sees of its queue: where progress goes, whether it was cancelled."""

    def report(self, progress: dict) -> None: ...

    def cancelled(self) -> bool: ...


# plan_runner(key, payload, context) -> the result, or an exception (as a value) for the caller
PlanRunner = Callable[[str, Any, PlanContext], Any]


class BatchBackend(abc.ABC):
    @abc.abstractmethod
    async def start(self) -> None: ...

    @abc.abstractmethod
    async def stop(self) -> None: ...

    @abc.abstractmethod
    def submit(self, key: str, payload: Any, cost: int, timeout_s: float) -> Ticket:
        """Enqueue a job; raises ``QueueFull``. Await ``ticket.future``; ``ticket.cancel()`` drops it."""

    @abc.abstractmethod
    def submit_plan(self, key: str, payload: Any, timeout_s: float, on_progress: Callable[[dict], None],
                    job_id: str | None = None) -> Ticket:
        """Enqueue a plan job: ``on_progress(dict)`` gets its reports, ``ticket.cancel()`` stops it;
        ``job_id``: the API's id of the job (so the workers' logs name it)."""

    @abc.abstractmethod
    def depth(self) -> int: ...

    @property
    @abc.abstractmethod
    def ready(self) -> bool: ...

    name = "inprocess"

    def not_ready_reason(self) -> str:
        """Why ``ready`` is False (for ``/readyz``)."""
        return "the batcher is not running"

    def describe(self) -> dict:
        """Extra facts for ``/readyz`` (e.g. the workers of a queue backend)."""
        return {}


class Hooks:
    """Metric callbacks (no-ops by default)."""

    def batch(self, size: int, cost: int, seconds: float) -> None: ...

    def dropped(self, reason: str) -> None: ...

    def depth(self, n: int) -> None: ...


class InProcessBatcher(BatchBackend):
    def __init__(
        self,
        runner: Runner,
        max_batch_size: int = 32,
        max_wait_ms: float = 5.0,
        max_batch_particles: int = 400_000,
        queue_size: int = 256,
        retry_after_s: int = 1,
        hooks: Hooks | None = None,
        executor: concurrent.futures.Executor | None = None,
        plan_runner: PlanRunner | None = None,
    ):
        self.runner = runner
        self.plan_runner = plan_runner or getattr(runner, "run_plan", None)
        self._plan_executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lgbnd-plan")
        self._plans: set[Ticket] = set()
        self.max_batch_size = max(1, int(max_batch_size))
        self.max_wait = max_wait_ms / 1e3
        self.max_batch_particles = int(max_batch_particles)
        self.queue_size = int(queue_size)
        self.retry_after_s = retry_after_s
        self.hooks = hooks or Hooks()
        self._pending: collections.deque[Ticket] = collections.deque()
        self._wakeup: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._executor = executor or concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lgbnd-model")
        self._own_executor = executor is None
        self._busy = 0

    # -- interface ---------------------------------------------------------------
    async def start(self) -> None:
        self._wakeup = asyncio.Event()
        self._task = asyncio.create_task(self._loop(), name="lgbnd-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        for t in list(self._pending) + list(self._plans):
            t.cancel()
        self._pending.clear()
        self._plan_executor.shutdown(wait=False, cancel_futures=True)
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
        close = getattr(self.runner, "close", None)  # e.g. the planner's worker processes
        if close is not None:
            close()

    @property
    def ready(self) -> bool:
        return self._task is not None and not self._task.done()

    def depth(self) -> int:
        return len(self._pending)

    def submit(self, key: str, payload: Any, cost: int, timeout_s: float) -> Ticket:
        self._purge()
        if len(self._pending) >= self.queue_size:
            self.hooks.dropped("queue_full")
            raise QueueFull(self.retry_after_s)
        loop = asyncio.get_running_loop()
        ticket = Ticket(key, payload, int(cost), time.monotonic() + timeout_s, loop.create_future())
        self._pending.append(ticket)
        self.hooks.depth(len(self._pending))
        self._wakeup.set()
        return ticket

    def submit_plan(self, key: str, payload: Any, timeout_s: float, on_progress: Callable[[dict], None],
                    job_id: str | None = None) -> Ticket:
        if self.plan_runner is None:
            raise BackendUnavailable("this backend's runner does not run plans")
        loop = asyncio.get_running_loop()
        ticket = Ticket(key, payload, 0, time.monotonic() + timeout_s, loop.create_future(), on_progress=on_progress)
        context = _ThreadPlanContext(loop, ticket)
        self._plans.add(ticket)

        def run() -> None:
            if context.cancelled():
                return
            try:
                result = self.plan_runner(key, payload, context)
            except Exception as e:  # noqa: BLE001 - the runner failed: this plan only
                result = e
            loop.call_soon_threadsafe(_resolve, ticket, result)

        self._plan_executor.submit(run)
        ticket.future.add_done_callback(lambda f: self._plans.discard(ticket))
        return ticket

    # -- internals -----------------------------------------------------------------
    def _purge(self) -> None:
        """Drop jobs whose caller went away or whose deadline passed: they never cost model time."""
        now = time.monotonic()
        keep = collections.deque()
        for t in self._pending:
            if t.future.cancelled():
                self.hooks.dropped("cancelled")
            elif now > t.deadline:
                self.hooks.dropped("timeout")
                t.future.set_exception(TimeoutError("the request timed out in the queue"))
            else:
                keep.append(t)
        self._pending = keep
        self.hooks.depth(len(keep))

    def _take_batch(self) -> list[Ticket]:
        self._purge()
        if not self._pending:
            return []
        first = self._pending.popleft()
        batch, cost = [first], first.cost
        rest = collections.deque()
        while self._pending and len(batch) < self.max_batch_size:
            t = self._pending.popleft()
            if t.key == first.key and cost + t.cost <= self.max_batch_particles:
                batch.append(t)
                cost += t.cost
            else:
                rest.append(t)
        rest.extend(self._pending)
        self._pending = rest
        self.hooks.depth(len(rest))
        return batch

    def _batch_open(self, first: Ticket) -> bool:
        """Whether more compatible jobs could still join the batch led by ``first``."""
        same = [t for t in self._pending if t.key == first.key and not t.future.cancelled()]
        return len(same) < self.max_batch_size

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self._pending:
                self._wakeup.clear()
                await self._wakeup.wait()
            # wait up to max_wait after the oldest job arrived for the batch to fill
            if self._pending and self.max_batch_size > 1:
                first = self._pending[0]
                while self._batch_open(first):
                    remaining = first.enqueued + self.max_wait - time.monotonic()
                    if remaining <= 0:
                        break
                    self._wakeup.clear()
                    try:
                        await asyncio.wait_for(self._wakeup.wait(), remaining)
                    except asyncio.TimeoutError:
                        break
            batch = self._take_batch()
            if not batch:
                continue
            t0 = time.monotonic()
            self._busy += 1
            try:
                results = await loop.run_in_executor(
                    self._executor, self.runner, batch[0].key, [t.payload for t in batch]
                )
            except Exception as e:  # noqa: BLE001 - the runner itself failed: fail this batch only
                results = [e] * len(batch)
            finally:
                self._busy -= 1
            self.hooks.batch(len(batch), sum(t.cost for t in batch), time.monotonic() - t0)
            for t, r in zip(batch, results):
                if t.future.done():
                    continue
                if isinstance(r, BaseException):
                    t.future.set_exception(r)
                else:
                    t.future.set_result(r)


def _resolve(ticket: Ticket, result: Any) -> None:
    if ticket.future.done():
        return
    if isinstance(result, BaseException):
        ticket.future.set_exception(result)
    else:
        ticket.future.set_result(result)


class _ThreadPlanContext:
    """A plan running in this process: reports go to the event loop, cancellation is the ticket's."""

    def __init__(self, loop: asyncio.AbstractEventLoop, ticket: Ticket):
        self.loop = loop
        self.ticket = ticket
        self._cancelled = threading.Event()
        ticket.future.add_done_callback(lambda f: self._cancelled.set())  # cancelled, timed out or shut down

    def report(self, progress: dict) -> None:
        if self.ticket.on_progress is not None and not self._cancelled.is_set():
            self.loop.call_soon_threadsafe(self.ticket.on_progress, dict(progress))

    def cancelled(self) -> bool:
        return self._cancelled.is_set()
