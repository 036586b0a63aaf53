"""bf16 against fp32 (``LGBND.precision``): speed, rollout error and what the planner would choose.

On one set of planner-style scoops (random penetrate-drag-scoop trajectories over a bumpy
bed, sampled the way MPPI samples them), both precisions roll out the same batch; the
table gives per-precision time per sample-step, the predicted-L1 cost of every scoop, the
rank correlation of the bf16 costs with the fp32 ones (Spearman), whether both pick the
same best scoop, and how far the predicted particles and heightmaps drift apart. With
``--data`` (a dataset folder, e.g. the held-out split) it also scores 10-step windows
against the simulator in both precisions.

    python bench/bench_precision.py [--checkpoint DIR] [--scoops 64] [--batch 16] [--threads 1]
                                    [--data ~/.cache/lgbnd/data/heldout --windows 60]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from bench_plan import task  # noqa: E402  (the bench's bumpy bed and dig-a-pit target)

from lgbnd.model.checkpoint import load_checkpoint  # noqa: E402
from lgbnd.model.machine import describe_machine  # noqa: E402
from lgbnd.plan import ModelDynamics, ParamSpace, Scorer, Workspace, draw_samples, tool_path  # noqa: E402


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def scoop_paths(store, target, mask, scoop, n: int, seed: int) -> tuple[list[np.ndarray], Scorer]:
    scorer = Scorer.of(target, mask, store, None)
    space = ParamSpace("pds", Workspace.of(target))
    now, _ = scorer.now(store)
    fallback = float(np.nanmedian(now))

    def path_of(u):
        return tool_path(store, space.to_params(u), fallback)

    _, paths = draw_samples(np.random.default_rng(seed), space, None, n, path_of,
                            lambda poses: space.workspace.admits(poses, scoop))
    return paths, scorer


def run(model, store, paths, scorer, batch: int) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Costs (n,), heightmaps (n, ny, nx), seconds, sample-steps."""
    dyn = ModelDynamics(model)
    maps, seconds, steps = [], 0.0, 0
    for lo in range(0, len(paths), batch):
        part = paths[lo : lo + batch]
        t0 = time.perf_counter()
        pred = dyn.predict(store, part, scorer.grid)
        seconds += time.perf_counter() - t0
        steps += sum(len(p) - 1 for p in part)
        maps.append(pred.heightmaps)
    maps = np.concatenate(maps)
    return scorer.l1(maps), maps, seconds, steps


def compare_scoops(model, args) -> None:
    """The table over planner-style scoops: speed, cost ranking and drift of bf16 against fp32."""
    store, target, mask = task(args.side, model.fill_density, args.seed)
    paths, scorer = scoop_paths(store, target, mask, model.scoop, args.scoops, args.seed)
    run(model, store, paths[:2], scorer, 2)  # warm-up (oneDNN kernels for both precisions)
    model.precision = "bf16"
    run(model, store, paths[:2], scorer, 2)
    results = {}
    for precision in ("fp32", "bf16"):
        model.precision = precision
        results[precision] = run(model, store, paths, scorer, args.batch)
    # the floor of "drift": fp32 again with another batch grouping, which changes only float rounding
    model.precision = "fp32"
    regrouped = run(model, store, paths, scorer, max(1, args.batch // 2))
    (c32, m32, s32, n32), (c16, m16, s16, n16) = results["fp32"], results["bf16"]

    def versus(costs, maps):
        ok = np.isfinite(c32) & np.isfinite(costs)
        same = np.argmin(np.where(ok, c32, np.inf)) == np.argmin(np.where(ok, costs, np.inf))
        drift = 1e3 * np.nanmean(np.abs(maps - m32), axis=(1, 2))
        return (f"{spearman(c32[ok], costs[ok]):.4f} | {'yes' if same else 'no'} | "
                f"{np.nanmean(drift):.3f} / {np.nanmax(drift):.3f}")
    print(f"bf16 vs fp32: {len(paths)} scoops ({np.mean([len(p) - 1 for p in paths]):.0f} steps on average), "
          f"batch {args.batch}, checkpoint {args.checkpoint}, {len(store)} particles\n")
    print("| precision | ms per sample-step | speed-up | costs: Spearman vs fp32 | same best scoop | "
          "heightmap drift vs fp32 (mm, mean / max) |")
    print("|---|---|---|---|---|---|")
    print(f"| fp32 | {1e3 * s32 / n32:.2f} | 1.00x | 1 | yes | 0 |")
    print(f"| fp32, batch {max(1, args.batch // 2)} (rounding only) | {1e3 * regrouped[2] / regrouped[3]:.2f} | "
          f"{s32 / regrouped[2]:.2f}x | {versus(regrouped[0], regrouped[1])} |")
    print(f"| bf16 | {1e3 * s16 / n16:.2f} | {s32 / s16:.2f}x | {versus(c16, m16)} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="models/lgbnd-sapien-v1")
    ap.add_argument("--scoops", type=int, default=64, help="0: skip the scoop comparison")
    ap.add_argument("--batch", type=int, default=16, help="scoops rolled out together")
    ap.add_argument("--side", type=float, default=0.4, help="bed side, m")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", help="dataset folder: also score 10-step windows against the simulator")
    ap.add_argument("--windows", type=int, default=60)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint).eval()
    if args.scoops > 0:
        compare_scoops(model, args)
    if args.data:
        from lgbnd.learn.evaluation import evaluate, load_windows

        windows = load_windows(args.data, model.history, 10, args.windows, stride=8)
        print(f"\n10-step windows against the simulator ({len(windows)} windows of {args.data})\n")
        print("| precision | heightmap L1 (mm) | one-step error, moving particles (mm) | false motion (mm) |")
        print("|---|---|---|---|")
        for precision in ("fp32", "bf16"):
            model.precision = precision
            r = evaluate(model, windows, precision)
            print(f"| {precision} | {r.heightmap_l1_mm:.3f} | {r.one_step_moving_mm:.2f} | {r.false_motion_mm:.3f} |")
    print("\nmachine: " + describe_machine("cpu"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
