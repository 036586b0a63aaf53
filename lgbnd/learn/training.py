"""Training the dynamics GNN and the RoI proposer on simulated episodes.

Choices (the paper leaves them open; each dynamics choice is a ``TrainConfig`` field whose
default is v0's recipe, measured against the others in docs/data-and-training.md):

* Training region (``region``): "proposer" trains the GNN on what the RoI proposer selects
  plus the observed moving set, i.e. on the inputs inference will give it plus the particles
  it must learn to move; "moving" (v0) uses the moving set dilated by ``margin``, which needs
  the future and which the proposer does not reproduce at inference.
* Drift: Gaussian noise (``noise`` m) on the input displacement history, and a push-forward
  step (``pushforward``: the share of batches where the model first steps once without
  gradient and the loss is taken on the state it reached), so the network learns to correct
  its own one-step errors.
* The carried-load prior (``GNNConfig.carry_prior``): the rigid-carry displacement of held
  particles is a node feature and the target is the residual on it.
* ``loss_weighting`` "window" averages the MSE per window before the batch mean;
  ``feature_floor`` bounds the normaliser std from below so a feature constant in training
  cannot be amplified at inference.
* Normalisation statistics are measured on the first ``stats_batches`` batches and stored
  in the checkpoint.
* Resume: weights and the step counter come from the latest checkpoint in ``out``; the
  optimiser restarts (Adam moments are not stored, to keep checkpoints pickle-free).
"""

from __future__ import annotations

import csv
import json
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from tqdm import tqdm

from lgbnd.learn import distributed
from lgbnd.model.checkpoint import load_checkpoint, load_cnn, read_config, save_checkpoint, save_cnn
from lgbnd.model.dynamics import LGBND, PackedState
from lgbnd.model.features import Normalizer
from lgbnd.model.frames import vectors_to_local
from lgbnd.model.gnn import GNNConfig
from lgbnd.model.graph import knn_graph
from lgbnd.model.heightmap_cnn import CNNConfig, HeightmapCNN, _crop, bed_grid, bed_heights, step_inputs
from lgbnd.model.machine import keep_freed_memory
from lgbnd.model.roi import LearnedRoI, RoIConfig
from lgbnd.sim.dataset import WindowReader, dataset_density, dataset_motions, dataset_plate_collision, motion_hull


@dataclass
class TrainConfig:
    data: str
    out: str
    steps: int = 2000
    batch: int = 4
    lr: float = 1e-3
    lr_final: float = 1e-4
    seed: int = 0
    noise: float = 2e-4  # m, std of the noise on input displacements
    moving_threshold: float = 1e-3  # m per 0.1 s step
    margin: float = 0.02  # m, static neighbourhood added around moving particles (region "moving")
    # the GNN's training region: "proposer" = what the model's RoI proposer selects plus the
    # observed moving set (what it sees at inference, plus what it must learn to move);
    # "moving" = the moving set dilated by ``margin`` (v0's recipe; uses the future)
    region: str = "moving"
    pushforward: float = 0.0  # fraction of steps trained on the model's own one-step prediction
    loss_weighting: str = "particle"  # "particle": MSE pooled over particles; "window": every window counts once
    feature_floor: float = 1e-6  # smallest node/edge normaliser std (m or unit vectors)
    min_component: int = 3  # RoI labels: moving clusters smaller than this are noise
    miss_weight: float = 4.0  # RoI loss weight where the depth map would drop moving particles
    stats_batches: int = 20
    checkpoint_every: int = 250
    shuffle_buffer: int = 256
    device: str = "cpu"
    gnn: dict = field(default_factory=dict)  # GNNConfig overrides
    roi: dict = field(default_factory=dict)  # RoIConfig overrides


# -- data ---------------------------------------------------------------------------
def shuffled_windows(reader: WindowReader, buffer: int, seed: int) -> Iterator[dict]:
    """Endless stream of windows, shuffled through a buffer (episodes are read in order)."""
    rng = random.Random(seed)
    pool: list[dict] = []
    while True:
        seen = 0
        for w in reader:
            seen += 1
            pool.append(w)
            if len(pool) >= buffer:
                yield pool.pop(rng.randrange(len(pool)))
        if seen == 0:
            raise ValueError(f"{reader.data_dir}: no training windows (all episodes flagged or too short)")
        if len(pool) < buffer:  # fewer windows than the buffer: serve the epoch shuffled
            rng.shuffle(pool)
            while pool:
                yield pool.pop()


