"""Held-out evaluation: one-step and multi-step rollout error, heightmap L1, time per sample,
on short windows and on whole trajectories, for the model and the trivial baselines.

Errors are Euclidean distances between predicted and simulated particle positions, in mm,
reported over all particles ("all": includes jitter of particles that should stay still)
and over the particles that really moved in the simulator over the compared interval
("moving", displacement above 1 mm). Heightmap L1 (mm) compares max-z projections of the
predicted and simulated particles on a 1.25 cm grid over the bed, on cells the simulator
fills (a cell the prediction leaves empty counts at the bed floor, z = 0). The 2-D CNN
baseline is scored on the same grid (1.25 cm cells, world-aligned).

"False motion" is the heightmap L1 over the cells the simulator leaves unchanged (its height
moves by at most 1 mm): what a predictor invents where nothing happens. Whole trajectories
start from an episode's first frame (the bed at rest, zero history) and run every step of
its scoop, push or dump; at the end of a scoop, the load held is the number of particles
``lgbnd.model.tool.held_mask`` puts in the scoop, predicted vs simulated.

Baselines (any object with ``history``, ``device`` and ``step(state, tool_poses)``):
``StaticDynamics`` (nothing moves) and ``RigidCarryDynamics`` (what the scoop holds moves
rigidly with it, nothing else moves). A model is only as good as its margin over them.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tqdm import tqdm

from lgbnd.model.dynamics import LGBND, PackedState, StepOutput
from lgbnd.sim.dataset import WindowReader
from lgbnd.model.heightmap_cnn import HeightmapCNN, apply_change, bed_grid, bed_heights, step_inputs
from lgbnd.model.tool import ScoopGeometry, held_mask, rigid_carry

MOVING = 1e-3  # m
UNCHANGED = 1e-3  # m: a cell whose simulated height changes by at most this is "unchanged"


@dataclass
class EvalResult:
    name: str
    windows: int
    one_step_all_mm: float
    one_step_moving_mm: float
    one_step_moving_median_mm: float
    rollout_all_mm: float
    rollout_moving_mm: float
    rollout_moving_median_mm: float
    heightmap_l1_mm: float
    ms_per_sample_step: float
    mean_roi: float
    false_motion_mm: float = float("nan")
    roi_recall: float = float("nan")  # share of the particles moving > 1 mm in the first step that the RoI held

    def to_dict(self) -> dict:
        return asdict(self)


def load_windows(data_dir, history: int, horizon: int, max_windows: int, stride: int) -> list[dict]:
    reader = WindowReader(data_dir, history=history + 1, future=horizon, stride=stride)
    windows = []
    for w in reader:
        windows.append(w)
        if len(windows) >= max_windows:
            break
    if not windows:
        raise ValueError(f"{data_dir}: no evaluation windows of {history + 1 + horizon} frames")
    return windows


def shift_windows(windows: list[dict], low: float, high: float, seed: int) -> list[dict]:
    """The whole scene of each window shifted in z by a random offset in [low, high] m."""
    rng = np.random.default_rng(seed)
    out = []
    for w in windows:
        dz = rng.uniform(low, high)
        poses = w["tool_poses"].copy()
        poses[:, 2] += dz
        out.append(dict(w, positions=w["positions"].astype(np.float64) + [0, 0, dz], tool_poses=poses, dz=dz))
    return out


def heightmap_l1(pred: np.ndarray, truth: np.ndarray, floor_z: float = 0.0, cells: np.ndarray | None = None) -> float:
    """Mean |difference| over cells the truth fills (and ``cells``, if given); empty predicted cells count at the floor."""
    known = np.isfinite(truth) if cells is None else np.isfinite(truth) & cells
    if not known.any():
        return float("nan")
    return float(np.abs(np.nan_to_num(pred, nan=floor_z)[known] - truth[known]).mean())


def heightmap_scores(pred_end, truth_start, truth_end, floor_z: float = 0.0) -> tuple[float, float]:
    """(heightmap L1, false motion), m, of particle positions (N, 3) on the 1.25 cm grid of the bed."""
    grid = bed_grid(truth_start)
    before, after, pred = bed_heights(grid, truth_start), bed_heights(grid, truth_end), bed_heights(grid, pred_end)
    unchanged = np.abs(np.nan_to_num(after - before, nan=np.inf)) <= UNCHANGED
    return heightmap_l1(pred, after, floor_z), heightmap_l1(pred, after, floor_z, unchanged)


class StaticDynamics:
    """Reference row: a "model" under which nothing moves (the error is the true motion)."""

    def __init__(self, history: int):
        self.history = history
        self.device = torch.device("cpu")

    def step(self, state: PackedState, tool_poses: torch.Tensor) -> StepOutput:
        none = torch.empty(0, dtype=torch.long)
        return StepOutput(state, none, torch.zeros(state.num_samples, dtype=torch.long))


class RigidCarryDynamics:
    """Baseline: particles the scoop holds at t (``lgbnd.model.tool.rigid_carry``) move rigidly with it to t+1."""

    def __init__(self, history: int, scoop: ScoopGeometry | None = None):
        self.history = history
        self.scoop = scoop or ScoopGeometry()
        self.device = torch.device("cpu")

    def step(self, state: PackedState, tool_poses: torch.Tensor) -> StepOutput:
        h = self.history
        pose_now, pose_next = tool_poses[state.sample, h], tool_poses[state.sample, h + 1]
        held, disp = rigid_carry(state.pos, pose_now, pose_next, self.scoop)
        hist = torch.cat([state.hist[:, 1:], disp[:, None].float()], dim=1)
        active = held.nonzero().squeeze(1)
        counts = torch.bincount(state.sample[active], minlength=state.num_samples)
        return StepOutput(PackedState(state.pos + disp, hist, state.sample, state.num_samples), active, counts)


@torch.no_grad()
def evaluate(model: LGBND, windows: list[dict], name: str, batch: int = 8, progress: bool = False) -> EvalResult:
    h = model.history
    horizon = windows[0]["positions"].shape[0] - h - 1
    errs = {"one_all": [], "one_mov": [], "roll_all": [], "roll_mov": []}
    l1, false_motion, step_time, steps, roi = [], [], 0.0, 0, []
    recall = [0, 0]  # truly moving particles in the RoI, truly moving particles (first step)
    for lo in tqdm(range(0, len(windows), batch), desc=name, disable=not progress):
        group = windows[lo : lo + batch]
        p = [w["positions"].astype(np.float64) for w in group]
        n = [len(x[0]) for x in p]
        state = PackedState(
            torch.from_numpy(np.concatenate([x[h] for x in p])).to(model.device),
            torch.from_numpy(np.concatenate([(x[1 : h + 1] - x[:h]).transpose(1, 0, 2) for x in p]).astype(np.float32)).to(model.device),
            torch.repeat_interleave(torch.arange(len(group)), torch.tensor(n)).to(model.device),
            len(group),
        )
        poses = torch.from_numpy(np.stack([w["tool_poses"] for w in group])).to(model.device)
        start = state.pos.cpu().numpy()
        for k in range(horizon):
            t0 = time.perf_counter()
            out = model.step(state, poses[:, k : k + h + 2])
            step_time += time.perf_counter() - t0
            steps += len(group)
            roi.append(float(out.active_per_sample.float().mean()))
            state = out.state
            if k == 0 or k == horizon - 1:
                pred = state.pos.cpu().numpy()
                truth = np.concatenate([x[h + 1 + k] for x in p])
                err = np.linalg.norm(pred - truth, axis=1) * 1000
                moving = np.linalg.norm(truth - start, axis=1) > MOVING
                key = "one" if k == 0 else "roll"
                if k == 0:
                    moved_now = np.linalg.norm(truth - start, axis=1) > MOVING
                    in_roi = np.zeros(len(truth), bool)
                    in_roi[out.active.cpu().numpy()] = True
                    recall[0] += int((moved_now & in_roi).sum())
                    recall[1] += int(moved_now.sum())
                errs[f"{key}_all"].append(err)
                errs[f"{key}_mov"].append(err[moving])
        pred = state.pos.cpu().numpy()
        bounds = np.cumsum([0] + n)
        for b, w in enumerate(group):
            hm, fm = heightmap_scores(pred[bounds[b] : bounds[b + 1]], p[b][h], p[b][-1], w.get("dz", 0.0))
            l1.append(hm * 1000)
            false_motion.append(fm * 1000)
    cat = {k: np.concatenate(v) if v else np.zeros(1) for k, v in errs.items()}
    return EvalResult(
        name=name,
        windows=len(windows),
        one_step_all_mm=float(cat["one_all"].mean()),
        one_step_moving_mm=float(cat["one_mov"].mean()),
        one_step_moving_median_mm=float(np.median(cat["one_mov"])),
        rollout_all_mm=float(cat["roll_all"].mean()),
        rollout_moving_mm=float(cat["roll_mov"].mean()),
        rollout_moving_median_mm=float(np.median(cat["roll_mov"])),
        heightmap_l1_mm=float(np.mean(l1)),
        ms_per_sample_step=1000 * step_time / max(steps, 1),
        mean_roi=float(np.mean(roi)),
        false_motion_mm=float(np.nanmean(false_motion)),
        roi_recall=recall[0] / max(recall[1], 1),
    )


@dataclass
class TrajectoryResult:
    """Whole-trajectory outcomes: every episode rolled out from its first frame to its last."""

    name: str
    episodes: int
    steps: int
    heightmap_l1_mm: float  # mean over episodes, at the end of each
    false_motion_mm: float  # heightmap L1 on the cells the simulator leaves unchanged
    final_moving_mm: float  # mean position error at the end, particles that moved > 1 mm
    scoops: int
    load_sim: float  # mean particles held at the end of a scoop, simulator
    load_pred: float  # ... predicted
    load_right: float  # ... predicted and held in the simulator too (the right ones)
    ms_per_sample_step: float
    mean_roi: float
    by_mode: dict  # mode (+ " revisit" for a cut into the last cut) -> mean heightmap L1 (mm)

    def to_dict(self) -> dict:
        return asdict(self)


def load_episodes(data_dir, max_episodes: int) -> list[dict]:
    """Up to ``max_episodes`` kept episodes: metadata plus ``positions`` (T+1, N, 3), ``tool_poses`` (T+1, 6)."""
    out = []
    for meta, arrays in WindowReader(data_dir).episodes():
        out.append({"id": meta["id"], "mode": meta["mode"], "family": meta["family"],
                    "revisit": bool(meta.get("revisit", False)), **arrays})
        if len(out) >= max_episodes:
            break
    if not out:
        raise ValueError(f"{data_dir}: no episodes")
    return out


@torch.no_grad()
def evaluate_trajectories(model, episodes: list[dict], name: str, scoop: ScoopGeometry | None = None,
                          progress: bool = False) -> TrajectoryResult:
    """Roll every episode out from its first frame (zero history, the tool held still before it)."""
    scoop = scoop or getattr(model, "scoop", None) or ScoopGeometry()
    h = model.history
    l1, fm, final_err, loads, roi, by_mode = [], [], [], [], [], {}
    step_time, steps = 0.0, 0
    for ep in tqdm(episodes, desc=name, disable=not progress):
        p = ep["positions"].astype(np.float64)
        poses = np.concatenate([np.repeat(ep["tool_poses"][:1], h, axis=0), ep["tool_poses"]])
        n = p.shape[1]
        state = PackedState(torch.from_numpy(p[0]).to(model.device), torch.zeros(n, h, 3, device=model.device),
                            torch.zeros(n, dtype=torch.long, device=model.device), 1)
        poses_t = torch.from_numpy(poses)[None].to(model.device)
        for k in range(len(p) - 1):
            t0 = time.perf_counter()
            out = model.step(state, poses_t[:, k : k + h + 2])
            step_time += time.perf_counter() - t0
            steps += 1
            roi.append(float(out.active_per_sample.float().mean()))
            state = out.state
        pred = state.pos.cpu().numpy()
        hm, false = heightmap_scores(pred, p[0], p[-1])
        l1.append(hm * 1000)
        fm.append(false * 1000)
        # a cut into the last cut (``lgbnd simulate --revisit``) is scored apart: it is what a planner digging a hole asks
        by_mode.setdefault(ep["mode"] + (" revisit" if ep.get("revisit") else ""), []).append(hm * 1000)
        moved = np.linalg.norm(p[-1] - p[0], axis=1) > MOVING
        if moved.any():
            final_err.append(np.linalg.norm(pred[moved] - p[-1][moved], axis=1).mean() * 1000)
        if ep["mode"] == "scoop":
            sim_held = held_mask(p[-1], ep["tool_poses"][-1], scoop)
            pred_held = held_mask(pred, ep["tool_poses"][-1], scoop)
            loads.append((sim_held.sum(), pred_held.sum(), (sim_held & pred_held).sum()))
    loads_arr = np.array(loads, dtype=float).reshape(-1, 3)
    return TrajectoryResult(
        name=name,
        episodes=len(episodes),
        steps=steps,
        heightmap_l1_mm=float(np.mean(l1)),
        false_motion_mm=float(np.nanmean(fm)),
        final_moving_mm=float(np.mean(final_err)) if final_err else float("nan"),
        scoops=len(loads),
        load_sim=float(loads_arr[:, 0].mean()) if loads else float("nan"),
        load_pred=float(loads_arr[:, 1].mean()) if loads else float("nan"),
        load_right=float(loads_arr[:, 2].mean()) if loads else float("nan"),
        ms_per_sample_step=1000 * step_time / max(steps, 1),
        mean_roi=float(np.mean(roi)) if roi else 0.0,
        by_mode={k: float(np.mean(v)) for k, v in sorted(by_mode.items())},
    )


def trajectory_table(results: list[TrajectoryResult]) -> str:
    modes = sorted({m for r in results for m in r.by_mode})
    head = ("| predictor | episodes | heightmap L1 (mm) | vs no motion | false motion (mm) | final error, moved (mm) | "
            "scoop load held: pred / sim (right ones) | " + " | ".join(f"L1 {m}" for m in modes) + " | ms / step | RoI |")
    rows = [head, "|" + "---|" * (9 + len(modes))]
    ref = results[0].heightmap_l1_mm if results else float("nan")
    for r in results:
        per_mode = " | ".join(f"{r.by_mode.get(m, float('nan')):.2f}" for m in modes)
        rows.append(
            f"| {r.name} | {r.episodes} | {r.heightmap_l1_mm:.3f} | {r.heightmap_l1_mm / ref:.2f}x | "
            f"{r.false_motion_mm:.3f} | {r.final_moving_mm:.2f} | {r.load_pred:.1f} / {r.load_sim:.1f} "
            f"({r.load_right:.1f}) | {per_mode} | {r.ms_per_sample_step:.1f} | {r.mean_roi:.0f} |"
        )
    return "\n".join(rows)


def markdown_table(results: list[EvalResult], horizon: int) -> str:
    head = (f"| predictor | windows | 1-step all (mm) | 1-step moving mean / median (mm) | {horizon}-step all (mm) | "
            f"{horizon}-step moving mean / median (mm) | heightmap L1 (mm) | vs no motion | false motion (mm) | "
            f"ms / sample-step | RoI | RoI recall |")
    rows = [head, "|" + "---|" * 12]
    ref = results[0].heightmap_l1_mm if results else float("nan")
    for r in results:
        rows.append(
            f"| {r.name} | {r.windows} | {r.one_step_all_mm:.3f} | {r.one_step_moving_mm:.2f} / "
            f"{r.one_step_moving_median_mm:.2f} | {r.rollout_all_mm:.3f} | {r.rollout_moving_mm:.2f} / "
            f"{r.rollout_moving_median_mm:.2f} | {r.heightmap_l1_mm:.3f} | {r.heightmap_l1_mm / ref:.2f}x | "
            f"{r.false_motion_mm:.3f} | {r.ms_per_sample_step:.2f} | {r.mean_roi:.0f} | {r.roi_recall:.2f} |"
        )
    return "\n".join(rows)


@torch.no_grad()
def evaluate_cnn(model: HeightmapCNN, windows: list[dict], name: str = "2-D CNN") -> dict:
    """Autoregressive heightmap rollout of the CNN baseline; heightmap L1 (mm) after the horizon."""
    h = model.config.history
    l1_one, l1_roll = [], []
    for w in windows:
        p = w["positions"].astype(np.float64)
        poses = w["tool_poses"]
        dz = w.get("dz", 0.0)
        grid = bed_grid(p[0])
        maps = [bed_heights(grid, x) for x in p[: h + 1]]
        horizon = len(p) - h - 1
        for k in range(horizon):
            crops, ctrl, corner = step_inputs(np.stack(maps[-(h + 1) :]), poses[k : k + h + 2], grid, h)
            delta = model(torch.from_numpy(crops)[None], ctrl[None])[0].numpy()
            maps.append(apply_change(maps[-1], delta, corner))
            if k == 0:
                l1_one.append(heightmap_l1(maps[-1], bed_heights(grid, p[h + 1]), dz) * 1000)
        l1_roll.append(heightmap_l1(maps[-1], bed_heights(grid, p[-1]), dz) * 1000)
    return {"name": name, "windows": len(windows), "one_step_heightmap_l1_mm": float(np.mean(l1_one)),
            "heightmap_l1_mm": float(np.mean(l1_roll))}
