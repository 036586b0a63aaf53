"""GPU benchmark in one command (paper Table II shape), ready for whenever a GPU is lent.

On the shipped checkpoint and a ~3,200-particle 50 x 50 cm bed (bench_step's), it prints:

1. per-sample prediction time (ms) of one step vs batch size for the learned RoI, Geo-12
   and the full graph, with the peak device memory per sample;
2. planner-style scoop rollouts (penetrate-drag-scoop, 0.1 s steps) per second vs batch
   size, and how many finish within a 1 s budget;
3. the device's step against the CPU's on the same inputs (max difference relative to the
   largest displacement); exact (fp32) mode must agree within ``--tolerance``.

    python bench/bench_gpu.py                  # --device cuda
    python bench/bench_gpu.py --device cpu --quick   # smoke run without a GPU

TF32 matmuls are switched off: this is the exact mode.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bench_step import mid_drag_windows, terrain, time_call
from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.model.machine import describe_machine
from lgbnd.model.roi import RoIConfig
from lgbnd.model.rollout import _pack, rollout, working_set
from lgbnd.model.trajectory import sample_params, trajectory_poses

PROPOSERS = {"L-GBND": None, "Geo-12": RoIConfig(kind="geo", diameter=0.12), "GBND": RoIConfig(kind="full")}


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def packed_batch(model, store, windows, device):
    ids = [working_set(store, w[-2:], model.proposer.reach) for w in windows]
    state = _pack([store.positions[i] for i in ids], [store.history(i) for i in ids], device)
    return state, torch.from_numpy(windows).to(device)


def peak_memory_mib(fn, device: str) -> float:
    """Peak device memory allocated during ``fn`` (MiB); NaN on CPU."""
    if not device.startswith("cuda"):
        return float("nan")
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    fn()
    synchronize(device)
    return (torch.cuda.max_memory_allocated() - base) / 2**20


def step_table(model, store, batches, device, min_seconds, node_budget):
    models = {name: model if roi is None else model.with_proposer(roi) for name, roi in PROPOSERS.items()}
    windows = mid_drag_windows(store, max(batches), model.history, np.random.default_rng(0))
    print(f"\n## Per-sample prediction time (ms) and peak memory per sample (MiB), {len(store)} particles, {device}\n")
    print("| batch | " + " | ".join(f"{n} ms | {n} MiB" for n in models) + " |")
    print("|---|" + "---|---|" * len(models))
    for b in batches:
        cells = []
        for m in models.values():
            state, win = packed_batch(m, store, windows[:b], device)
            if m.proposer.reach is None and state.pos.shape[0] > node_budget:
                cells += ["mem", "mem"]
                continue
            with torch.no_grad():
                sec = time_call(lambda: (m.step(state, win), synchronize(device)), min_seconds)
                mib = peak_memory_mib(lambda: m.step(state, win), device)
            cells += [f"{sec / b * 1e3:.3f}", f"{mib / b:.1f}"]
        print(f"| {b} | " + " | ".join(cells) + " |", flush=True)


def scoop_paths(store, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = store.positions[:, :2].min(0) + 0.1, store.positions[:, :2].max(0) - 0.1
    paths = []
    for _ in range(count):
        params = sample_params("pds", rng, tuple(lo), tuple(hi))
        paths.append(trajectory_poses(params, store.surface_height(*params.values[:2])))
    return paths


def rollout_table(model, store, batches, device, budget_s):
    paths = scoop_paths(store, max(batches))
    print(f"\n## Scoop rollouts (median {int(np.median([len(p) - 1 for p in paths]))} steps) per second, {device}\n")
    print(f"| batch | s per batch | rollouts / s | rollouts within {budget_s:g} s |")
    print("|---|---|---|---|")
    with torch.no_grad():
        rollout(model, store, paths[:1])  # warm-up
        for b in batches:
            t0 = time.perf_counter()
            rollout(model, store, paths[:b])
            synchronize(device)
            sec = time.perf_counter() - t0
            print(f"| {b} | {sec:.3f} | {b / sec:.1f} | {int(budget_s // sec) * b} |", flush=True)


def cpu_agreement(model, store, device, batch: int, tolerance: float) -> bool:
    windows = mid_drag_windows(store, batch, model.history, np.random.default_rng(1))
    cpu = model.to("cpu")
    state, win = packed_batch(cpu, store, windows, "cpu")
    ref = cpu.step(state, win)
    model.to(device)
    state_d, win_d = packed_batch(model, store, windows, device)
    out = model.step(state_d, win_d)
    same_roi = torch.equal(out.active.cpu(), ref.active)
    d_ref = ref.state.pos - state.pos
    diff = float(((out.state.pos.cpu() - state.pos) - d_ref).abs().max() / d_ref.abs().max()) if same_roi else float("inf")
    ok = same_roi and diff <= tolerance
    print(f"\n{device} vs cpu, batch {batch}: same RoI {same_roi}, max displacement difference {diff:.1e} of the largest "
          f"(tolerance {tolerance:g}): {'ok' if ok else 'FAILED'}")
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--checkpoint", default="models/lgbnd-sapien-v1")
    ap.add_argument("--quick", action="store_true", help="small batches only (a smoke run)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--min-seconds", type=float, default=1.0, help="time per step-table cell")
    ap.add_argument("--budget", type=float, default=1.0, help="planning budget (s) for the rollout table")
    ap.add_argument("--node-budget", type=int, default=4_000_000, help="skip full-graph cells with more nodes")
    ap.add_argument("--tolerance", type=float, default=1e-5, help="device vs CPU, fp32")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device: run with --device cpu for a smoke run")
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    print(f"machine: {describe_machine(args.device)}")
    print(f"checkpoint: {args.checkpoint}")
    model = load_checkpoint(args.checkpoint, device=args.device).eval()
    store = terrain(0.5, 0.024)
    step_batches = [1, 4] if args.quick else [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]
    step_table(model, store, step_batches, args.device, 0.1 if args.quick else args.min_seconds, args.node_budget)
    rollout_table(model, store, [1, 2] if args.quick else [1, 4, 16, 64, 256], args.device, args.budget)
    ok = cpu_agreement(model, store, args.device, 2 if args.quick else 16, args.tolerance)
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
