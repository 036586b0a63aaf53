"""Planning benchmark: the paper's Table III shape (rollouts and L1 within a fixed budget vs batch size).

For each batch size, one MPPI plan (``lgbnd.plan.plan_mppi`` with the L-GBND model) on
a small terrain towards a "dig a pit" target, with a fixed time budget (``batch_size`` is the
most per batch: batches are sized to the time left); prints the number of rollouts that
finished and the best predicted L1 to the target (kept or rejected), as a markdown table,
plus a line describing the machine. Timing does not depend on training; the L1 of a
randomly initialised model (the default until a checkpoint ships) is not meaningful.

    python bench/bench_plan.py [--budget 1] [--max-batch 256] [--side 0.3] [--threads 1] [--device cpu|cuda]
                               [--checkpoint DIR] [--repeats 1] [--shards 1,2]

``--shards 1,2`` plans each batch size once per shard count, alternating, with each MPPI batch
split over that many processes (``lgbnd.plan.sharded``; workers started before timing), and
adds the rollout ratio to one process: the speed-up a plan gets from the machine's other cores.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from lgbnd.model.dynamics import LGBND
from lgbnd.model.machine import describe_machine
from lgbnd.plan import planner_dynamics, plan_mppi
from lgbnd.model.terrain import TerrainStore
from lgbnd_types import Heightmap

RES = 0.025


def task(side: float, density: float, seed: int = 0) -> tuple[TerrainStore, Heightmap, np.ndarray]:
    """A gently bumpy bed ~5 cm deep and the target: the same bed with a 3 cm pit in the middle."""
    n = max(4, int(round(side / RES)))
    rng = np.random.default_rng(seed)
    x = np.arange(n) * RES
    data = (0.05 + 0.005 * np.sin(x * 12)[None] * np.cos(x * 9)[:, None] + rng.uniform(0, 0.002, (n, n))).astype(
        np.float32
    )
    store = TerrainStore.from_heightmap(Heightmap(data, RES), depth=0.05, density=density, seed=seed)
    target = data.copy()
    c, r = n // 2, max(1, n // 6)
    target[c - r : c + r, c - r : c + r] -= 0.03
    mask = np.zeros((n, n), bool)
    mask[max(0, c - 2 * r) : c + 2 * r, max(0, c - 2 * r) : c + 2 * r] = True
    return store, Heightmap(target, RES), mask


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per plan")
    ap.add_argument("--max-batch", type=int, default=256)
    ap.add_argument("--side", type=float, default=0.3, help="terrain side, m")
    ap.add_argument("--density", type=float, default=5e5, help="particles per m^3")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--checkpoint", help="checkpoint folder (default: a random-init model)")
    ap.add_argument("--repeats", type=int, default=1, help="plans per batch size (seeds 0..R-1), averaged")
    ap.add_argument("--warmup", type=int, default=1, help="untimed warm-up plans")
    ap.add_argument("--shards", default="1", help="comma-separated process counts per MPPI batch, compared side by side")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        from lgbnd.model.checkpoint import load_checkpoint

        model, label = load_checkpoint(args.checkpoint), args.checkpoint
    else:
        torch.manual_seed(0)
        model, label = LGBND(), "random init"
    model = model.to(args.device).eval()
    shard_counts = [int(v) for v in args.shards.split(",")]
    dyns = {k: planner_dynamics(model, k) for k in shard_counts}
    store, target, mask = task(args.side, args.density)
    batches = [2**i for i in range(args.max_batch.bit_length()) if 2**i <= args.max_batch]
    for dyn in dyns.values():
        for _ in range(args.warmup):
            plan_mppi(dyn, store, target, mask=mask, budget=None, iterations=1, batch_size=2, seed=0)
    rollouts = {k: [] for k in shard_counts}
    l1 = {k: [] for k in shard_counts}
    for b in batches:
        runs = {k: [] for k in shard_counts}
        for s in range(args.repeats):  # shard counts take turns, so load changes hit them alike
            for k, dyn in dyns.items():
                runs[k].append(plan_mppi(dyn, store, target, mask=mask, budget=args.budget, batch_size=b, seed=s))
        for k in shard_counts:
            rollouts[k].append(np.mean([r.rollouts for r in runs[k]]))
            best = [r.score if r.improves else r.candidate.score for r in runs[k] if r.evaluated]  # best predicted
            scores = [v for v in best if np.isfinite(v)]
            l1[k].append(np.mean(scores) if scores else float("nan"))
            l1_text = f"{l1[k][-1] * 1e3:.2f}e-3 m" if np.isfinite(l1[k][-1]) else "none (no rollout finished)"
            print(f"  batch {b}, {k} shard(s): {rollouts[k][-1]:.1f} rollouts (batches {runs[k][0].batch_sizes}), "
                  f"L1 {l1_text}, verdicts {[r.verdict for r in runs[k]]}", file=sys.stderr)
    for dyn in dyns.values():
        dyn.close()
    now = runs[shard_counts[0]][0].current_score
    print(f"Planning with a {args.budget:g} s budget, L-GBND ({label}), {len(store)} particles, "
          f"{target.shape[1]}x{target.shape[0]} target, L1 now {now * 1e3:.2f}e-3 m, {args.repeats} plan(s) per cell\n")
    print("| Batch | " + " | ".join(str(b) for b in batches) + " |")
    print("|---|" + "---|" * len(batches))
    for k in shard_counts:
        tag = f", {k} processes" if len(shard_counts) > 1 else ""
        print(f"| # rollouts{tag} | " + " | ".join(f"{r:.1f}" for r in rollouts[k]) + " |")
        print(f"| L1 (1e-3 m){tag} | " + " | ".join("-" if not np.isfinite(v) else f"{v * 1e3:.2f}" for v in l1[k]) + " |")
    one = shard_counts[0]
    for k in shard_counts[1:]:
        ratio = [a / c if c > 0 else float("nan") for a, c in zip(rollouts[k], rollouts[one])]
        print(f"| rollouts, {k} vs {one} processes | " + " | ".join("-" if not np.isfinite(r) else f"{r:.2f}x"
                                                                   for r in ratio) + " |")
    print()
    print("machine: " + describe_machine(args.device))
    return 0


if __name__ == "__main__":
    sys.exit(main())
