"""Step benchmark: the paper's Table II shape and the localized step at scale.

Part 1: per-sample time of one prediction step (ms) for batch sizes 1..1024 on a
~3,000-particle 50 x 50 cm terrain, for the learned RoI, Geo-6/12/18 and the full graph,
all with the same GNN (random weights: timing does not depend on training, but RoI
sizes do; the untrained learned proposer selects its bowl prior, sizes are printed).

Part 2: wall time and peak memory (peak RSS of a fresh process) of one localized step
on terrains of 3k, 100k, 1M and 10M particles.

    python bench/bench_step.py [--quick] [--threads 2] [--device cpu|cuda]

``--fast-path``: instead, today's step (``lgbnd.model.reference``, frozen) against the current one
on a checkpoint (default the shipped one), interleaved in one run: per sample-step ms at
batch 1/16/256, their ratio, the largest output difference, the GNN's GEMM FLOPs and the
bound they set at this CPU's measured GEMM rate; plus the GNN's forward+backward at a
training batch.

    python bench/bench_step.py --fast-path --threads 1 [--checkpoint DIR] [--batches 1,16,256]

``--allocator ROUNDS``: the current step in fresh processes with glibc keeping freed memory
(``lgbnd.model.machine.keep_freed_memory``, the default) and returning it (``LGBND_KEEP_FREED_MEMORY=0``),
alternated: ms per sample-step and page faults per step.

    python bench/bench_step.py --allocator 4 --threads 1 [--batches 1,16] [--steps 10]

``--rollouts SCOOPS``: planner-style scoop rollouts (drawn as MPPI draws them, on bench_plan's 40 cm
bed) with today's step and the current one, alternated: seconds per rollout at the first ``--batches``,
and the floor the GNN's matrix products set at this CPU's GEMM rate.

    python bench/bench_step.py --rollouts 32 --threads 1 --batches 16 [--repeats 2]

``--fused PAIRS``: the GNN with the fused CPU kernels (``lgbnd.model.fused``) and with the eager round,
alternated: CPU ms per sample, the per-pair ratio and the output difference.

    python bench/bench_step.py --fused 12 --threads 1 --batches 1,16

``--in-the-air``: the same mid-drag windows with the scoop lifted above the bed (10, 20 and 50
cm; still within the learned proposer's x-y reach), the contact gate off and on, interleaved:
ms per sample-step, RoI per sample and the largest particle displacement (motion out of contact
is false motion).

    python bench/bench_step.py --in-the-air --threads 1 [--checkpoint DIR] [--batches 1,16]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.model.models_dir import default_checkpoint
from lgbnd.model.dynamics import LGBND, PackedState
from lgbnd.model.machine import describe_machine
from lgbnd.model.gnn import GNNConfig
from lgbnd.model.reference import reference_gnn_forward, reference_step
from lgbnd.model.roi import RoIConfig
from lgbnd.model.rollout import _pack, step_store, working_set
from lgbnd.model.terrain import TerrainStore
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


def mid_drag_bench(checkpoint: str, count: int) -> tuple[LGBND, TerrainStore, np.ndarray]:
    """The checkpoint's model (eval), bench_step's bed and ``count`` mid-drag windows on it (seed 0)."""
    model = load_checkpoint(checkpoint).eval()
    store = terrain(0.5, 0.024)
    return model, store, mid_drag_windows(store, count, model.history, np.random.default_rng(0))


def packed_windows(store: TerrainStore, windows: np.ndarray, reach: float | None) -> PackedState:
    """The working sets of pose windows (each one's last two poses) packed as one batch."""
    ids = [working_set(store, w[-2:], reach) for w in windows]
    return _pack([store.positions[i] for i in ids], [store.history(i) for i in ids], "cpu")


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
        f"{k} {np.mean(v):.0f}" for k, v in sizes.items() if v))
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
            "roi": float(np.mean(sizes)), "peak_rss_mib": rss}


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
              f"{r['roi']:.0f} | {r['peak_rss_mib']:.0f} |", flush=True)
    if len(results) >= 2:
        print(f"\nstep time ratio largest/smallest terrain: {results[-1]['step_ms'] / results[0]['step_ms']:.2f}x")
    return results


