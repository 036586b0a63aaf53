"""Variants of ``lgbnd train finetune`` that look for why Chamfer + EMD fine-tuning to the material bench's
second material makes the model worse (docs/your-robot-data.md, "A second material, end to end").

Each variant changes one thing in ``lgbnd.learn.finetune`` for this run only, trains like the command
(batch 4, horizon 3, seed 0) from ``--base`` and writes a checkpoint to ``--out``; score it with
``lgbnd eval --data MATERIAL/sim/heldout --horizon 0 --episodes 14 --checkpoint OUT/final``.

* ``chamfer``: Chamfer alone (no transport term); ``--data`` observed (``lgbnd data import``) or simulated;
* ``clean``: simulated episodes; inputs the clean particle positions at rest, targets the noisy subsets;
* ``history``: simulated episodes; inputs a noisy subset with the particles' true velocity history.

    python bench/finetune_variants.py chamfer --data runs/material/observed/train --out runs/ft-chamfer
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from lgbnd.learn import finetune as F
from lgbnd.learn.training import TrainConfig
from lgbnd.model.dynamics import PackedState


def _poses(windows, device):
    return torch.from_numpy(np.stack([w["tool_poses"] for w in windows])).to(device)


def clean_inputs(windows, history, rng, device):
    """Every particle where it is, at rest; the target a pseudo-real observation as finetune's."""
    starts = [w["positions"][history].astype(np.float64) for w in windows]
    ends = [torch.from_numpy(F.observe(w["positions"][-1].astype(np.float64), rng)).to(device) for w in windows]
    return F.resting_state(starts, history, device), _poses(windows, device), ends


def true_history(windows, history, rng, device):
    """finetune's noisy subset as the input, with those particles' velocity history from the simulator."""
    starts, hists, ends = [], [], []
    for w in windows:
        p = w["positions"].astype(np.float64)
        idx = rng.choice(p.shape[1], size=max(1, int(round(0.8 * p.shape[1]))), replace=False)
        starts.append(p[history][idx] + rng.normal(0.0, 0.002, (len(idx), 3)))
        hists.append((p[1:history + 1, idx] - p[:history, idx]).transpose(1, 0, 2).astype(np.float32))
        ends.append(torch.from_numpy(F.observe(p[-1], rng)).to(device))
    rest = F.resting_state(starts, history, device)
    state = PackedState(rest.pos, torch.from_numpy(np.concatenate(hists)).to(device), rest.sample, rest.num_samples)
    return state, _poses(windows, device), ends


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("variant", choices=["chamfer", "clean", "history"])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--base", default="models/lgbnd-sapien-v3")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--lr", type=float, default=1e-4)
    args = p.parse_args()
    if args.variant == "chamfer":
        F.emd = lambda a, b, squared=True: torch.zeros((), dtype=a.dtype, device=a.device)
    elif F.is_observed(args.data):
        raise SystemExit(f"{args.variant} needs simulated episodes (particle positions); {args.data} is observed")
    else:
        F.observed_batch = clean_inputs if args.variant == "clean" else true_history
    torch.set_num_threads(1)
    F.finetune(TrainConfig(data=args.data, out=args.out, steps=args.steps, batch=4, lr=args.lr, seed=0), args.base,
               horizon=3)


if __name__ == "__main__":
    main()