def window_batch(windows: list[dict], history: int, device, offset: int = 0):
    """Windows of H+1+offset (+future) frames -> state at t = H+offset, tool poses t-H..t+1, positions at t+1.

    Returns (PackedState, poses (B, H+2, 6) float64, next positions (N, 3) float64).
    """
    pos, hist, nxt, sample, poses = [], [], [], [], []
    for b, w in enumerate(windows):
        p = w["positions"][offset:].astype(np.float64)
        pos.append(p[history])
        hist.append((p[1 : history + 1] - p[:history]).transpose(1, 0, 2))
        nxt.append(p[history + 1])
        sample.append(np.full(p.shape[1], b))
        poses.append(w["tool_poses"][offset : offset + history + 2])
    state = PackedState(
        torch.from_numpy(np.concatenate(pos)).to(device),
        torch.from_numpy(np.concatenate(hist).astype(np.float32)).to(device),
        torch.from_numpy(np.concatenate(sample)).to(device),
        len(windows),
    )
    return state, torch.from_numpy(np.stack(poses)).to(device), torch.from_numpy(np.concatenate(nxt)).to(device)


def moving_mask(state: PackedState, next_pos: torch.Tensor, threshold: float) -> torch.Tensor:
    return (next_pos - state.pos).abs().amax(dim=1) > threshold


SAMPLE_SPACING = 1e4  # m: samples laid this far apart in x never share a neighbour


def dilate(state: PackedState, mask: torch.Tensor, margin: float) -> torch.Tensor:
    """mask plus every particle within ``margin`` of a masked one (same sample).

    One k=1 query of every particle against a KD-tree of the masked ones: a particle is in
    when its nearest masked particle is within ``margin``.
    """
    if not bool(mask.any()):
        return mask.clone()
    pos = state.pos.detach().cpu().numpy().copy()
    pos[:, 0] += state.sample.cpu().numpy() * SAMPLE_SPACING
    dist, _ = cKDTree(pos[mask.cpu().numpy()]).query(pos, k=1, distance_upper_bound=margin)
    return torch.from_numpy(np.isfinite(dist)).to(mask.device) | mask


