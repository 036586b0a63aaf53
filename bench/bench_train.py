"""Training speed: one dynamics training step with today's code (``lgbnd.model.reference``) and the current one.

Both run the shipped recipe's loss (``lgbnd.learn.training.train_dynamics``'s: the proposer's region, noise,
push-forward, window weighting, Adam) on the same windows of a dataset, alternately, from the same
weights and seed. "Today's" is the frozen pre-issue-12 step (``reference_prepare`` and
``reference_gnn_forward``, patched into a copy of the model); the current one is the library as it
is. Prints steps/s of each, their ratio, and both loss curves side by side (exact mode: they agree).
``--bf16`` adds a third: the current step with the model's ``precision="bf16"`` (the push-forward
step and the loss's forward; with gradients that is torch's bfloat16 autocast, the backward
following it), and how far its losses drift from fp32's. On a CPU without AMX or AVX-512 BF16
autocast emulates bfloat16 (``lgbnd.model.machine.cpu_multiplies_bf16``): expect it slower.

    python bench/bench_train.py --data ~/.cache/lgbnd/data/train [--steps 30] [--batch 8] [--bf16]
"""

from __future__ import annotations

import argparse
import copy
import random
import time
import types

import numpy as np
import torch

from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.model.dynamics import LGBND
from lgbnd.model.machine import describe_machine
from lgbnd.model.models_dir import default_checkpoint
from lgbnd.model.reference import reference_gnn_forward, reference_prepare, reference_view
from lgbnd.sim.dataset import WindowReader
from lgbnd.learn.training import TrainConfig, adam, dynamics_targets, pushforward_batch, shuffled_windows, step_loss, window_batch


def todays(model: LGBND) -> LGBND:
    """A deep copy of ``model`` whose step preparation and GNN are the frozen pre-issue-12 ones."""
    old = copy.deepcopy(model)
    old.prepare = types.MethodType(reference_prepare, old)
    old.view = types.MethodType(reference_view, old)
    gnn = old.gnn

    def forward(node_x, node_class, edge_x, senders, receivers, outputs=None):
        return reference_gnn_forward(gnn, node_x, node_class, edge_x, senders, receivers)[:outputs]

    gnn.forward = forward
    return old


def training_step(model: LGBND, opt: torch.optim.Optimizer, windows: list[dict], cfg: TrainConfig, pushed: bool,
                  seed: int) -> float:
    """``train_dynamics``'s step on ``windows``; the noise is drawn from ``seed`` so all models see the same."""
    torch.manual_seed(seed)
    if pushed:
        state, poses, nxt = pushforward_batch(model, windows, cfg, cfg.noise)
        g, target = dynamics_targets(model, state, poses, nxt, cfg)
    else:
        state, poses, nxt = window_batch(windows, model.history, "cpu")
        g, target = dynamics_targets(model, state, poses, nxt, cfg, noise=cfg.noise)
    loss = step_loss(model, g, target, state, cfg.loss_weighting)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--bf16", action="store_true", help="also the current step with precision bf16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or str(default_checkpoint())
    # the shipped v3 recipe (its model card): proposer region, noise 5e-4, push-forward 0.5, window weighting
    cfg = TrainConfig(data=args.data, out="", batch=args.batch, lr=1e-4, lr_final=1e-4, region="proposer",
                      noise=5e-4, pushforward=0.5, loss_weighting="window")
    new = load_checkpoint(checkpoint).train()
    new.proposer.eval()
    models = {"today": todays(new), "current": new}
    if args.bf16:
        models["current, bf16"] = copy.deepcopy(new)
        models["current, bf16"].precision = "bf16"
    # today's per-tensor Adam (torch's CPU default) against the training loop's
    opts = {name: torch.optim.Adam(m.gnn.parameters(), lr=cfg.lr, foreach=False) if name == "today" else adam(m.gnn.parameters(), cfg.lr)
            for name, m in models.items()}
    stream = shuffled_windows(WindowReader(args.data, history=new.history + 1, future=2, shuffle=True, seed=0), 256, 0)
    rng = random.Random(0)
    print(describe_machine())
    print(f"\n## Training step, today's code vs the current: {checkpoint}, batch {args.batch}, v3 recipe\n")
    times = {name: [] for name in models}
    losses = {name: [] for name in models}
    for step in range(args.steps + 1):  # step 0 warms up
        windows = [next(stream) for _ in range(args.batch)]
        pushed = rng.random() < cfg.pushforward
        order = list(models) if step % 2 else list(models)[::-1]
        for name in order:
            t0 = time.perf_counter()
            loss = training_step(models[name], opts[name], windows, cfg, pushed, seed=step)
            if step:
                times[name].append(time.perf_counter() - t0)
                losses[name].append(loss)
    ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    print("| code | ms / step (median) | steps / s | speed-up |")
    print("|---|---|---|---|")
    for name in models:
        print(f"| {name} | {ms[name]:.1f} | {1e3 / ms[name]:.2f} | {ms['today'] / ms[name]:.2f}x |")
    for name in list(models)[1:]:
        rel = [abs(a - b) / abs(a) for a, b in zip(losses["today"], losses[name])]
        print(f"\nloss, today vs {name}, step 1 / {len(rel) // 2} / {len(rel)}: "
              + " / ".join(f"{losses['today'][i]:.6f} vs {losses[name][i]:.6f}" for i in (0, len(rel) // 2 - 1, len(rel) - 1))
              + f"; largest relative difference {max(rel):.1e}")


if __name__ == "__main__":
    main()