def gnn_gemm_flops(cfg: GNNConfig, nodes: int, edges: int) -> float:
    """FLOPs of the GNN's matrix products for one graph, as the fast path computes them."""
    h, extra = cfg.hidden, cfg.mlp_layers - 1

    def mlp_flops(rows: int, d_in: int, d_out: int) -> float:
        return 2.0 * rows * (d_in * h + extra * h * h + h * d_out)

    c = cfg.class_embedding
    total = mlp_flops(nodes, cfg.node_in + c, h) + mlp_flops(edges, cfg.edge_in + 2 * c, h) + mlp_flops(nodes, h, 3)
    per_round = mlp_flops(edges, h, h) + 2.0 * 2 * nodes * h * h + mlp_flops(nodes, 2 * h, h)  # edge MLP on [edge] + node blocks
    return total + cfg.rounds * per_round


def gemm_rate(hidden: int, rows: int = 8192, repeats: int = 30) -> float:
    """Best FLOP/s of an fp32 (rows, hidden) x (hidden, hidden) product, the GNN's dominant shape."""
    a, w = torch.randn(rows, hidden), torch.randn(hidden, hidden)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, w)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * rows * hidden * hidden / best


def fast_path_table(checkpoint: str, batches: list[int], min_seconds: float) -> None:
    """Today's step vs the current one on ``checkpoint``, interleaved (the machine's load hits both).

    Times are medians (ratios of medians); the FLOP bound uses the best GEMM time, so it is
    set against the fast path's best step time.
    """
    model, store, windows = mid_drag_bench(checkpoint, max(batches))
    model.plate_collision = None  # the frozen step predates it: compare the same step
    rate = gemm_rate(model.gnn_config.hidden)
    print(f"\n## Fast path vs today's step: {checkpoint}, {len(store)} particles, mid-drag windows\n")
    print(f"fp32 GEMM rate at ({8192}, {model.gnn_config.hidden}) x ({model.gnn_config.hidden}, {model.gnn_config.hidden}): "
          f"{rate / 1e9:.0f} GFLOP/s (best of 30)\n")
    print("| batch | RoI / sample | nodes / edges per sample | today (ms / sample) | fast path (ms / sample) | speed-up | "
          "fast path, best (ms / sample) | GNN GEMM MFLOP / sample | FLOP bound (ms / sample) | best / bound | max rel. difference |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for b in batches:
        state = packed_windows(store, windows[:b], model.proposer.reach)
        win = torch.from_numpy(windows[:b])
        with torch.no_grad():
            g = model.prepare(state, win)
        old, new = reference_step(model, state, win), model.step(state, win)  # also the warm-up
        d_old, d_new = old.state.pos - state.pos, new.state.pos - state.pos
        diff = float((d_new - d_old).abs().max() / d_old.abs().max())
        t_old, t_new, start = [], [], time.perf_counter()
        while len(t_old) < 3 or (time.perf_counter() - start < min_seconds and len(t_old) < 50):
            for fn, times in ((lambda: reference_step(model, state, win), t_old), (lambda: model.step(state, win), t_new)):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
        ms_old, ms_new = 1e3 * np.median(t_old) / b, 1e3 * np.median(t_new) / b
        n, e = g.node_x.shape[0] / b, g.senders.shape[0] / b
        flops = gnn_gemm_flops(model.gnn_config, g.node_x.shape[0], g.senders.shape[0]) / b
        bound, best = 1e3 * flops / rate, 1e3 * min(t_new) / b  # both the least disturbed by other load
        print(f"| {b} | {g.active.shape[0] / b:.0f} | {n:.0f} / {e:.0f} | {ms_old:.2f} | {ms_new:.2f} | {ms_old / ms_new:.2f}x | "
              f"{best:.2f} | {flops / 1e6:.0f} | {bound:.2f} | {best / bound:.2f}x | {diff:.1e} |", flush=True)
    train_batch = 4
    state = packed_windows(store, windows[:train_batch], model.proposer.reach)
    with torch.no_grad():
        g = model.prepare(state, torch.from_numpy(windows[:train_batch]))
    args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
    model.train()

    def train_pass(forward) -> None:
        model.zero_grad()
        forward(*args).square().mean().backward()

    t_old, t_new = [], []
    for _ in range(10):
        for fn, times in ((lambda: train_pass(lambda *a: reference_gnn_forward(model.gnn, *a)), t_old), (lambda: train_pass(model.gnn), t_new)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    print(f"\nGNN forward + backward, batch {train_batch} ({g.node_x.shape[0]} nodes, {g.senders.shape[0]} edges): "
          f"today {1e3 * np.median(t_old):.1f} ms, fast path {1e3 * np.median(t_new):.1f} ms, "
          f"{np.median(t_old) / np.median(t_new):.2f}x (median of 10, interleaved)")


def in_the_air_table(checkpoint: str, batches: list[int], min_seconds: float, lifts=(0.1, 0.2, 0.5)) -> None:
    """Steps with the scoop above the bed: the contact gate off and on, interleaved."""
    model, store, base = mid_drag_bench(checkpoint, max(batches))
    print(f"\n## Steps with the scoop in the air: {checkpoint}, {len(store)} particles, mid-drag windows lifted\n")
    print("| lift (cm) | batch | gate | RoI / sample | ms / sample-step | largest displacement (mm) |")
    print("|---|---|---|---|---|---|")
    for lift in lifts:
        windows = base + np.array([0, 0, lift, 0, 0, 0])
        for b in batches:
            state = packed_windows(store, windows[:b], model.proposer.reach)
            win = torch.from_numpy(windows[:b])
            times = {False: [], True: []}
            out = {}
            start = time.perf_counter()
            while len(times[True]) < 3 or (time.perf_counter() - start < min_seconds and len(times[True]) < 200):
                for gate in (False, True):
                    model.contact_gate = gate
                    t0 = time.perf_counter()
                    out[gate] = model.step(state, win)
                    times[gate].append(time.perf_counter() - t0)
            for gate in (False, True):
                moved = float((out[gate].state.pos - state.pos).abs().max()) * 1e3
                print(f"| {lift * 100:.0f} | {b} | {'on' if gate else 'off'} | {out[gate].active.shape[0] / b:.0f} | "
                      f"{1e3 * np.median(times[gate][1:]) / b:.3f} | {moved:.2f} |", flush=True)
    model.contact_gate = True


def rollout_table(checkpoint: str, scoops: int, batch: int, side: float, repeats: int) -> None:
    """Planner-style scoop rollouts (``bench_precision``'s draws on ``bench_plan``'s bed), today's step
    (``lgbnd.model.reference``, patched into a copy of the model) against the current one, alternated."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_plan import task
    from bench_precision import scoop_paths
    from lgbnd.model.rollout import rollout

    model = load_checkpoint(checkpoint).eval()
    model.plate_collision = None  # the frozen step predates it: compare the same step
    old = copy.copy(model)
    old.step = lambda state, poses, active_mask=None: reference_step(model, state, poses)
    store, target, mask = task(side, model.fill_density, 0)
    paths, _ = scoop_paths(store, target, mask, model.scoop, scoops, 0)
    steps = np.array([len(p) - 1 for p in paths])
    rollout(model, store, paths[:2])  # warm-up
    seconds = {"today": [], "current": []}
    for r in range(repeats):
        for name, m in (("today", old), ("current", model)) if r % 2 == 0 else (("current", model), ("today", old)):
            t0 = time.perf_counter()
            for lo in range(0, len(paths), batch):
                rollout(m, store, paths[lo : lo + batch])
            seconds[name].append(time.perf_counter() - t0)
    print(f"\n## Scoop rollouts, today's step vs the current: {checkpoint}, {len(store)} particles, {len(paths)} "
          f"planner-style scoops ({np.median(steps):.0f} steps median, {steps.min()}-{steps.max()}), batch {batch}, "
          f"{repeats} alternated runs\n")
    print("| step | s per rollout (median run) | ms per sample-step | speed-up |")
    print("|---|---|---|---|")
    per = {k: float(np.median(v)) / len(paths) for k, v in seconds.items()}
    for name in ("today", "current"):
        print(f"| {name} | {per[name]:.3f} | {1e3 * per[name] * len(paths) / steps.sum():.2f} | "
              f"{per['today'] / per[name]:.2f}x |")
    # the floor under the GNN's share: its matrix products at this machine's GEMM rate
    flops = []
    forward = model.gnn.forward

    def counted(node_x, node_class, edge_x, senders, receivers, outputs=None):
        flops.append(gnn_gemm_flops(model.gnn_config, node_x.shape[0], senders.shape[0]))
        return forward(node_x, node_class, edge_x, senders, receivers, outputs)

    model.gnn.forward = counted
    for lo in range(0, len(paths), batch):
        rollout(model, store, paths[lo : lo + batch])
    del model.gnn.forward
    rate = gemm_rate(model.gnn_config.hidden)
    per_rollout = sum(flops) / len(paths)
    print(f"\nThe GNN's matrix products: {per_rollout / 1e9:.1f} GFLOP per rollout (every round on every row; the last "
          f"round's pruning saves a few %), {per_rollout / rate:.3f} s per rollout at this machine's fp32 GEMM rate "
          f"({rate / 1e9:.0f} GFLOP/s, (8192, {model.gnn_config.hidden}) x ({model.gnn_config.hidden}, "
          f"{model.gnn_config.hidden}), best of 30): the floor under the current step's GNN")


def fused_table(checkpoint: str, batches: list[int], pairs: int) -> None:
    """The GNN with the fused CPU kernels (``lgbnd.model.fused``) and with the eager round, alternated (CPU time)."""
    import lgbnd.model.gnn

    fused = lgbnd.model.gnn.kernels_for
    model, store, windows = mid_drag_bench(checkpoint, max(batches))
    print(f"\n## The GNN's round fused vs eager: {checkpoint}, mid-drag windows, {pairs} alternated pairs, CPU time\n")
    print("| batch | eager (GNN ms / sample) | fused | speed-up (median pair) | quartiles | max rel. difference |")
    print("|---|---|---|---|---|---|")
    for b in batches:
        state = packed_windows(store, windows[:b], model.proposer.reach)
        with torch.no_grad():
            g = model.prepare(state, torch.from_numpy(windows[:b]))
            args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
            outs, times = {}, {"eager": [], "fused": []}
            for i in range(pairs + 1):  # the first pair warms up
                for name in ("eager", "fused") if i % 2 else ("fused", "eager"):
                    lgbnd.model.gnn.kernels_for = fused if name == "fused" else (lambda x: None)
                    t0 = time.thread_time()
                    outs[name] = model.gnn(*args, outputs=g.active.shape[0])
                    if i:
                        times[name].append(time.thread_time() - t0)
        lgbnd.model.gnn.kernels_for = fused
        ratio = np.array(times["eager"]) / np.array(times["fused"])
        diff = float((outs["fused"] - outs["eager"]).abs().max() / outs["eager"].abs().max())
        print(f"| {b} | {1e3 * np.median(times['eager']) / b:.2f} | {1e3 * np.median(times['fused']) / b:.2f} | "
              f"{np.median(ratio):.2f}x | [{np.percentile(ratio, 25):.2f}, {np.percentile(ratio, 75):.2f}] | {diff:.1e} |")


def allocator_one(checkpoint: str, batches: list[int], calls: int) -> dict:
    """Median CPU ms per sample-step of the current step at each batch, and page faults per step, in this process."""
    model, store, windows = mid_drag_bench(checkpoint, max(batches))
    out = {}
    for b in batches:
        state = packed_windows(store, windows[:b], model.proposer.reach)
        win = torch.from_numpy(windows[:b])
        model.step(state, win)
        faults, times = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, []
        for _ in range(calls):
            t0 = time.thread_time()  # CPU time, system time (the page faults) included
            model.step(state, win)
            times.append(time.thread_time() - t0)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / calls
        out[str(b)] = {"ms": 1e3 * float(np.median(times)) / b, "faults": faults}
    return out


def allocator_table(checkpoint: str, batches: list[int], rounds: int, calls: int) -> None:
    """The step with glibc keeping freed memory (``lgbnd.model.machine.keep_freed_memory``) and without:
    fresh processes, alternated ``rounds`` times (the setting is per process)."""
    runs = {"kept": [], "returned": []}
    for _ in range(rounds):
        for name, flag in (("kept", "1"), ("returned", "0")):
            cmd = [sys.executable, __file__, "--allocator-one", "--checkpoint", checkpoint, "--threads", "1",
                   "--batches", ",".join(map(str, batches)), "--steps", str(calls)]
            env = {**os.environ, "LGBND_KEEP_FREED_MEMORY": flag}
            runs[name].append(json.loads(subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout))
    print(f"\n## Freed memory kept by the allocator vs returned: {checkpoint}, mid-drag windows, "
          f"{rounds} processes each, alternated, {calls} steps per process\n")
    print("| batch | returned (glibc default): CPU ms / sample-step | page faults / step | kept: CPU ms / sample-step | "
          "page faults / step | speed-up |")
    print("|---|---|---|---|---|---|")
    for b in map(str, batches):
        ms = {k: float(np.median([r[b]["ms"] for r in v])) for k, v in runs.items()}
        faults = {k: float(np.median([r[b]["faults"] for r in v])) for k, v in runs.items()}
        print(f"| {b} | {ms['returned']:.2f} | {faults['returned']:.0f} | {ms['kept']:.2f} | {faults['kept']:.0f} | "
              f"{ms['returned'] / ms['kept']:.2f}x |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per terrain size")
    ap.add_argument("--min-seconds", type=float, default=1.0, help="time per table cell")
    ap.add_argument("--node-budget", type=int, default=1_600_000, help="skip full-graph cells with more nodes")
    ap.add_argument("--scale-one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--fast-path", action="store_true", help="today's step vs the current one (see above)")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()),
                    help="for --fast-path and --in-the-air (default: the shipped default checkpoint)")
    ap.add_argument("--batches", default="1,16,256", help="for --fast-path and --in-the-air")
    ap.add_argument("--in-the-air", action="store_true", help="steps with the scoop above the bed, contact gate off/on")
    ap.add_argument("--allocator", type=int, metavar="ROUNDS",
                    help="the step with freed memory kept by glibc and without, ROUNDS processes each")
    ap.add_argument("--allocator-one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rollouts", type=int, metavar="SCOOPS", help="planner-style scoop rollouts, today's step vs the current")
    ap.add_argument("--repeats", type=int, default=2, help="for --rollouts: alternated runs of each")
    ap.add_argument("--fused", type=int, metavar="PAIRS", help="the GNN with the fused CPU kernels vs the eager round")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    if args.allocator_one:
        print(json.dumps(allocator_one(args.checkpoint, batches, args.steps)))
        return
    checkpoint_tables = (  # (option given, its table on the checkpoint), the first one given runs
        (args.fused, lambda: fused_table(args.checkpoint, batches, args.fused)),
        (args.rollouts, lambda: rollout_table(args.checkpoint, args.rollouts, batches[0], 0.4, args.repeats)),
        (args.allocator, lambda: allocator_table(args.checkpoint, batches, args.allocator, args.steps)),
        (args.in_the_air, lambda: in_the_air_table(args.checkpoint, batches, args.min_seconds)),
        (args.fast_path, lambda: fast_path_table(args.checkpoint, batches, args.min_seconds)),
    )
    for given, table in checkpoint_tables:
        if given:
            print(f"machine: {describe_machine('cpu')}")
            table()
            return
    if args.scale_one:
        print(json.dumps(scale_one(args.scale_one, args.device, args.steps)))
        return
    print(f"machine: {describe_machine(args.device)}")
    batches = [1, 2, 4, 16] if args.quick else [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]
    table2(batches, args.device, 0.2 if args.quick else args.min_seconds, args.node_budget)
    scale_table([3_000, 100_000] if args.quick else [3_000, 100_000, 1_000_000, 10_000_000], args.device, args.steps, args.threads)


if __name__ == "__main__":
    main()
