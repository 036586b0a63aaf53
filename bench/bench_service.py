"""Service throughput and latency: concurrent ~3,000-particle predict requests, batching on vs off.

For each concurrency level (default 1, 4, 16, 64 clients) every client sends ``--per-client``
requests back to back through the async SDK; the server runs in its own process
(``lgbnd serve``, one torch thread). Prints throughput (requests/s) and p50 / p99 latency,
and the HTTP + serialisation overhead: a single request through the service (batching off)
vs the same work done by calling the library directly in this process.

    python bench/bench_service.py [--clients 1 4 16 64] [--per-client 2] [--steps 5] [--out bench/out/service.txt]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from lgbnd.model.machine import describe_machine


def bed(n: int = 14, res: float = 0.025):
    from lgbnd_types import Heightmap

    x = np.linspace(0, np.pi, n)
    data = 0.05 + 0.005 * np.sin(2 * x)[None] * np.cos(x)[:, None]
    return Heightmap(data.astype(np.float32), res, (0.0, 0.0))


def path(i: int, steps: int, hm) -> np.ndarray:
    x0, x1, y0, y1 = hm.extent
    y = y0 + (y1 - y0) * (0.3 + 0.4 * ((i * 0.37) % 1))
    t = np.arange(steps + 1)[:, None]
    return np.array([x0 + 0.1, y, 0.035, 0.0, 0.3, 0.0]) + t * np.array([0.01, 0.0, -0.001, 0, 0, 0])


def pct(v, q):
    return float(np.percentile(np.asarray(v) * 1e3, q))


def start_server(port: int, batching: bool, models_dir: str, max_batch: int, wait_ms: float) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "lgbnd.cli", "serve", "--port", str(port), "--models-dir", models_dir,
           "--threads", "1", "--log-level", "warning", "--max-batch-size", str(max_batch), "--max-wait-ms", str(wait_ms),
           "--random-init"]  # an empty models folder: the service's overhead, not a trained model's
    if not batching:
        cmd.append("--no-batching")
    env = dict(os.environ, LGBND_QUEUE_SIZE="4096")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 120) -> None:
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError("server exited")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("server not ready")


async def load(url: str, clients: int, per_client: int, steps: int, hm) -> tuple[float, list[float], list[int]]:
    from lgbnd_client import AsyncClient

    lat: list[float] = []
    sizes: list[int] = []

    async def worker(c, k):
        for r in range(per_client):
            t = time.perf_counter()
            pred = await c.predict(hm, poses=path(k * per_client + r, steps, hm))
            lat.append(time.perf_counter() - t)
            sizes.append(pred.timing["batch_size"])

    async with AsyncClient(url, timeout=600, retries=10) as c:
        await c.predict(hm, poses=path(0, steps, hm))  # warm-up
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(c, k) for k in range(clients)))
        return time.perf_counter() - t0, lat, sizes


def direct_times(hm, steps: int, n: int) -> tuple[list[float], int]:
    """The same request done in-process with the library: terrain -> store -> rollout -> heightmap."""
    import torch

    from lgbnd.model.dynamics import LGBND
    from lgbnd.model.rollout import rollout
    from lgbnd.model.terrain import TerrainStore
    from lgbnd_types import heightmap_to_particles

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = LGBND().eval()
    out = []
    for i in range(n + 1):
        t = time.perf_counter()
        cloud = heightmap_to_particles(hm, 0.05, 5e5)
        store = TerrainStore(cloud.positions, history=model.history)
        res = rollout(model, store, [path(i, steps, hm)])
        res.heightmap(store, 0, hm.resolution, hm.origin, hm.shape)
        if i:
            out.append(time.perf_counter() - t)
    return out, len(cloud)


def serialisation_times(hm, steps: int, n: int = 20) -> float:
    """Client + server side encode/decode of one request and its response, without HTTP or model."""
    from lgbnd_client.client import predict_request, to_prediction
    from lgbnd_client.wire import HeightmapMsg, PoseMsg, PredictRequest, PredictResponse, Timing

    p = path(0, steps, hm)
    t = time.perf_counter()
    for _ in range(n):
        body = predict_request(hm, poses=p).model_dump_json(exclude_none=True)
        req = PredictRequest.model_validate_json(body)
        req.terrain.heightmap.to_heightmap()
        resp = PredictResponse(
            model="m", heightmap=HeightmapMsg.from_heightmap(hm), poses=[PoseMsg.from_array(q) for q in p],
            roi_sizes=[1] * steps, num_particles=1, timing=Timing(queue_ms=0, model_ms=0, total_ms=0, batch_size=1, batch_particles=1),
        )
        to_prediction(PredictResponse.model_validate_json(resp.model_dump_json()))
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--per-client", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5, help="model steps per request (0.1 s each)")
    ap.add_argument("--max-batch", type=int, default=64)
    ap.add_argument("--wait-ms", type=float, default=5.0)
    ap.add_argument("--modes", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--out", default="bench/out/service.txt")
    args = ap.parse_args()

    from lgbnd_service.server import free_port

    hm = bed()
    lines = [f"# bench_service: {describe_machine()}, torch threads 1 in the server, "
             f"random-init model, {args.steps} steps/request, {args.per_client} request(s)/client"]
    d, n_particles = direct_times(hm, args.steps, 5)
    ser = serialisation_times(hm, args.steps)
    lines.append(f"# terrain {hm.shape[1]}x{hm.shape[0]} cells -> {n_particles} particles")
    lines.append("| batching | clients | requests | throughput req/s | p50 ms | p99 ms | mean batch |")
    lines.append("|---|---|---|---|---|---|---|")
    print("\n".join(lines), flush=True)
    single = {}
    with tempfile.TemporaryDirectory() as models_dir:
        for mode in args.modes:
            port = free_port()
            url = f"http://127.0.0.1:{port}"
            proc = start_server(port, mode == "on", models_dir, args.max_batch, args.wait_ms)
            try:
                wait_ready(url, proc)
                for n in args.clients:
                    wall, lat, sizes = asyncio.run(load(url, n, args.per_client, args.steps, hm))
                    if n == 1:
                        single[mode] = lat
                    row = (f"| {mode} | {n} | {len(lat)} | {len(lat) / wall:.2f} | {pct(lat, 50):.0f} | "
                           f"{pct(lat, 99):.0f} | {np.mean(sizes):.1f} |")
                    lines.append(row)
                    print(row, flush=True)
            finally:
                proc.terminate()
                proc.wait(10)
    via = single.get("off") or single.get("on")
    lines.append("")
    lines.append(f"direct library call (same request, in-process): p50 {pct(d, 50):.0f} ms")
    if via:
        lines.append(f"through the service, 1 client: p50 {pct(via, 50):.0f} ms -> HTTP + serialisation + queueing "
                     f"overhead {pct(via, 50) - pct(d, 50):.0f} ms per request")
    lines.append(f"wire encode + decode of one request and response (no HTTP, no model): {ser * 1e3:.1f} ms")
    print("\n".join(lines[-3:]))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
