"""Redis Streams backend + workers against a real Redis (127.0.0.1:6379, or one started here).

Without Redis these tests skip, except under CI=true where they fail.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from conftest import redis_key_prefix, start_private_redis, stop_process

redis = pytest.importorskip("redis")

from lgbnd_service import jobcodec  # noqa: E402
from lgbnd_service.redis_queue import (  # noqa: E402
    BackendUnavailable,
    JobFailed,
    Keys,
    RedisStreamsBackend,
    Worker,
    WorkerConfig,
)

URL = os.environ.get("LGBND_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def prefix():
    yield from redis_key_prefix(URL, "lgbnd-test")


def start_worker(url, prefix, worker_id, *extra, claim_idle=1.0, max_batch=4):
    cmd = [sys.executable, "-m", "lgbnd_service.commands.worker", "--redis", url, "--prefix", prefix, "--runner", "synthetic",
           "--model", "m", "--worker-id", worker_id, "--heartbeat-s", "0.2", "--claim-idle-s", str(claim_idle),
           "--max-batch-size", str(max_batch), "--batch-window-ms", "20", *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


async def wait_for(cond, timeout=20.0, what="condition"):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def make_backend(url, prefix, **kw):
    return RedisStreamsBackend(url, prefix=prefix, required_models=("m",), refresh_s=0.1, **kw)


# -- codec ------------------------------------------------------------------------------
def test_codec_roundtrip_engine_types_and_errors():
    from lgbnd_service.engine import Grid, PredictJob, RequestError

    pos = np.random.default_rng(0).normal(size=(50, 3))
    job = PredictJob("m", pos, "world", np.zeros((4, 6)), Grid(0.025, (0.0, -1.5), (8, 9)), per_step=True, cost=7)
    out = jobcodec.decode(jobcodec.encode({"job": job, "nan": float("nan"), "b": b"\x00\x01", "$k": (1, None)}))
    j = out["job"]
    assert isinstance(j, PredictJob) and j.grid == job.grid and j.cost == 7 and j.per_step
    assert j.positions.dtype == np.float64 and np.array_equal(j.positions, pos)
    assert np.isnan(out["nan"]) and out["b"] == b"\x00\x01" and out["$k"] == (1, None)
    e = jobcodec.decode(jobcodec.encode(RequestError("terrain.heightmap", "bad", 413)))
    assert isinstance(e, RequestError) and (e.field, e.message, e.status) == ("terrain.heightmap", "bad", 413)
    blob = jobcodec.encode([1])
    with pytest.raises(jobcodec.CodecError):
        jobcodec.decode(blob[:3] + bytes([9]) + blob[4:])  # unknown version
    with pytest.raises(jobcodec.CodecError):
        jobcodec.encode(object())


# -- two workers in separate processes share the load -------------------------------------
def test_two_workers_share_load(prefix):
    procs = [start_worker(URL, prefix, f"w{i}") for i in range(2)]

    async def main():
        b = make_backend(URL, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.held_models().get("m") == 2, what="two workers")
            assert b.ready
            tickets = [b.submit("m", {"x": i, "sleep": 0.05}, 1, 30) for i in range(40)]
            return await asyncio.gather(*(t.future for t in tickets))
        finally:
            await b.stop()

    try:
        results = asyncio.run(main())
    finally:
        for p in procs:
            stop_process(p)
    assert [r["y"] for r in results] == [2 * i for i in range(40)]
    by_worker = {}
    for r in results:
        by_worker[r["worker"]] = by_worker.get(r["worker"], 0) + 1
    assert len(by_worker) == 2 and min(by_worker.values()) >= 4, by_worker
    assert max(r["batch"] for r in results) > 1  # jobs were batched


# -- SIGKILL in the middle of a batch: no job lost -------------------------------------------
def test_killed_worker_loses_no_job(prefix):
    keys = Keys(prefix)
    r = redis.Redis.from_url(URL)
    slow = start_worker(URL, prefix, "doomed", max_batch=4)
    other = None

    async def main():
        nonlocal other
        b = make_backend(URL, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.ready, what="worker")
            tickets = [b.submit("m", {"x": i, "sleep": 1.0}, 1, 60) for i in range(8)]

            def doomed_busy():
                try:
                    return any(c["name"] == b"doomed" and c["pending"] > 0 for c in r.xinfo_consumers(keys.jobs("m"), "workers"))
                except redis.ResponseError:
                    return False

            await wait_for(doomed_busy, what="the doomed worker to start a batch")
            slow.send_signal(signal.SIGKILL)  # mid-batch: its entries stay pending
            slow.wait()
            other = start_worker(URL, prefix, "rescuer", max_batch=8, claim_idle=1.0)
            results = await asyncio.wait_for(asyncio.gather(*(t.future for t in tickets)), 60)
            # acknowledged entries are trimmed away, unprocessed ones never are
            await wait_for(lambda: r.xlen(keys.jobs("m")) <= 1, what="stream trim")
            return results
        finally:
            await b.stop()

    try:
        results = asyncio.run(main())
    finally:
        stop_process(slow)
        if other is not None:
            stop_process(other)
    assert sorted(x["y"] for x in results) == [2 * i for i in range(8)]
    assert all(x["worker"] == other.pid for x in results)  # the dead worker answered none


@contextmanager
def worker_thread(runner, cfg: WorkerConfig):
    """A ``Worker`` running in a background thread; stopped and joined on exit."""
    worker = Worker(runner, cfg)
    th = threading.Thread(target=worker.run_forever, daemon=True)
    th.start()
    try:
        yield worker
    finally:
        worker.stop()
        th.join(10)


# -- the device in the heartbeat (issue 34) ---------------------------------------------------------
def test_heartbeat_says_the_device_and_readyz_lists_them(prefix):
    """A worker's heartbeat carries the device its models run on and its name; the API's backend counts the
    live workers per device (its /readyz says "devices")."""
    import json

    keys = Keys(prefix)
    r = redis.Redis.from_url(URL)
    cfg = WorkerConfig(URL, prefix, ("m",), heartbeat_s=0.1, block_ms=100, worker_id="gpu-worker",
                       device="cuda:0", device_name="Test GPU")
    cpu = start_worker(URL, prefix, "cpu-worker", "--device", "cpu")  # `lgbnd worker` resolves and reports its own

    async def main():
        b = make_backend(URL, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.held_models().get("m") == 2, what="both workers' heartbeats")
            return b.describe()
        finally:
            await b.stop()

    try:
        with worker_thread(lambda model, payloads: [], cfg):
            described = asyncio.run(main())
            beat = json.loads(r.get(keys.worker("gpu-worker")))
        cpu_beat = json.loads(r.get(keys.worker("cpu-worker")))
    finally:
        stop_process(cpu)
    from lgbnd.model.machine import cpu_name

    assert (beat["device"], beat["device_name"]) == ("cuda:0", "Test GPU")
    assert (cpu_beat["device"], cpu_beat["device_name"]) == ("cpu", cpu_name())
    assert described["devices"] == {"cuda:0 (Test GPU)": 1, f"cpu ({cpu_name()})": 1}, described
    started = cpu.stderr.read().decode().splitlines()[0]
    assert started.startswith("lgbnd worker cpu-worker: models ['m'] on cpu (") and f"queue {prefix}@" in started


# -- poison job: dead letter + error, batch mates unharmed -------------------------------------
def test_poison_job_goes_to_dead_letter(prefix):
    keys = Keys(prefix)
    cfg = WorkerConfig(URL, prefix, ("m",), max_batch_size=8, batch_window_ms=50, heartbeat_s=0.1,
                       claim_idle_s=0.5, reclaim_every_s=0.2, max_deliveries=3)
    from lgbnd_service.redis_queue import synthetic_runner


    async def main():
        b = make_backend(URL, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.ready, what="worker")
            good = [b.submit("m", {"x": i}, 1, 30) for i in range(3)]
            bad = b.submit("m", {"x": 99, "poison": True}, 1, 30)
            good_results = await asyncio.gather(*(t.future for t in good))
            with pytest.raises(JobFailed) as info:
                await asyncio.wait_for(bad.future, 20)
            return good_results, info.value
        finally:
            await b.stop()

    with worker_thread(synthetic_runner, cfg):
        good_results, err = asyncio.run(main())
    assert [g["y"] for g in good_results] == [0, 2, 4]
    assert err.deliveries == 3 and "dead-letter" in str(err)
    r = redis.Redis.from_url(URL)
    dead = r.xrange(keys.dead("m"))
    assert len(dead) == 1 and jobcodec.decode(dead[0][1][b"p"])["x"] == 99
    assert r.xpending(keys.jobs("m"), "workers")["pending"] == 0


# -- deadline: a timed-out job never reaches the model ------------------------------------------
def test_expired_jobs_are_dropped_unrun(prefix):
    seen = []

    def runner(model, payloads):
        seen.extend(p["x"] for p in payloads)
        time.sleep(max(p.get("sleep", 0) for p in payloads))
        return [{"y": p["x"]} for p in payloads]

    cfg = WorkerConfig(URL, prefix, ("m",), max_batch_size=1, batch_window_ms=0, heartbeat_s=0.1, block_ms=100)

    async def main():
        b = make_backend(URL, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.ready, what="worker")
            first = b.submit("m", {"x": 1, "sleep": 1.0}, 1, 30)
            late = [b.submit("m", {"x": 10 + i}, 1, 0.3) for i in range(3)]
            for t in late:
                with pytest.raises(TimeoutError):
                    await t.future
            await first.future
            after = b.submit("m", {"x": 2}, 1, 30)
            assert (await after.future)["y"] == 2
        finally:
            await b.stop()

    with worker_thread(runner, cfg) as worker:
        asyncio.run(main())
    assert seen == [1, 2] and worker.stats["dropped"] == 3


# -- Redis restart ----------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_redis_restart_is_tolerated():
    port = _free_port()
    url = f"redis://127.0.0.1:{port}/0"
    prefix = "lgbnd-restart"
    server = start_private_redis(port)
    worker = start_worker(url, prefix, "w", claim_idle=1.0)

    async def main():
        nonlocal server
        b = make_backend(url, prefix)
        await b.start()
        try:
            await wait_for(lambda: b.ready, what="worker")
            assert (await b.submit("m", {"x": 1}, 1, 30).future)["y"] == 2
            inflight = [b.submit("m", {"x": 10 + i, "sleep": 0.5}, 1, 60) for i in range(4)]
            await asyncio.sleep(0.2)
            server.send_signal(signal.SIGTERM)  # nothing kept on disk: the restarted Redis is empty
            server.wait(10)
            await wait_for(lambda: not b.ready, what="backend to notice")
            with pytest.raises(BackendUnavailable) as info:
                b.submit("m", {"x": 2}, 1, 30)
            assert "unavailable" in str(info.value) and info.value.retry_after >= 1
            await asyncio.sleep(0.5)
            server = start_private_redis(port)
            await wait_for(lambda: b.ready, timeout=30, what="recovery")
            assert (await b.submit("m", {"x": 3}, 1, 30).future)["y"] == 6
            res = await asyncio.wait_for(asyncio.gather(*(t.future for t in inflight)), 30)
            assert [x["y"] for x in res] == [20, 22, 24, 26]  # accepted jobs survived the restart
        finally:
            await b.stop()

    try:
        asyncio.run(main())
    finally:
        stop_process(worker)
        server.kill()
        server.wait()


def test_a_worker_holds_random_weights_only_when_asked(prefix, tmp_path):
    """`lgbnd worker --models-dir EMPTY` stops in one line naming the folder; with --random-init it holds the
    untrained model, says so, and names it in its start-up line."""
    empty = tmp_path / "empty"
    empty.mkdir()
    cmd = [sys.executable, "-m", "lgbnd.cli", "worker", "--redis", URL, "--prefix", prefix,
           "--models-dir", str(empty), "--heartbeat-s", "0.2"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    refused = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and str(empty) in refused.stderr, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    worker = subprocess.Popen(cmd + ["--random-init"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any("models ['random-init']" in line for line in lines):
            lines.append(worker.stderr.readline())
        text = "".join(lines)
        assert "models ['random-init']" in text and "randomly initialised (untrained)" in text, text
    finally:
        worker.terminate()
        worker.wait(timeout=60)


# -- plan jobs: the elapsed time of a cancelled plan (issue 35) ---------------------------------------------
def _held_plan(model, spec, context):
    """A plan that reports once, as ModelRunner.run_plan does when it starts, then runs until it is cancelled."""
    from lgbnd_service.plans import PlanCancelled

    context.report({"iterations": 0, "rollouts": 0, "best_score": None, "elapsed_s": 0.0, "started_at": time.time()})
    t0 = time.monotonic()
    while not context.cancelled() and time.monotonic() - t0 < 30:
        time.sleep(0.02)
    return PlanCancelled("the plan was cancelled")


class _HeldPlans:
    """A runner that runs no predictions and plans as ``_held_plan`` does."""

    def __call__(self, model, payloads):
        return []

    run_plan = staticmethod(_held_plan)


@pytest.mark.parametrize("backend", ["inprocess", "redis"])
def test_a_cancelled_plan_job_never_shows_less_time_than_it_ran(backend, request):
    """progress.elapsed_s of a plan job only grows: while it runs it is the time since it started; cancelled, it is
    the time it ran until then, not the elapsed time of its last progress report (it went from 4.32 s running to
    2.86 s cancelled), with the in-process batcher and with Redis workers alike."""
    from lgbnd_service.batching import InProcessBatcher
    from lgbnd_service.config import Settings
    from lgbnd_service.plans import PlanManager, PlanSpec
    from lgbnd_types import Heightmap

    spec = PlanSpec(model="m", positions=np.zeros((1, 3)), frame_id="world",
                    target=Heightmap(np.zeros((2, 2), np.float32), 0.1), mask=None, state="empty", tool_pose=None,
                    budget=30.0, batch_size=1, iterations=None, seed=0, workspace=None, tool_box=None, encoding="values")

    async def main(b):
        await b.start()
        try:
            if backend == "redis":
                await wait_for(lambda: b.ready, what="worker")
            jobs = PlanManager(b, Settings())
            job = jobs.submit(spec)
            await wait_for(lambda: job.state == "running", what="the plan to start")
            await asyncio.sleep(0.6)
            running = job.view().progress.elapsed_s
            jobs.cancel(job.id)
            await asyncio.wait_for(jobs.wait(job), 10)
            return running, job.view()
        finally:
            await b.stop()

    if backend == "inprocess":
        running, final = asyncio.run(main(InProcessBatcher(_HeldPlans())))
    else:
        prefix = request.getfixturevalue("prefix")
        cfg = WorkerConfig(URL, prefix, ("m",), heartbeat_s=0.1, block_ms=100)
        with worker_thread(_HeldPlans(), cfg):
            running, final = asyncio.run(main(make_backend(URL, prefix)))
    assert running >= 0.5
    assert final.state == "cancelled" and final.progress.elapsed_s >= running, (running, final.progress)
    assert final.progress.elapsed_s == pytest.approx(final.finished_at - final.started_at)


# -- a worker waiting for Redis says so (issue 35) ------------------------------------------------------------
def test_a_worker_says_it_is_waiting_for_redis_and_when_it_answers():
    """Redis out of reach at the start: the worker says it waits and retries, says so again while it lasts, and
    says when Redis answers (it printed its start-up line and then nothing for as long as Redis stayed away)."""
    port = _free_port()
    url = f"redis://:secret@127.0.0.1:{port}/0"
    said: list[str] = []
    cfg = WorkerConfig(url, "lgbnd-wait", ("m",), heartbeat_s=0.1, block_ms=100, wait_note_s=0.3)
    worker = Worker(lambda model, payloads: [], cfg, log=said.append)
    th = threading.Thread(target=worker.run_forever, daemon=True)
    th.start()
    server = None
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not any(s.startswith("still waiting") for s in said):
            time.sleep(0.05)
        assert said and said[0].startswith(f"waiting for Redis at redis://***@127.0.0.1:{port}/0 ("), said
        assert "retrying every 2 s or sooner until it answers" in said[0] and "secret" not in " ".join(said), said
        assert any(s.startswith(f"still waiting for Redis at redis://***@127.0.0.1:{port}/0 after ") for s in said), said
        server = start_private_redis(port, password="secret")
        while time.monotonic() < deadline + 20 and not any(s.startswith("connected") for s in said):
            time.sleep(0.05)
        assert said[-1].startswith(f"connected to Redis at redis://***@127.0.0.1:{port}/0 after "), said
    finally:
        worker.stop()
        th.join(10)
        if server is not None:
            server.kill()
            server.wait()


def test_worker_module_on_an_unreachable_redis_says_it_waits_and_bad_input_is_one_line():
    """`python -m lgbnd_service.commands.worker` (as the deployments run it) on a Redis nobody listens on: the
    start-up line, then that it waits for Redis, at once; bad input there is one line and exit 2, no traceback."""
    cmd = [sys.executable, "-m", "lgbnd_service.commands.worker", "--redis", "redis://127.0.0.1:1/0", "--runner",
           "synthetic", "--model", "m"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for extra, names in ((["--runner", "nosuchmodule:run"], "--runner nosuchmodule:run"),
                         (["--runner", "bogus"], "--runner"), (["--threads", "0"], "--threads")):
        refused = subprocess.run(cmd + extra, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        lines = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and len(lines) == 1 and names in lines[0], refused.stderr
    worker = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        started, waiting = worker.stderr.readline(), worker.stderr.readline()  # the worker retries until stopped
        assert "models ['m']" in started and "queue lgbnd@redis://127.0.0.1:1/0" in started, started
        assert "waiting for Redis at redis://127.0.0.1:1/0 (" in waiting and "retrying" in waiting, waiting
    finally:
        worker.terminate()
        worker.wait(timeout=60)
    assert worker.returncode == 0 and "stopped" in worker.stderr.read()