def filter_components(state: PackedState, mask: torch.Tensor, radius: float, min_size: int) -> torch.Tensor:
    """Drop connected clusters of masked particles smaller than ``min_size`` (noise)."""
    idx = mask.nonzero().squeeze(1)
    if idx.numel() == 0:
        return mask
    s, r = knn_graph(state.pos[idx].float(), state.sample[idx], radius, 16)
    n = idx.numel()
    graph = coo_matrix((np.ones(s.numel()), (s.cpu().numpy(), r.cpu().numpy())), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    keep = torch.from_numpy(sizes[labels] >= min_size).to(mask.device)
    out = torch.zeros_like(mask)
    out[idx[keep]] = True
    return out


# -- dynamics -------------------------------------------------------------------------
REGIONS = ("proposer", "moving")
LOSS_WEIGHTINGS = ("particle", "window")


def training_region(model: LGBND, state: PackedState, poses, moving: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """(N,) mask of the terrain particles the GNN is trained on for this step (``cfg.region``)."""
    if cfg.region == "moving":
        return dilate(state, moving, cfg.margin)
    with torch.no_grad():
        return model.proposer(model.view(state, poses)) | moving


def dynamics_targets(model: LGBND, state, poses, next_pos, cfg: TrainConfig, noise: float = 0.0):
    """Graph of one step on the training region and its tool-frame target displacements."""
    active = training_region(model, state, poses, moving_mask(state, next_pos, cfg.moving_threshold), cfg)
    if noise > 0:
        state = PackedState(state.pos, state.hist + noise * torch.randn_like(state.hist), state.sample, state.num_samples)
    g = model.prepare(state, poses, active_mask=active)
    target = vectors_to_local((next_pos[g.active] - state.pos[g.active]).float(), g.yaw)
    return g, target


def pushforward_batch(model: LGBND, windows: list[dict], cfg: TrainConfig, noise: float):
    """The state one model step after t (no gradient), as a rollout reaches it, and the truth after it.

    Windows hold H+1+2 frames. The model steps from t on the training region of t; its
    prediction becomes the positions and newest history entry at t+1, so the loss at t+1
    teaches the network to correct its own one-step errors (push-forward).
    """
    h = model.history
    state, poses, nxt = window_batch(windows, h, model.device)
    active = training_region(model, state, poses, moving_mask(state, nxt, cfg.moving_threshold), cfg)
    if noise > 0:
        state = PackedState(state.pos, state.hist + noise * torch.randn_like(state.hist), state.sample, state.num_samples)
    pushed = model.step(state, poses, active_mask=active).state
    _, poses1, nxt1 = window_batch(windows, h, model.device, offset=1)
    return pushed, poses1, nxt1


# A dynamics step's compute per window, fitted over 96 windows of the v3 recipe on an AMD EPYC: ~12 ms
# fixed, ~0.066 ms per particle that moves and ~0.041 per particle within NEAR_TOOL of the tool (what the
# proposer adds around it); 2.8 ms rms residual on a 26 ms mean. Only the ratios matter: they split a
# batch evenly over ranks (:func:`lgbnd.learn.distributed.share`).
COST_FIXED, COST_NEAR = 185.0, 0.62  # in moving particles
NEAR_TOOL = 0.08  # m


def window_cost(window: dict, history: int, threshold: float) -> float:
    """A dynamics window's expected compute in moving-particle units (``distributed.share``'s cost)."""
    p = window["positions"]
    moving = int((np.abs(p[history + 1] - p[history]).max(axis=1) > threshold).sum())
    tool = np.asarray(window["tool_poses"][history, :3], np.float32)
    near = int((np.square(p[history] - tool).sum(axis=1) < NEAR_TOOL ** 2).sum())
    return COST_FIXED + moving + COST_NEAR * near


def step_loss(model: LGBND, g, target: torch.Tensor, state: PackedState, weighting: str) -> torch.Tensor:
    """Normalised MSE of the GNN on one step; ``weighting`` "window" averages per sample first,
    so a dump window with 30 active particles counts as much as a push with 300."""
    err = (model.predict_normalized(g) - model.normalized_target(g, target)).pow(2).mean(dim=1)
    if weighting == "particle":
        return err.mean()
    sample, b = state.sample[g.active], state.num_samples
    total = torch.zeros(b, device=err.device).index_add_(0, sample, err)
    count = torch.zeros(b, device=err.device).index_add_(0, sample, torch.ones_like(err))
    has = count > 0
    return (total[has] / count[has]).mean()


def step_loss_weight(g, state: PackedState, weighting: str) -> float:
    """How many items :func:`step_loss` averages over (particles, or windows with an active particle): what
    a rank's loss weighs when several ranks share a batch. Computed only there, so one process pays nothing."""
    if distributed.world()[1] == 1:
        return 1.0
    if weighting == "particle":
        return float(g.active.shape[0])
    return float(torch.unique(state.sample[g.active]).numel())


@torch.no_grad()
def measure_normalizers(model: LGBND, batches: list, cfg: TrainConfig) -> dict[str, Normalizer]:
    nodes, edges, targets = [], [], []
    for state, poses, nxt in batches:
        g, target = dynamics_targets(model, state, poses, nxt, cfg)
        nodes.append(model.normalizers["node"].denormalize(g.node_x))
        edges.append(model.normalizers["edge"].denormalize(g.edge_x))
        targets.append(target - g.prior)
    return {
        "node": Normalizer.from_samples(torch.cat(nodes).cpu(), cfg.feature_floor),
        "edge": Normalizer.from_samples(torch.cat(edges).cpu(), cfg.feature_floor),
        "target": Normalizer.from_samples(torch.cat(targets).cpu(), min(cfg.feature_floor, 1e-4)),
    }


def _latest(out: Path) -> tuple[Path | None, int]:
    ckpts = sorted(out.glob("step_*"), key=lambda p: int(p.name.split("_")[1]))
    ckpts = [c for c in ckpts if (c / "config.json").is_file() and (c / "model.safetensors").is_file()]
    return (ckpts[-1], int(ckpts[-1].name.split("_")[1])) if ckpts else (None, 0)


# A resume continues the run in ``out`` with the recipe it was trained with: fields that change what a run
# learns must match the latest checkpoint's record. Not compared: where it reads and writes (a dataset may
# move), --steps (a resume may extend the schedule, as the v1 recipe does), the device, how often it saves
# and the normaliser batches (measured once, at the start).
NOT_RECIPE = ("data", "out", "steps", "device", "checkpoint_every", "stats_batches")
ROI_ONLY = ("min_component", "miss_weight")
RECIPE_FIELDS = {  # the extra key each trainer records its TrainConfig under -> the fields it reads
    "train": tuple(f for f in TrainConfig.__dataclass_fields__ if f not in NOT_RECIPE + ROI_ONLY),
    "train_roi": ("batch", "lr", "lr_final", "seed", "moving_threshold", "margin", "min_component", "miss_weight",
                  "shuffle_buffer"),
    "train_cnn": ("batch", "lr", "lr_final", "seed", "shuffle_buffer"),
}
# the fields `lgbnd train` sets with an option of the same name (--loss-weighting, ...)
RECIPE_OPTIONS = ("batch", "lr", "seed", "noise", "margin", "region", "pushforward", "loss_weighting", "feature_floor")


def recipe_record(cfg: TrainConfig) -> dict:
    """The recipe a checkpoint records: the TrainConfig (``batch`` is the global batch), plus ``world_size``
    when several ranks trained it (absent: one process). Not compared on resume: a run may resume on
    another number of ranks."""
    ranks = distributed.world()[1]
    return {**asdict(cfg), **({"world_size": ranks} if ranks > 1 else {})}


def _shown(value) -> str:
    return "unset" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def resumed(cfg: TrainConfig, key: str) -> tuple[Path | None, int]:
    """The latest checkpoint of ``cfg.out`` and its step (None, 0: a fresh run), refused when it was trained
    with another recipe (:func:`check_resume_recipe`)."""
    resume, start = _latest(Path(cfg.out))
    if resume is not None:
        check_resume_recipe(resume, cfg, key)
    return resume, start


def check_resume_recipe(resume: Path, cfg: TrainConfig, key: str = "train") -> None:
    """A ValueError naming every option whose value differs from the one ``resume`` (the latest checkpoint
    of ``cfg.out``) was trained with; nothing to compare when it records no ``key`` (copied in from
    elsewhere, or from before the record)."""
    recorded = json.loads((resume / "config.json").read_text()).get("extra", {}).get(key)  # GNN or CNN checkpoint
    if not isinstance(recorded, dict):
        return
    have = {**asdict(TrainConfig(data="", out="")), **recorded}  # a field added since reads as its default
    want = asdict(cfg)
    differ = []
    for name in RECIPE_FIELDS[key]:
        if name in ("gnn", "roi"):  # per override: --hidden, --carry-prior, ...
            a, b = have.get(name) or {}, want[name] or {}
            differ += [(f"--{k.replace('_', '-')}" if name == "gnn" else f"roi.{k}", a.get(k), b.get(k))
                       for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif have[name] != want[name]:  # named by its option, or by the field where it has none (lr_final)
            differ.append((f"--{name.replace('_', '-')}" if name in RECIPE_OPTIONS else name, have[name], want[name]))
    if differ:
        details = "; ".join(f"{option} {_shown(a)} there, {_shown(b)} here" for option, a, b in differ)
        raise ValueError(f"--out {cfg.out} holds a run trained with another recipe ({resume.name}): {details}; "
                         f"give its options to resume it, or another --out")


def _log_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _lr(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * (cfg.lr_final / cfg.lr) ** (step / max(cfg.steps, 1))


def adam(params, lr: float) -> torch.optim.Adam:
    """Training's optimiser: Adam in its multi-tensor form, bit for bit the per-tensor loop torch runs on
    a CPU by default (tested), in two thirds of its time (3.1 against 2.1 ms per step for the GNN's 71 tensors)."""
    return torch.optim.Adam(params, lr=lr, foreach=True)


def _optimiser_step(opt, cfg: TrainConfig, step: int, loss: float, desc: str) -> None:
    """One Adam step at the schedule's learning rate; a loss that is not finite stops training, saying so."""
    if not np.isfinite(loss):
        raise FloatingPointError(f"{desc}: the loss became {loss} at step {step}; lower --lr or check the data")
    for group in opt.param_groups:
        group["lr"] = _lr(cfg, step)
    opt.step()


def run_loop(cfg: TrainConfig, start: int, params, loss_fn, save, desc: str, progress: bool) -> Path:
    """The loop every trainer shares: Adam with exponential LR decay, CSV log, periodic checkpoints.

    ``loss_fn()`` returns ``(loss, metrics)`` for one batch (``loss`` None skips the step), or
    ``(loss, metrics, weight)``: how many items ``loss`` averages over, which several ranks need to
    weigh their gradients (:mod:`lgbnd.learn.distributed`); ``save(folder, steps)`` writes a
    checkpoint. Returns the final checkpoint ``out/final``.
    """
    rank, world = distributed.world()
    if world > 1:
        return _run_loop_ranks(cfg, start, list(params), loss_fn, save, desc, progress and rank == 0)
    out = Path(cfg.out)
    keep_freed_memory()  # a model trained from scratch loads no checkpoint, which would set it
    opt = adam(params, _lr(cfg, start))
    t0 = time.time()
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc=desc, disable=not progress)
    for step in bar:
        loss, metrics = loss_fn()[:2]
        if loss is None:
            continue
        opt.zero_grad()
        loss.backward()
        _optimiser_step(opt, cfg, step, loss.item(), desc)
        bar.set_postfix({k: f"{v:.4g}" for k, v in metrics.items()}, refresh=False)
        done = step + 1
        if done % 10 == 0 or done == cfg.steps:
            _log_row(out / "train_log.csv", {"step": done, "loss": loss.item(), **metrics, "lr": _lr(cfg, step),
                                             "elapsed_s": time.time() - t0})
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save(out / f"step_{done}", done)
    return save(out / "final", cfg.steps)


def _run_loop_ranks(cfg: TrainConfig, start: int, params: list, loss_fn, save, desc: str, progress: bool) -> Path:
    """:func:`run_loop` on one of several ranks: every rank takes the same steps on the all-reduced
    gradient (so the weights stay identical); rank 0 alone logs, saves and shows progress."""
    rank, world = distributed.world()
    out = Path(cfg.out)
    keep_freed_memory()
    distributed.broadcast_parameters(params)
    if rank > 0:  # its own noise draws: the same seed on every rank would repeat rank 0's noise on other windows
        torch.manual_seed(cfg.seed + 1_000_003 * rank)
    opt = adam(params, _lr(cfg, start))
    t0 = time.time()
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc=desc, disable=not progress)
    for step in bar:
        loss, metrics, *weight = loss_fn()
        weight = 0.0 if loss is None else float(weight[0] if weight else 1.0)
        opt.zero_grad()
        if loss is not None:
            loss.backward()
        global_loss, total = distributed.reduce_gradients(params, loss, weight)
        done = step + 1
        logged = done % 10 == 0 or done == cfg.steps
        if total == 0:  # no rank had anything to learn from: skipped, as one process skips it
            continue
        _optimiser_step(opt, cfg, step, global_loss, desc)
        bar.set_postfix({k: f"{v:.4g}" for k, v in metrics.items()}, refresh=False)
        if logged:
            metrics = distributed.gathered_metrics(metrics, loss is not None)
            if rank == 0:
                _log_row(out / "train_log.csv", {"step": done, "loss": global_loss, **metrics, "lr": _lr(cfg, step),
                                                 "elapsed_s": time.time() - t0})
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            distributed.check_same_weights(params, f"{desc} step {done}")
            if rank == 0:
                save(out / f"step_{done}", done)
    final = save(out / "final", cfg.steps) if rank == 0 else out / "final"
    distributed.barrier()  # every rank returns once the final checkpoint is there
    return final


def train_dynamics(cfg: TrainConfig, base: str | None = None, progress: bool = True) -> Path:
    """Train (or resume) the GNN; returns the final checkpoint folder ``out/final``."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    if cfg.region not in REGIONS:
        raise ValueError(f"region must be one of {REGIONS}, got {cfg.region!r}")
    if cfg.loss_weighting not in LOSS_WEIGHTINGS:
        raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {cfg.loss_weighting!r}")
    distributed.check_batch(cfg.batch)
    # push-forward needs a second future frame: its step's target
    future = 2 if cfg.pushforward > 0 else 1
    reader = WindowReader(cfg.data, history=GNNConfig(**cfg.gnn).history + 1, future=future, shuffle=True, seed=cfg.seed)
    stream = shuffled_windows(reader, cfg.shuffle_buffer, cfg.seed)
    resume, start = resumed(cfg, "train")
    # fine-tuning: a base whose trained GNN is kept keeps the normalisers its weights were trained
    # with (re-measuring them would shift every input under the trained weights)
    keep_normalizers = resume is not None
    base_gnn = None  # the base's extra when its trained GNN is fine-tuned here
    if resume is not None:
        model = load_checkpoint(resume, cfg.device).train()
    elif base is not None:
        model = load_checkpoint(base, cfg.device).train()
        if cfg.gnn and GNNConfig(**{**model.gnn_config.to_dict(), **cfg.gnn}) != model.gnn_config:
            # a new GNN on the base's proposer (train roi first, then the dynamics on its region)
            fresh = LGBND(GNNConfig(**{**model.gnn_config.to_dict(), **cfg.gnn}), model.roi_config, model.scoop,
                          terrain_density=model.terrain_density, plate_collision=model.plate_collision,
                          trained_motions=model.trained_motions)
            fresh.proposer.load_state_dict(model.proposer.state_dict())
            model = fresh.to(cfg.device).train()
        elif "steps" in (extra := read_config(base)["extra"]):  # the base's GNN was trained: fine-tune it
            keep_normalizers, base_gnn = True, extra
    else:
        model = LGBND(GNNConfig(**cfg.gnn), RoIConfig(**cfg.roi)).to(cfg.device).train()
    model.proposer.eval()
    h = model.history
    if not keep_normalizers:
        batches = [window_batch([next(stream) for _ in range(cfg.batch)], h, cfg.device) for _ in range(cfg.stats_batches)]
        model.normalizers = measure_normalizers(model, batches, cfg)
    if model.terrain_density is None:
        model.terrain_density = dataset_density(cfg.data)
    if model.plate_collision is None:  # the simulator's solid plates, in the push-forward steps and after
        model.plate_collision = dataset_plate_collision(cfg.data)
    model.trained_motions = motion_hull(model.trained_motions, dataset_motions(cfg.data))  # a base's and this data's
    rng = random.Random(cfg.seed + start)

    def loss_fn():
        windows = distributed.share([next(stream) for _ in range(cfg.batch)],
                                    cost=lambda w: window_cost(w, h, cfg.moving_threshold))
        pushed = rng.random() < cfg.pushforward
        if pushed:
            state, poses, nxt = pushforward_batch(model, windows, cfg, cfg.noise)
            g, target = dynamics_targets(model, state, poses, nxt, cfg)
        else:
            state, poses, nxt = window_batch(windows, h, cfg.device)
            g, target = dynamics_targets(model, state, poses, nxt, cfg, noise=cfg.noise)
        if g.active.numel() == 0:  # nothing moves and nothing is proposed: no graph to learn from
            return None, {}
        loss = step_loss(model, g, target, state, cfg.loss_weighting)
        metrics = {"active_per_sample": g.active.shape[0] / len(windows), "pushforward": float(pushed)}
        return loss, metrics, step_loss_weight(g, state, cfg.loss_weighting)

    # the proposer's training record travels with it, and a fine-tuned GNN's base with it (the card reports all)
    proposer_extra = {k: v for src in (base, resume) if src for k, v in read_config(src)["extra"].items()
                      if k in ("train_roi", "steps_roi", "base")}
    if base_gnn is not None:
        proposer_extra["base"] = {"checkpoint": str(base), "steps": base_gnn["steps"], "train": base_gnn["train"],
                                  **({"base": base_gnn["base"]} if "base" in base_gnn else {})}

    def save(folder, steps):
        return save_checkpoint(model, folder, extra={**proposer_extra, "train": recipe_record(cfg), "steps": steps})

    return run_loop(cfg, start, model.gnn.parameters(), loss_fn, save, "train dynamics", progress)


# -- RoI proposer -----------------------------------------------------------------------
def roi_labels(proposer: LearnedRoI, view, moving: torch.Tensor):
    """Per-cell target depth map, its cell class, from moving / static particles (Sec. III-C).

    Cells holding moving particles: just below the lowest moving particle. Cells with only
    static particles: just above the highest static one (so none is selected). Returns
    (target (B,S,S), nonempty (B,S,S) bool, moving cells (B,S,S) bool).
    """
    cfg = proposer.config
    s = cfg.out_cells
    cell = torch.floor((view.local_pos[:, :2] + cfg.crop / 2) / (cfg.crop / s)).long()
    inside = ((cell >= 0) & (cell < s)).all(dim=1)
    flat = (view.sample * s + cell[:, 1].clamp(0, s - 1)) * s + cell[:, 0].clamp(0, s - 1)
    z = view.local_pos[:, 2]
    size = view.num_samples * s * s
    low_moving = torch.full((size,), float("inf"), device=z.device)
    sel = inside & moving
    low_moving = low_moving.scatter_reduce(0, flat[sel], z[sel], reduce="amin")
    high_static = torch.full((size,), float("-inf"), device=z.device)
    sel = inside & ~moving
    high_static = high_static.scatter_reduce(0, flat[sel], z[sel], reduce="amax")
    has_moving, has_static = torch.isfinite(low_moving), torch.isfinite(high_static)
    target = torch.where(has_moving, low_moving - 0.002, high_static + 0.005)
    target = torch.where(has_moving | has_static, target, torch.zeros_like(target))
    shape = (view.num_samples, s, s)
    return target.reshape(shape), (has_moving | has_static).reshape(shape), has_moving.reshape(shape)


EMPTY_HINGE = 0.5  # m: empty cells are pushed to g~ >= 0.5 m above the tip


def roi_loss(
    depth: torch.Tensor, target: torch.Tensor, nonempty: torch.Tensor, moving: torch.Tensor, miss_weight: float
) -> torch.Tensor:
    """L1 on non-empty cells (``miss_weight`` times where g~ lies above moving particles,
    i.e. would drop them: a missed moving particle costs more than an extra static one),
    hinge at ``EMPTY_HINGE`` on empty cells."""
    err = depth - target
    weight = torch.where(moving & (err > 0), miss_weight, 1.0)
    l1 = (err.abs() * weight)[nonempty]
    hinge = torch.relu(EMPTY_HINGE - depth)[~nonempty]
    return torch.cat([l1, hinge]).mean()


def train_roi(cfg: TrainConfig, base: str | None, progress: bool = True) -> Path:
    """Train the learned proposer of ``base`` (a dynamics checkpoint, or a fresh model)."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    distributed.check_batch(cfg.batch)
    resume, start = resumed(cfg, "train_roi")
    if resume is not None:
        model = load_checkpoint(resume, cfg.device)
    elif base is not None:
        model = load_checkpoint(base, cfg.device)
    else:
        model = LGBND(GNNConfig(**cfg.gnn), RoIConfig(**cfg.roi)).to(cfg.device)
    if not isinstance(model.proposer, LearnedRoI):
        raise ValueError(f"train roi needs a learned proposer, the checkpoint has {model.roi_config.kind!r}")
    model.proposer.train()
    model.trained_motions = motion_hull(model.trained_motions, dataset_motions(cfg.data))
    base_extra = read_config(resume or base)["extra"] if (resume or base) else {}
    reader = WindowReader(cfg.data, history=model.history + 1, future=1, shuffle=True, seed=cfg.seed)
    stream = shuffled_windows(reader, cfg.shuffle_buffer, cfg.seed)

    def loss_fn():
        windows = distributed.share([next(stream) for _ in range(cfg.batch)])
        state, poses, nxt = window_batch(windows, model.history, cfg.device)
        moving = filter_components(state, moving_mask(state, nxt, cfg.moving_threshold), cfg.margin, cfg.min_component)
        view = model.view(state, poses)
        target, nonempty, moving_cells = roi_labels(model.proposer, view, moving)
        depth = model.proposer.depth_map(view)
        with torch.no_grad():
            active = model.proposer.lookup(depth, view)
        return roi_loss(depth, target, nonempty, moving_cells, cfg.miss_weight), {
            "recall": float((active & moving).sum() / moving.sum().clamp_min(1)),
            "roi_size": float(active.sum()) / len(windows),
            "moving_per_sample": float(moving.sum()) / len(windows),
        }, float(target.numel())  # the loss averages over every cell of the rank's depth maps

    def save(folder, steps):
        return save_checkpoint(model, folder, extra={**base_extra, "train_roi": recipe_record(cfg), "steps_roi": steps})

    return run_loop(cfg, start, model.proposer.parameters(), loss_fn, save, "train roi", progress)


# -- 2-D CNN baseline -------------------------------------------------------------------
def cnn_batch(windows: list[dict], history: int):
    """Windows of H+2 frames -> crops (B, H+1, S, S), controls (B, 8), target change, mask."""
    crops, ctrls, targets = [], [], []
    for w in windows:
        p = w["positions"].astype(np.float64)
        grid = bed_grid(p[0])
        maps = np.stack([bed_heights(grid, x) for x in p[: history + 2]])
        c, ctrl, corner = step_inputs(maps[: history + 1], w["tool_poses"][: history + 2], grid, history)
        before, after = (_crop(maps[i], corner) for i in (history, history + 1))
        crops.append(c)
        ctrls.append(ctrl)
        targets.append((after - before).astype(np.float32))
    target = torch.from_numpy(np.stack(targets))
    return torch.from_numpy(np.stack(crops)), torch.stack(ctrls), torch.nan_to_num(target), torch.isfinite(target)


def train_cnn(cfg: TrainConfig, progress: bool = True) -> Path:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    distributed.check_batch(cfg.batch)
    resume, start = resumed(cfg, "train_cnn")
    model = load_cnn(resume).train() if resume is not None else HeightmapCNN(CNNConfig()).train()
    h = model.config.history
    stream = shuffled_windows(WindowReader(cfg.data, history=h + 1, future=1, shuffle=True, seed=cfg.seed),
                              cfg.shuffle_buffer, cfg.seed)

    def loss_fn():
        crops, ctrl, target, known = cnn_batch(distributed.share([next(stream) for _ in range(cfg.batch)]), h)
        return (model(crops, ctrl) - target).abs()[known].mean(), {}, float(known.sum())

    def save(folder, steps):
        return save_cnn(model, folder, extra={"train_cnn": recipe_record(cfg), "steps": steps})

    return run_loop(cfg, start, model.parameters(), loss_fn, save, "train cnn", progress)


@torch.no_grad()
def dynamics_loss(model: LGBND, windows: list[dict], cfg: TrainConfig) -> float:
    """Mean normalised MSE of the GNN on ``windows`` (no noise, no push-forward), as in training."""
    losses = []
    for lo in range(0, len(windows), cfg.batch):
        state, poses, nxt = window_batch(windows[lo : lo + cfg.batch], model.history, model.device)
        g, target = dynamics_targets(model, state, poses, nxt, cfg)
        losses.append(step_loss(model, g, target, state, cfg.loss_weighting).item())
    return float(np.mean(losses))
