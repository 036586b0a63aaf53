"""Step benchmark: the paper's Table II shape and the localized step at scale.

Part 1: per-sample time of one prediction step (ms) for batch sizes 1..1024 on a
~3,000-particle 50 x 50 cm terrain, for the learned RoI, Geo-6/12/18 and the full graph,
all with the same GNN (random weights: timing does not depend on training, but RoI
sizes do; the untrained learned proposer selects its bowl prior, sizes are printed).

Part 2: wall time and peak memory (peak RSS of a fresh process) of one localized step
on terrains of 3k, 100k, 1M and 10M particles.

    python bench/bench_step.py [--quick] [--threads 2] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

from lgbnd.dynamics import LGBND
from lgbnd.machine import describe_machine
from lgbnd.gnn import GNNConfig
from lgbnd.roi import RoIConfig
from lgbnd.rollout import _pack, step_store, working_set
from lgbnd.terrain import TerrainStore
from lgbnd_types import Heightmap

METHODS = [
    RoIConfig(kind="learned"),
    RoIConfig(kind="geo", diameter=0.06),
    RoIConfig(kind="geo", diameter=0.12),
    RoIConfig(kind="geo", diameter=0.18),
    RoIConfig(kind="full"),
]
DENSITY = 5e5  # particles per m^3 (paper: 0.5 per cm^3)


def terrain(side: float, depth: float, seed: int = 0) -> TerrainStore:
    res = 0.025
    n = max(2, int(round(side / res)))
    rng = np.random.default_rng(seed)
    x = np.arange(n) * res
    data = 0.05 + 0.01 * np.sin(x * 12)[None] * np.cos(x * 9)[:, None] + rng.uniform(0, 0.003, (n, n))
    return TerrainStore.from_heightmap(Heightmap(data.astype(np.float32), res), depth, DENSITY, seed=seed)


def mid_drag_windows(store: TerrainStore, count: int, history: int, rng: np.random.Generator) -> np.ndarray:
    """(count, H+2, 6) pose windows of a scoop dragging 3 cm deep at random spots and headings."""
    lo, hi = store.positions[:, :2].min(0) + 0.12, store.positions[:, :2].max(0) - 0.12
    out = np.empty((count, history + 2, 6))
    for i in range(count):
        xy, yaw = rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)
        z = store.surface_height(*xy) - 0.03
        t = np.arange(-history, 2)[:, None]
        out[i] = np.r_[xy, z, yaw, 0.3, 0.0][None] + t * np.array([0.01 * np.cos(yaw), 0.01 * np.sin(yaw), 0, 0, 0, 0])
    return out


def time_call(fn, min_seconds: float, max_repeats: int = 50) -> float:
    """Median wall time of ``fn`` after one warm-up call, repeated for at least ``min_seconds``."""
    fn()  # warm-up
    times, start = [], time.perf_counter()
    while not times or (len(times) < max_repeats and time.perf_counter() - start < min_seconds):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def table2(batch_sizes, device, min_seconds, node_budget):
    store = terrain(0.5, 0.024)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    base = LGBND(GNNConfig(), RoIConfig()).eval().to(device)
    windows = mid_drag_windows(store, max(batch_sizes), base.history, rng)
    print(f"\n## Per-sample prediction time (ms), one step, {len(store)} particles, 50 x 50 cm, device {device}\n")
    header = "| batch | " + " | ".join(m.name for m in METHODS) + " |"
    print(header)
    print("|" + "---|" * (len(METHODS) + 1))
    rows, sizes = [], {m.name: [] for m in METHODS}
    models = [base.with_proposer(m) for m in METHODS]
    for b in batch_sizes:
        cells = []
        for m, model in zip(METHODS, models):
            ids = [working_set(store, w[-2:], model.proposer.reach) for w in windows[:b]]
            if model.proposer.reach is None and sum(len(i) for i in ids) > node_budget:
                cells.append("mem")  # the full graph of this batch would exceed the node budget
                continue
            state = _pack([store.positions[i] for i in ids], [store.history(i) for i in ids], device)
            win = torch.from_numpy(windows[:b]).to(device)
            try:
                sec = time_call(lambda: model.step(state, win), min_seconds)
            except (RuntimeError, MemoryError) as e:  # out of memory
                cells.append("OoM")
                print(f"  {m.name} b={b}: {type(e).__name__}", file=sys.stderr)
                continue
            counts = model.step(state, win).active_per_sample.float()
            sizes[m.name].append(float(counts.mean()))
            cells.append(f"{sec / b * 1000:.3f}")
        rows.append(cells)
        print(f"| {b} | " + " | ".join(cells) + " |", flush=True)
    print("\nmean RoI size (terrain particles per sample): " + ", ".join(
        f"{k} {np.mean(v):.0f}" for k, v in sizes.items() if v))  # fmt: skip
    return rows


def peak_rss_mib() -> float:
    """This process's peak resident memory. VmHWM restarts at exec; ru_maxrss would also
    count the parent's memory copied at fork."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def scale_one(n_target: int, device: str, steps: int) -> dict:
    """Runs in a fresh process: build a terrain of ~n_target particles, time localized steps."""
    depth = 0.05
    side = float(np.sqrt(n_target / (DENSITY * depth)))
    t0 = time.perf_counter()
    store = terrain(side, depth)
    build = time.perf_counter() - t0
    torch.manual_seed(0)
    model = LGBND(GNNConfig(), RoIConfig()).eval().to(device)
    rng = np.random.default_rng(1)
    windows = mid_drag_windows(store, steps + 1, model.history, rng)
    step_store(model, store, windows[0])  # warm-up
    times, sizes = [], []
    for w in windows[1:]:
        t0 = time.perf_counter()
        sizes.append(step_store(model, store, w))
        times.append(time.perf_counter() - t0)
    rss = peak_rss_mib()
    return {"particles": len(store), "side_m": side, "build_s": build, "step_ms": 1000 * float(np.median(times)),
            "roi": float(np.mean(sizes)), "peak_rss_mib": rss}  # fmt: skip


