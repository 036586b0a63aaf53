"""Fine-tuning without particle correspondences (paper Sec. IV-D): Chamfer + Earth Mover's.

Real sensors give a fresh point cloud per frame, with no identity of points across frames
and no velocities. Fine-tuning therefore starts each rollout from an observed cloud with
zero velocity history, rolls the model out for ``horizon`` steps (differentiably), and
compares the predicted particles with the cloud observed ``horizon`` steps later, both
restricted to the region the tool can affect (within ``region`` m, in x-y, of any tip
position of the window). The loss is Chamfer distance (mean squared nearest-neighbour
distance, both ways) plus the exact Earth Mover's distance on squared distances, solved by
POT (``ot.emd2``; the plan is constant w.r.t. the points, so gradients flow through the
cost matrix).

Two kinds of data. Observed episodes (``lgbnd data import``: a robot's recording) are read
as they are: a sensor sees the terrain's surface only, so each window starts from its
observed cloud filled into particles as the model fills a heightmap (``fill_observed``:
the ground filled downwards, what the scoop holds resampled inside the bucket), and the
particles of the prediction seen from above (``top_surface``), where the cloud observed then
saw terrain (``where_observed``), are matched with that cloud's points seen from above.
Simulated episodes are turned into "pseudo-real" observations by ``observe``: a random subset
of the particles with sensor noise, resampled independently every frame, compared whole.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from lgbnd.model.checkpoint import load_checkpoint, read_config, save_checkpoint
from lgbnd.model.dynamics import LGBND, PackedState
from lgbnd.model.frames import vectors_to_world
from lgbnd.model.tool import HEAP_MARGIN, HELD_MARGIN, from_tool_frame, inside_bucket, to_tool_frame
from lgbnd.sim.dataset import WindowReader
from lgbnd.learn.observed import ObservedReader, is_observed
from lgbnd.learn.training import TrainConfig, _latest, run_loop, shuffled_windows
from lgbnd_types import Grid, heightmap_to_particles

FILL_DEPTH = 0.05  # m, an observed surface is filled this deep (as lgbnd predict fills a heightmap)
REACH = 0.04  # m, particles are made this far past the compared region, so its edge has neighbours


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


def resting_state(clouds: list[np.ndarray], history: int, device) -> PackedState:
    """One window's cloud per sample as particles at rest: a sensor sees no velocities, so no history."""
    counts = torch.tensor([len(c) for c in clouds])
    return PackedState(torch.from_numpy(np.concatenate(clouds)).to(device),
                       torch.zeros(int(counts.sum()), history, 3, device=device),
                       torch.repeat_interleave(torch.arange(len(clouds)), counts).to(device), len(clouds))


def observed_batch(windows: list[dict], history: int, rng: np.random.Generator, device):
    """Observed clouds at the window's frame H (zero history) and at its last frame."""
    starts, ends = [], []
    for w in windows:
        p = w["positions"].astype(np.float64)
        starts.append(observe(p[history], rng))
        ends.append(observe(p[-1], rng))
    state = resting_state(starts, history, device)
    poses = torch.from_numpy(np.stack([w["tool_poses"] for w in windows])).to(device)
    return state, poses, [torch.from_numpy(e).to(device) for e in ends]


def cloud_losses(model, state, poses, observed, horizon, radius, grad=True, seen=None):
    """Per-window (chamfer, emd) between the predicted and the observed region; ``seen(predicted, observed)``
    maps a window's predicted particles to what the sensor would have seen of them (default: all)."""
    with torch.set_grad_enabled(grad):
        pred = differentiable_rollout(model, state, poses, horizon)
        out = []
        for b, obs in enumerate(observed):
            tips = poses[b, :, :2]
            p = pred[state.sample == b]
            if seen is not None:
                p = seen(p, obs)
            p, o = p[region(p, tips, radius)], obs[region(obs, tips, radius)]
            if len(p) == 0 or len(o) == 0:
                continue
            out.append((chamfer(p, o), emd(p, o)))
    return out


