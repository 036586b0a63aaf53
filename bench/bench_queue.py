"""Queue benchmark: predict-like jobs through Redis Streams (1 and 2 worker processes) versus
the in-process batcher, and the latency the Redis hop adds.

Jobs carry a predict-sized payload (``--particles`` x 3 float64 positions) and get a
heightmap-sized array back; the "model" is the synthetic runner with a GPU-like cost
(``--batch-ms`` per batch + ``--job-ms`` per job), so the numbers measure the queue, not torch.

    python bench/bench_queue.py [--jobs 400] [--redis redis://127.0.0.1:6379/0]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np

from lgbnd_service.batching import InProcessBatcher
from lgbnd_service.redis_queue import RedisStreamsBackend, synthetic_runner

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def payload(i, args):
    rng = np.random.default_rng(i)
    return {"x": i, "sleep": args.batch_ms / 1e3, "sleep_per_job": args.job_ms / 1e3,
            "positions": rng.normal(size=(args.particles, 3)), "blob": np.zeros((64, 64), np.float32)}


async def measure(backend, args, label):
    await backend.start()
    try:
        t0 = time.monotonic()
        while not backend.ready:
            if time.monotonic() - t0 > 30:
                raise RuntimeError(f"{label}: backend not ready")
            await asyncio.sleep(0.05)
        # latency: one request at a time (the batch window and the hop, no queueing)
        lat = []
        for i in range(args.latency_jobs):
            t = time.perf_counter()
            await backend.submit("m", payload(i, args), args.particles, 60).future
            lat.append((time.perf_counter() - t) * 1e3)
        # throughput: all jobs at once, batched
        jobs = [payload(i, args) for i in range(args.jobs)]
        t = time.perf_counter()
        futs = []
        for j in jobs:
            while True:
                try:
                    futs.append(backend.submit("m", j, args.particles, 120).future)
                    break
                except Exception:  # queue full: let it drain
                    await asyncio.sleep(0.005)
        res = await asyncio.gather(*futs)
        wall = time.perf_counter() - t
        assert [r["y"] for r in res] == [2 * i for i in range(args.jobs)]
        batches = np.mean([r["batch"] for r in res])
        return {"label": label, "jobs_per_s": args.jobs / wall, "mean_batch": batches,
                "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99))}
    finally:
        await backend.stop()


def start_workers(n, args, prefix):
    procs = []
    for i in range(n):
        cmd = [sys.executable, "-m", "lgbnd_service.commands.worker", "--redis", args.redis, "--prefix", prefix, "--runner", "synthetic",
               "--model", "m", "--max-batch-size", str(args.max_batch), "--batch-window-ms", str(args.window_ms)]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.DEVNULL))
    return procs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--jobs", type=int, default=400)
    ap.add_argument("--latency-jobs", type=int, default=100)
    ap.add_argument("--particles", type=int, default=3000)
    ap.add_argument("--batch-ms", type=float, default=10.0)
    ap.add_argument("--job-ms", type=float, default=0.5)
    ap.add_argument("--max-batch", type=int, default=32)
    ap.add_argument("--window-ms", type=float, default=5.0)
    args = ap.parse_args()
    rows = []
    inproc = InProcessBatcher(synthetic_runner, max_batch_size=args.max_batch, max_wait_ms=args.window_ms, queue_size=1024,
                              max_batch_particles=10**9)
    rows.append(asyncio.run(measure(inproc, args, "in-process batcher")))
    for n in (1, 2):
        prefix = f"lgbnd-bench-{uuid.uuid4().hex[:6]}"
        procs = start_workers(n, args, prefix)
        try:
            backend = RedisStreamsBackend(args.redis, prefix=prefix, required_models=("m",), queue_size=1024, refresh_s=0.2)
            rows.append(asyncio.run(measure(backend, args, f"redis, {n} worker{'s' if n > 1 else ''}")))
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(15)
            import redis

            r = redis.Redis.from_url(args.redis)
            keys = list(r.scan_iter(match=prefix + ":*"))
            if keys:
                r.delete(*keys)
    print(f"predict-like jobs: {args.particles} particles in (float64), 64x64 float32 out; runner {args.batch_ms:g} ms/batch "
          f"+ {args.job_ms:g} ms/job; max batch {args.max_batch}, window {args.window_ms:g} ms; {os.cpu_count()} CPUs")
    print(f"{'backend':<22} {'jobs/s':>8} {'mean batch':>11} {'p50 ms':>8} {'p99 ms':>8}")
    for r in rows:
        print(f"{r['label']:<22} {r['jobs_per_s']:>8.0f} {r['mean_batch']:>11.1f} {r['p50_ms']:>8.2f} {r['p99_ms']:>8.2f}")
    base = rows[0]
    print(f"Redis hop adds p50 {rows[1]['p50_ms'] - base['p50_ms']:+.2f} ms, p99 {rows[1]['p99_ms'] - base['p99_ms']:+.2f} ms "
          f"(1 worker, unloaded)")


if __name__ == "__main__":
    main()