def scale_table(sizes, device, steps, threads):
    print("\n## One localized step (learned RoI) vs terrain size\n")
    print("| particles | terrain | build (s) | step (ms, median) | RoI size | peak RSS (MiB) |")
    print("|---|---|---|---|---|---|")
    results = []
    for n in sizes:
        cmd = [sys.executable, __file__, "--scale-one", str(n), "--device", device, "--steps", str(steps), "--threads", str(threads)]
        out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ)
        if out.returncode != 0:
            print(f"| {n} | failed: {out.stderr.strip().splitlines()[-1]} |")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        results.append(r)
        print(f"| {r['particles']:,} | {r['side_m']:.1f} m square | {r['build_s']:.1f} | {r['step_ms']:.1f} | "
              f"{r['roi']:.0f} | {r['peak_rss_mib']:.0f} |", flush=True)  # fmt: skip
    if len(results) >= 2:
        print(f"\nstep time ratio largest/smallest terrain: {results[-1]['step_ms'] / results[0]['step_ms']:.2f}x")
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per terrain size")
    ap.add_argument("--min-seconds", type=float, default=1.0, help="time per table cell")
    ap.add_argument("--node-budget", type=int, default=1_600_000, help="skip full-graph cells with more nodes")
    ap.add_argument("--scale-one", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.scale_one:
        print(json.dumps(scale_one(args.scale_one, args.device, args.steps)))
        return
    print(f"machine: {describe_machine(args.device)}")
    batches = [1, 2, 4, 16] if args.quick else [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]
    table2(batches, args.device, 0.2 if args.quick else args.min_seconds, args.node_budget)
    scale_table([3_000, 100_000] if args.quick else [3_000, 100_000, 1_000_000, 10_000_000], args.device, args.steps, args.threads)


if __name__ == "__main__":
    main()