# -- observed episodes (real clouds) ----------------------------------------------------------------
def top_surface(points: torch.Tensor, radius: float) -> torch.Tensor:
    """The points seen from above: those with no other point higher within ``radius`` in x-y (a gather:
    gradients reach the chosen points). ``radius`` about the particle spacing keeps one per column."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return points
    p = points.detach().cpu().numpy()
    pairs = cKDTree(p[:, :2]).query_pairs(radius, output_type="ndarray")
    highest_near = p[:, 2].copy()
    np.maximum.at(highest_near, pairs[:, 0], p[pairs[:, 1], 2])
    np.maximum.at(highest_near, pairs[:, 1], p[pairs[:, 0], 2])
    return points[torch.from_numpy(p[:, 2] >= highest_near).to(points.device)]


def where_observed(points: torch.Tensor, observed: torch.Tensor, radius: float) -> torch.Tensor:
    """The points with an observed point within ``radius`` in x-y (a gather). A sensor's cloud misses what
    the scoop and the relief hide (about 40% of the surface near the path, for the material bench's depth
    camera): predicted surface there has nothing to be compared with, and a balanced transport to the
    cloud would drag it onto the seen part."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(observed) == 0:
        return points[:0]
    d, _ = cKDTree(observed[:, :2].detach().cpu().numpy()).query(points[:, :2].detach().cpu().numpy())
    return points[torch.from_numpy(d <= radius).to(points.device)]


def seen_surface(model: LGBND):
    """``cloud_losses``' ``seen`` for observed clouds: the predicted top surface where the cloud saw terrain."""
    r = surface_radius(model)
    return lambda p, obs: where_observed(top_surface(p, r), obs, r)


def surface_radius(model: LGBND) -> float:
    """x-y radius of ``top_surface``: three quarters of the particle spacing the model fills terrain at."""
    return 0.75 * model.fill_density ** (-1.0 / 3.0)


def fill_observed(cloud: np.ndarray, pose: np.ndarray, model: LGBND, seed: int) -> np.ndarray:
    """Particles of an observed surface cloud, as the model sees terrain: the ground filled ``FILL_DEPTH``
    down from its max-z heightmap at the model's density, and what the scoop holds (points inside the
    bucket) resampled on the same lattice inside the bucket, up to the held surface."""
    density = model.fill_density
    spacing = density ** (-1.0 / 3.0)
    cloud = np.asarray(cloud, np.float64)
    held = inside_bucket(to_tool_frame(cloud, pose), model.scoop, HELD_MARGIN, HEAP_MARGIN)
    parts = []
    ground = cloud[~held]
    if len(ground):
        grid = Grid.covering(ground, spacing, snap=True)
        parts.append(heightmap_to_particles(grid.heightmap(grid.render(ground)), FILL_DEPTH, density, seed=seed).positions)
    if held.any():
        local = to_tool_frame(cloud[held], pose)
        s = model.scoop
        xs, ys = np.arange(-s.length, 0, spacing) + spacing / 2, np.arange(-s.width / 2, s.width / 2, spacing) + spacing / 2
        zs = np.arange(0, s.wall_height + HEAP_MARGIN, spacing) + spacing / 2
        lattice = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
        # the held surface over each lattice column: the highest held point within one spacing
        near = np.abs(lattice[:, None, :2] - local[None, :, :2]).max(-1) <= spacing
        top = np.where(near, local[None, :, 2], -np.inf).max(1)
        inside = lattice[lattice[:, 2] <= top]
        if len(inside):
            parts.append(from_tool_frame(inside, np.broadcast_to(pose, (len(inside), 6))))
    return np.concatenate(parts) if parts else np.empty((0, 3))


def near_path(points: np.ndarray, tips_xy: np.ndarray, radius: float) -> np.ndarray:
    d = np.sqrt(((points[:, None, :2] - tips_xy[None, :, :]) ** 2).sum(-1)).min(1)
    return points[d <= radius]


def observed_cloud_batch(windows: list[dict], model: LGBND, radius: float, device, seed: int = 0):
    """Filled particles of each window's cloud at frame H (zero history), its tool poses, and the
    surface observed at its last frame (top point per cell)."""
    h = model.history
    starts, ends = [], []
    for i, w in enumerate(windows):
        poses = np.asarray(w["tool_poses"], np.float64)
        tips = poses[:, :2]
        start = near_path(np.asarray(w["clouds"][h], np.float64), tips, radius + 2 * REACH)
        starts.append(near_path(fill_observed(start, poses[h], model, seed + i), tips, radius + REACH))
        ends.append(top_surface(torch.from_numpy(np.asarray(w["clouds"][-1], np.float64)), surface_radius(model)).to(device))
    state = resting_state(starts, h, device)
    poses = torch.from_numpy(np.stack([np.asarray(w["tool_poses"], np.float64) for w in windows])).to(device)
    return state, poses, ends


