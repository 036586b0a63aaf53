"""The in-process batcher and the batched engine, without HTTP (fast)."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from lgbnd.model.dynamics import LGBND
from lgbnd_service.batching import Hooks, InProcessBatcher, QueueFull
from lgbnd_service.engine import Grid, PredictJob, PredictOutcome, run_predict_batch
from lgbnd_types import Heightmap, heightmap_to_particles


class Recorder(Hooks):
    def __init__(self):
        self.batches, self.drops = [], []

    def batch(self, size, cost, seconds):
        self.batches.append((size, cost))

    def dropped(self, reason):
        self.drops.append(reason)


def run(coro):
    return asyncio.run(coro)


def make(runner, **kw):
    hooks = Recorder()
    return InProcessBatcher(runner, hooks=hooks, **kw), hooks


def test_merges_respects_size_and_particle_bounds():
    seen = []

    def runner(key, payloads):
        seen.append(list(payloads))
        return [p * 10 for p in payloads]

    async def go():
        b, hooks = make(runner, max_batch_size=3, max_wait_ms=50, max_batch_particles=100)
        await b.start()
        tickets = [b.submit("m", i, cost=40, timeout_s=5) for i in range(5)]
        out = [await t.future for t in tickets]
        await b.stop()
        return out, hooks

    out, hooks = run(go())
    assert out == [0, 10, 20, 30, 40]
    assert all(len(s) <= 2 for s in seen)  # 3 x 40 > 100 particles
    assert max(len(s) for s in seen) == 2
    assert sum(size for size, _ in hooks.batches) == 5


def test_only_same_model_batches_together():
    seen = []

    def runner(key, payloads):
        seen.append((key, list(payloads)))
        return payloads

    async def go():
        b, _ = make(runner, max_batch_size=8, max_wait_ms=30)
        await b.start()
        ts = [b.submit(k, i, 1, 5) for i, k in enumerate("abab")]
        await asyncio.gather(*(t.future for t in ts))
        await b.stop()

    run(go())
    assert sorted(seen) == [("a", [0, 2]), ("b", [1, 3])]


def test_queue_full_cancelled_and_expired_jobs_never_run():
    ran = []
    gate = threading.Event()

    def runner(key, payloads):
        gate.wait(5)
        ran.extend(payloads)
        return payloads

    async def go():
        b, hooks = make(runner, max_batch_size=1, max_wait_ms=0, queue_size=2, retry_after_s=3)
        await b.start()
        first = b.submit("m", "first", 1, 5)
        await asyncio.sleep(0.05)  # first is running (blocked on the gate)
        gone = b.submit("m", "gone", 1, 5)
        late = b.submit("m", "late", 1, 0.01)
        with pytest.raises(QueueFull) as e:
            b.submit("m", "overflow", 1, 5)
        assert e.value.retry_after == 3
        gone.cancel()
        await asyncio.sleep(0.05)
        gate.set()
        assert await first.future == "first"
        with pytest.raises(TimeoutError):
            await late.future
        ok = b.submit("m", "ok", 1, 5)
        assert await ok.future == "ok"
        await b.stop()
        return hooks

    hooks = run(go())
    assert ran == ["first", "ok"]
    assert "cancelled" in hooks.drops and "timeout" in hooks.drops and "queue_full" in hooks.drops


def test_runner_exception_fails_only_that_batch():
    def runner(key, payloads):
        if "boom" in payloads:
            raise RuntimeError("boom")
        return [ValueError("bad") if p == "bad" else p for p in payloads]

    async def go():
        b, _ = make(runner, max_batch_size=1, max_wait_ms=0)
        await b.start()
        ts = [b.submit("m", p, 1, 5) for p in ("a", "boom", "bad", "b")]
        res = await asyncio.gather(*(t.future for t in ts), return_exceptions=True)
        await b.stop()
        return res

    a, boom, bad, b = run(go())
    assert a == "a" and b == "b"
    assert isinstance(boom, RuntimeError) and isinstance(bad, ValueError)


def _job(positions, path):
    return PredictJob("m", positions, "world", path, Grid(0.025, (0.0, 0.0), (8, 8)), cost=len(positions))


def test_engine_isolates_a_failing_job_and_matches_solo_runs():
    model = LGBND().eval()
    hm = Heightmap(np.full((8, 8), 0.05, np.float32), 0.025)
    pos = heightmap_to_particles(hm, 0.04, 5e5).positions
    path = np.array([[0.08, 0.1, 0.04, 0.0, 0.3, 0.0], [0.09, 0.1, 0.038, 0.0, 0.3, 0.0]])
    bad = path.copy()
    bad[1, 0] = np.nan  # a corrupt job (the service validates this away; the engine must still cope)
    jobs = [_job(pos, path), _job(pos, bad), _job(pos + [1.0, 2.0, 0.0], path + [1.0, 2.0, 0, 0, 0, 0])]
    out = run_predict_batch(model, jobs)
    assert isinstance(out[0], PredictOutcome) and isinstance(out[1], Exception) and isinstance(out[2], PredictOutcome)
    solo = run_predict_batch(model, [_job(pos, path)])[0]
    np.testing.assert_allclose(out[0].final, solo.final, atol=1e-9)
    np.testing.assert_allclose(out[2].final - [1.0, 2.0, 0.0], solo.final, atol=1e-6)  # translation invariant
    assert out[0].roi_sizes == solo.roi_sizes


def test_engine_batch_of_mixed_precisions_answers_each_job_in_its_own(monkeypatch):
    """Jobs asking for fp32 and bf16 share a batch: one rollout per precision, and every answer
    goes back to its own job, in the order of the jobs."""
    model = LGBND().eval()
    hm = Heightmap(np.full((8, 8), 0.05, np.float32), 0.025)
    pos = heightmap_to_particles(hm, 0.04, 5e5).positions
    path = np.array([[0.08, 0.1, 0.04, 0.0, 0.3, 0.0], [0.09, 0.1, 0.038, 0.0, 0.3, 0.0]])
    jobs = [_job(pos, path), _job(pos, path), _job(pos + [1.0, 0.0, 0.0], path + [1.0, 0, 0, 0, 0, 0])]
    jobs[1].precision = "bf16"
    out = run_predict_batch(model, jobs)
    solo = [run_predict_batch(model, [j])[0] for j in jobs]
    for got, want in zip(out, solo):
        np.testing.assert_allclose(got.final, want.final, atol=1e-9)
    assert np.abs(out[1].final - out[0].final).max() > 1e-7  # bf16's answer, not fp32's


def test_engine_merges_into_one_rollout(monkeypatch):
    import lgbnd.model.rollout as lr

    calls = []
    real = lr.rollout

    def spy(model, store, paths):
        calls.append(len(paths))
        return real(model, store, paths)

    monkeypatch.setattr(lr, "rollout", spy)
    model = LGBND().eval()
    hm = Heightmap(np.full((6, 6), 0.05, np.float32), 0.025)
    pos = heightmap_to_particles(hm, 0.03, 5e5).positions
    path = np.array([[0.07, 0.07, 0.04, 0.0, 0.3, 0.0], [0.08, 0.07, 0.04, 0.0, 0.3, 0.0]])
    t0 = time.perf_counter()
    out = run_predict_batch(model, [_job(pos, path) for _ in range(3)])
    assert calls == [3] and all(o.batch_size == 3 for o in out)
    assert time.perf_counter() - t0 < 30
