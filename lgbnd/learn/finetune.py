"""Fine-tuning without particle correspondences (paper Sec. IV-D): Chamfer + Earth Mover's.

Real sensors give a fresh point cloud per frame, with no identity of points across frames
and no velocities. Fine-tuning therefore starts each rollout from an observed cloud with
zero velocity history, rolls the model out for ``horizon`` steps (differentiably), and
compares the predicted particles with the cloud observed ``horizon`` steps later, both
restricted to the region the tool can affect (within ``region`` m, in x-y, of any tip
position of the window). The loss is Chamfer distance (mean squared nearest-neighbour
distance, both ways) plus the exact Earth Mover's distance on squared distances, solved by
POT (``ot.emd2``; the plan is constant w.r.t. the points, so gradients flow through the
cost matrix). Until real data exists, ``observe`` turns simulated frames of another
material into "pseudo-real" observations: a random subset of the particles with sensor
noise, resampled independently every frame.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from lgbnd.model.checkpoint import load_checkpoint, read_config, save_checkpoint
from lgbnd.model.dynamics import LGBND, PackedState
from lgbnd.model.frames import vectors_to_world
from lgbnd.sim.dataset import WindowReader
from lgbnd.learn.training import TrainConfig, _latest, run_loop, shuffled_windows


def observe(positions: np.ndarray, rng: np.random.Generator, keep: float = 0.8, noise: float = 0.002) -> np.ndarray:
    """A pseudo-real sensor reading of particle positions: random subset plus Gaussian noise."""
    n = len(positions)
    idx = rng.choice(n, size=max(1, int(round(keep * n))), replace=False)
    return positions[idx] + rng.normal(0.0, noise, (len(idx), 3))


def region(points: torch.Tensor, tips_xy: torch.Tensor, radius: float) -> torch.Tensor:
    d = torch.cdist(points[:, :2].double(), tips_xy.double()).amin(dim=1)
    return d <= radius


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared distances with a finite gradient everywhere (cdist's is NaN at 0)."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    d = _sq_dist(a, b)
    return d.amin(dim=1).mean() + d.amin(dim=0).mean()


def emd(a: torch.Tensor, b: torch.Tensor, squared: bool = True) -> torch.Tensor:
    import ot  # POT, the optional-transport library

    cost = _sq_dist(a, b) if squared else torch.cdist(a, b)
    wa = torch.full((len(a),), 1.0 / len(a), dtype=cost.dtype, device=cost.device)
    wb = torch.full((len(b),), 1.0 / len(b), dtype=cost.dtype, device=cost.device)
    return ot.emd2(wa, wb, cost)


def differentiable_rollout(model: LGBND, state: PackedState, poses: torch.Tensor, horizon: int) -> torch.Tensor:
    """Positions after ``horizon`` steps, with gradients w.r.t. the GNN's parameters."""
    h = model.history
    for k in range(horizon):
        g = model.prepare(state, poses[:, k : k + h + 2])
        disp = vectors_to_world(model.predict_displacement(g).double(), g.yaw.double())
        pos = state.pos.index_add(0, g.active, disp)
        last = torch.zeros_like(state.pos, dtype=torch.float32).index_add(0, g.active, disp.float())
        hist = torch.cat([state.hist[:, 1:], last[:, None]], dim=1)
        state = PackedState(pos, hist, state.sample, state.num_samples)
    return state.pos


def observed_batch(windows: list[dict], history: int, rng: np.random.Generator, device):
    """Observed clouds at the window's frame H (zero history) and at its last frame."""
    starts, ends = [], []
    for w in windows:
        p = w["positions"].astype(np.float64)
        starts.append(observe(p[history], rng))
        ends.append(observe(p[-1], rng))
    counts = torch.tensor([len(s) for s in starts])
    state = PackedState(
        torch.from_numpy(np.concatenate(starts)).to(device),
        torch.zeros(int(counts.sum()), history, 3, device=device),
        torch.repeat_interleave(torch.arange(len(windows)), counts).to(device),
        len(windows),
    )
    poses = torch.from_numpy(np.stack([w["tool_poses"] for w in windows])).to(device)
    return state, poses, [torch.from_numpy(e).to(device) for e in ends]


def cloud_losses(model, state, poses, observed, horizon, radius, grad=True):
    """Per-window (chamfer, emd) between the predicted and the observed region."""
    with torch.set_grad_enabled(grad):
        pred = differentiable_rollout(model, state, poses, horizon)
        out = []
        for b, obs in enumerate(observed):
            tips = poses[b, :, :2]
            p = pred[state.sample == b]
            p, o = p[region(p, tips, radius)], obs[region(obs, tips, radius)]
            if len(p) == 0 or len(o) == 0:
                continue
            out.append((chamfer(p, o), emd(p, o)))
    return out


def finetune(cfg: TrainConfig, base: str, horizon: int = 3, radius: float = 0.12, progress: bool = True) -> Path:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    resume, start = _latest(out)
    model = load_checkpoint(resume or base, cfg.device).train()
    base_extra = read_config(base)["extra"]
    reader = WindowReader(cfg.data, history=model.history + 1, future=horizon, shuffle=True, seed=cfg.seed)
    stream = shuffled_windows(reader, cfg.shuffle_buffer, cfg.seed)

    def loss_fn():
        state, poses, observed = observed_batch([next(stream) for _ in range(cfg.batch)], model.history, rng, cfg.device)
        pairs = cloud_losses(model, state, poses, observed, horizon, radius)
        if not pairs:
            return None, {}
        return torch.stack([c + e for c, e in pairs]).mean(), {}

    def save(folder, steps):
        extra = {**base_extra, "finetune": asdict(cfg), "finetune_base": str(base), "steps_finetune": steps}
        return save_checkpoint(model, folder, extra=extra)

    return run_loop(cfg, start, model.gnn.parameters(), loss_fn, save, "finetune", progress)


def cloud_error(model: LGBND, windows: list[dict], horizon: int, radius: float = 0.12, seed: int = 0) -> dict:
    """Mean Chamfer (mean nearest-neighbour distance, mm) and EMD (mean transport distance, mm)."""
    rng = np.random.default_rng(seed)
    ch, em = [], []
    for lo in range(0, len(windows), 4):
        state, poses, observed = observed_batch(windows[lo : lo + 4], model.history, rng, model.device)
        with torch.no_grad():
            pred = differentiable_rollout(model, state, poses, horizon)
        for b, obs in enumerate(observed):
            tips = poses[b, :, :2]
            p = pred[state.sample == b]
            p, o = p[region(p, tips, radius)], obs[region(obs, tips, radius)]
            if len(p) and len(o):
                d = torch.cdist(p, o)
                ch.append(float((d.amin(1).mean() + d.amin(0).mean()) / 2) * 1000)
                em.append(float(emd(p, o, squared=False)) * 1000)
    return {"windows": len(windows), "chamfer_mm": float(np.mean(ch)), "emd_mm": float(np.mean(em))}