def surface_losses(model, state, poses, observed, horizon, radius, grad=True):
    """Per-window (chamfer, emd) between the predicted and the observed surface near the tool's path."""
    return cloud_losses(model, state, poses, observed, horizon, radius, grad, seen=seen_surface(model))


def observed_error(model: LGBND, windows: list[dict], horizon: int, radius: float = 0.12) -> dict:
    """``cloud_error`` on observed windows: mean Chamfer and EMD (mm) of the surfaces (``surface_losses``),
    and the same for "nothing moves" (the first cloud's particles as they are): two samplings of one surface
    lie some millimetres apart, so that row is the floor to read the model's against."""
    sums: dict[str, list[float]] = {"chamfer_mm": [], "emd_mm": [], "no_motion_chamfer_mm": [], "no_motion_emd_mm": []}
    for lo in range(0, len(windows), 4):
        state, poses, observed = observed_cloud_batch(windows[lo : lo + 4], model, radius, model.device, seed=lo)
        with torch.no_grad():
            pred = differentiable_rollout(model, state, poses, horizon)
        for b, obs in enumerate(observed):
            tips = poses[b, :, :2]
            o = obs[region(obs, tips, radius)]
            for prefix, cloud in (("", pred), ("no_motion_", state.pos)):
                p = seen_surface(model)(cloud[state.sample == b], obs)
                p = p[region(p, tips, radius)]
                if not (len(p) and len(o)):
                    break
                d = torch.cdist(p, o)
                sums[prefix + "chamfer_mm"].append(float((d.amin(1).mean() + d.amin(0).mean()) / 2) * 1000)
                sums[prefix + "emd_mm"].append(float(emd(p, o, squared=False)) * 1000)
    if not sums["chamfer_mm"]:
        raise ValueError("no observed window has points near the tool's path to compare")
    return {"windows": len(windows), **{k: float(np.mean(v)) for k, v in sums.items()}}


def finetune(cfg: TrainConfig, base: str, horizon: int = 3, radius: float = 0.12, progress: bool = True) -> Path:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    resume, start = _latest(out)
    model = load_checkpoint(resume or base, cfg.device).train()
    base_extra = read_config(base)["extra"]
    real = is_observed(cfg.data)
    reader = (ObservedReader if real else WindowReader)(cfg.data, history=model.history + 1, future=horizon,
                                                        shuffle=True, seed=cfg.seed)
    stream = shuffled_windows(reader, cfg.shuffle_buffer, cfg.seed)
    batches = itertools.count()  # seeds each batch's fill

    def loss_fn():
        windows = [next(stream) for _ in range(cfg.batch)]
        if real:
            state, poses, observed = observed_cloud_batch(windows, model, radius, cfg.device, seed=next(batches) * cfg.batch)
            pairs = surface_losses(model, state, poses, observed, horizon, radius)
        else:
            state, poses, observed = observed_batch(windows, model.history, rng, cfg.device)
            pairs = cloud_losses(model, state, poses, observed, horizon, radius)
        if not pairs:
            return None, {}
        return torch.stack([c + e for c, e in pairs]).mean(), {}

    def save(folder, steps):
        extra = {**base_extra, "finetune": asdict(cfg), "finetune_base": str(base), "steps_finetune": steps,
                 "finetune_horizon": horizon, "finetune_data": finetune_sources(cfg.data)}
        return save_checkpoint(model, folder, extra=extra)

    return run_loop(cfg, start, model.gnn.parameters(), loss_fn, save, "finetune", progress)


def finetune_sources(data) -> list[dict]:
    """What a fine-tuning run read, for its model card: each recording (observed data) or folder (simulated)."""
    from lgbnd.learn.observed import recordings_of
    from lgbnd.sim.dataset import data_dirs

    if is_observed(data):
        return [{"recording": r["file"], "sha256": r["sha256"], "cloud_topic": r["cloud_topic"],
                 "tool_frame": r["tool_frame"], "world_frame": r["world_frame"]} for r in recordings_of(data)]
    return [{"simulated": str(folder)} for folder in data_dirs(data)]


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
