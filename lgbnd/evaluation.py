"""Held-out evaluation: one-step and multi-step rollout error, heightmap L1, time per sample.

Errors are Euclidean distances between predicted and simulated particle positions, in mm,
reported over all particles ("all": includes jitter of particles that should stay still)
and over the particles that really moved in the simulator over the compared interval
("moving", displacement above 1 mm). Heightmap L1 (mm) compares max-z projections of the
predicted and simulated particles on a 1.25 cm grid over the bed, on cells the simulator
fills (a cell the prediction leaves empty counts at the bed floor, z = 0). The 2-D CNN
baseline is scored on the same grid (1.25 cm cells, world-aligned).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tqdm import tqdm

from lgbnd.dynamics import LGBND, PackedState, StepOutput
from lgbnd.sim.dataset import WindowReader
from lgbnd.heightmap_cnn import Grid, HeightmapCNN, apply_change, step_inputs

MOVING = 1e-3  # m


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


def heightmap_l1(pred: np.ndarray, truth: np.ndarray, floor_z: float = 0.0) -> float:
    """Mean |difference| over cells the truth fills; empty predicted cells count at the floor."""
    known = np.isfinite(truth)
    return float(np.abs(np.nan_to_num(pred, nan=floor_z)[known] - truth[known]).mean())


class StaticDynamics:
    """Reference row: a "model" under which nothing moves (the error is the true motion)."""

    def __init__(self, history: int):
        self.history = history
        self.device = torch.device("cpu")

    def step(self, state: PackedState, tool_poses: torch.Tensor) -> StepOutput:
        none = torch.empty(0, dtype=torch.long)
        return StepOutput(state, none, torch.zeros(state.num_samples, dtype=torch.long))


@torch.no_grad()
def evaluate(model: LGBND, windows: list[dict], name: str, batch: int = 8, progress: bool = False) -> EvalResult:
    h = model.history
    horizon = windows[0]["positions"].shape[0] - h - 1
    errs = {"one_all": [], "one_mov": [], "roll_all": [], "roll_mov": []}
    l1, step_time, steps, roi = [], 0.0, 0, []
    for lo in tqdm(range(0, len(windows), batch), desc=name, disable=not progress):
        group = windows[lo : lo + batch]
        p = [w["positions"].astype(np.float64) for w in group]
        n = [len(x[0]) for x in p]
        state = PackedState(
            torch.from_numpy(np.concatenate([x[h] for x in p])).to(model.device),
            torch.from_numpy(np.concatenate([(x[1 : h + 1] - x[:h]).transpose(1, 0, 2) for x in p]).astype(np.float32)).to(model.device),
            torch.repeat_interleave(torch.arange(len(group)), torch.tensor(n)).to(model.device),
            len(group),
        )  # fmt: skip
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
                errs[f"{key}_all"].append(err)
                errs[f"{key}_mov"].append(err[moving])
        pred = state.pos.cpu().numpy()
        bounds = np.cumsum([0] + n)
        for b, w in enumerate(group):
            grid = Grid.around(p[b][0])
            truth_map = grid.project(p[b][-1])
            l1.append(heightmap_l1(grid.project(pred[bounds[b] : bounds[b + 1]]), truth_map, w.get("dz", 0.0)) * 1000)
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
    )


def markdown_table(results: list[EvalResult], horizon: int) -> str:
    head = (f"| model | windows | 1-step all (mm) | 1-step moving mean / median (mm) | {horizon}-step all (mm) | "
            f"{horizon}-step moving mean / median (mm) | heightmap L1 (mm) | ms / sample-step | RoI |")  # fmt: skip
    rows = [head, "|" + "---|" * 9]
    for r in results:
        rows.append(
            f"| {r.name} | {r.windows} | {r.one_step_all_mm:.3f} | {r.one_step_moving_mm:.2f} / "
            f"{r.one_step_moving_median_mm:.2f} | {r.rollout_all_mm:.3f} | {r.rollout_moving_mm:.2f} / "
            f"{r.rollout_moving_median_mm:.2f} | {r.heightmap_l1_mm:.3f} | {r.ms_per_sample_step:.2f} | {r.mean_roi:.0f} |"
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
        grid = Grid.around(p[0])
        maps = [grid.project(x) for x in p[: h + 1]]
        horizon = len(p) - h - 1
        for k in range(horizon):
            crops, ctrl, corner = step_inputs(np.stack(maps[-(h + 1) :]), poses[k : k + h + 2], grid, h)
            delta = model(torch.from_numpy(crops)[None], ctrl[None])[0].numpy()
            maps.append(apply_change(maps[-1], delta, corner))
            if k == 0:
                l1_one.append(heightmap_l1(maps[-1], grid.project(p[h + 1]), dz) * 1000)
        l1_roll.append(heightmap_l1(maps[-1], grid.project(p[-1]), dz) * 1000)
    return {"name": name, "windows": len(windows), "one_step_heightmap_l1_mm": float(np.mean(l1_one)),
            "heightmap_l1_mm": float(np.mean(l1_roll))}  # fmt: skip
