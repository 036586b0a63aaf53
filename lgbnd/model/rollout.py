"""Rollouts of tool trajectories through a terrain store with the localized model.

``rollout`` predicts many trajectories at once without touching the store: each sample
works on its own copy of the store's particles near its tool path (the proposer's reach
around every tip position; the whole terrain for the full-graph proposer). ``step_store``
and ``execute`` advance the store itself, e.g. to commit an executed plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from lgbnd.model.dynamics import LGBND, PackedState
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry, carry, held_mask
from lgbnd_types import Grid, Heightmap


def pose_window(path: np.ndarray, t: int, history: int) -> np.ndarray:
    """Poses t-H .. t+1 of a path (T+1, 6); poses before the start repeat the first one."""
    idx = np.clip(np.arange(t - history, t + 2), 0, len(path) - 1)
    return path[idx]


def working_set(store: TerrainStore, path: np.ndarray, reach: float | None) -> np.ndarray:
    """Store ids that the proposer can ever select along ``path``."""
    if reach is None:
        return np.arange(len(store))
    margin = reach + 1e-6
    return store.crop(path[:, :2].min(0) - margin, path[:, :2].max(0) + margin)


@dataclass
class RolloutResult:
    ids: list[np.ndarray]  # per sample: store ids of its working set (carried particles last)
    positions: list[np.ndarray]  # per sample: final world positions of those ids
    active_counts: np.ndarray  # (B, T_max) RoI size per step, -1 after a path ended (or was cut)
    done: np.ndarray  # (B,) bool: the path finished before the deadline
    steps: list[list[np.ndarray]] | None = None  # per sample asked to ``record``: positions after every step

    def heightmap(self, store: TerrainStore, b: int, resolution: float, origin, shape,
                  drop: np.ndarray | None = None) -> Heightmap:
        """Heightmap of the store with sample ``b``'s predicted particles in place (those ``drop`` marks, a
        mask over them, left out: e.g. what the scoop holds up in the air)."""
        ny, nx = shape
        lo = np.asarray(origin, np.float64)
        region = store.crop(lo, lo + np.array([nx, ny]) * resolution)
        untouched = np.setdiff1d(region, self.ids[b], assume_unique=True)
        moved = self.positions[b] if drop is None else self.positions[b][~np.asarray(drop, bool)]
        pts = np.concatenate([store.positions[untouched], moved])
        grid = Grid(float(resolution), tuple(float(v) for v in origin), tuple(shape), store.frame_id)
        return grid.heightmap(grid.render(pts, radius=store.render_radius))  # as the planners render


def _pack(positions: list[np.ndarray], history: list[np.ndarray], device) -> PackedState:
    counts = torch.tensor([len(p) for p in positions])
    return PackedState(
        pos=torch.from_numpy(np.concatenate(positions)).to(device),
        hist=torch.from_numpy(np.concatenate(history)).to(device),
        sample=torch.repeat_interleave(torch.arange(len(positions)), counts).to(device),
        num_samples=len(positions),
    )


def _subset(state: PackedState, live: torch.Tensor) -> tuple[PackedState, torch.Tensor]:
    """Rows of the live samples, with sample indices renumbered 0..L-1."""
    rows = live[state.sample].nonzero().squeeze(1)
    renumber = torch.cumsum(live.long(), 0) - 1
    sub = PackedState(state.pos[rows], state.hist[rows], renumber[state.sample[rows]], int(live.sum()))
    return sub, rows


@torch.no_grad()
def rollout(
    model: LGBND,
    store: TerrainStore,
    paths: list[np.ndarray],
    carried: tuple[np.ndarray, np.ndarray] | None = None,
    deadline: float | None = None,
    record: list[bool] | None = None,
) -> RolloutResult:
    """Predict the terrain after each tool path (list of (T_b+1, 6) pose arrays), batched.

    ``carried = (ids, pose)``: store particles held in the scoop at ``pose``; each path
    first carries them rigidly to its start pose (the transit between motions).
    ``deadline`` (a ``time.perf_counter()`` value) is checked before every step; paths
    not finished by then are reported with ``done`` false. ``record[b]`` keeps sample b's
    positions after every step in ``result.steps[b]``.
    """
    if not paths:
        raise ValueError("rollout needs at least one tool path")
    paths = [np.asarray(p, np.float64) for p in paths]
    for i, p in enumerate(paths):
        if p.ndim != 2 or p.shape[1] != 6 or len(p) < 2 or not np.isfinite(p).all():
            raise ValueError(f"paths[{i}] must be a finite (T+1, 6) pose array with T >= 1, got {p.shape}")
    held = np.empty(0, np.int64) if carried is None else np.asarray(carried[0], np.int64)
    id_sets, pos_sets, hist_sets = [], [], []
    for p in paths:
        ids = np.setdiff1d(working_set(store, p, model.proposer.reach), held, assume_unique=True)
        pos_sets.append(np.concatenate([store.positions[ids], carry(store.positions[held], carried[1], p[0])])
                        if held.size else store.positions[ids])
        hist_sets.append(np.concatenate([store.history(ids), np.zeros((held.size, model.history, 3), np.float32)]))
        id_sets.append(np.concatenate([ids, held]))
    device = model.device
    state = _pack(pos_sets, hist_sets, device)
    steps = np.array([len(p) - 1 for p in paths])
    counts = np.full((len(paths), steps.max()), -1, np.int64)
    bounds = np.cumsum([0] + [len(ids) for ids in id_sets])
    snapshots: list[list[np.ndarray]] = [[] for _ in paths]
    reached = 0
    for t in range(int(steps.max())):
        if deadline is not None and time.perf_counter() >= deadline:
            break
        live_np = steps > t
        window = torch.from_numpy(np.stack([pose_window(paths[b], t, model.history) for b in np.flatnonzero(live_np)]))
        window = window.to(device)
        if live_np.all():
            out = model.step(state, window)
            state = out.state
        else:
            sub, rows = _subset(state, torch.from_numpy(live_np).to(device))
            out = model.step(sub, window)
            state.pos[rows] = out.state.pos
            state.hist[rows] = out.state.hist
        counts[live_np, t] = out.active_per_sample.cpu().numpy()
        reached = t + 1
        if record is not None and any(record[b] for b in np.flatnonzero(live_np)):
            now = state.pos.cpu().numpy()
            for b in np.flatnonzero(live_np):
                if record[b]:
                    snapshots[b].append(now[bounds[b] : bounds[b + 1]].copy())
    pos = state.pos.cpu().numpy()
    return RolloutResult(
        id_sets, [pos[a:b] for a, b in zip(bounds[:-1], bounds[1:])], counts, steps <= reached,
        snapshots if record is not None else None,
    )


@torch.no_grad()
def step_store(model: LGBND, store: TerrainStore, window: np.ndarray) -> int:
    """Advance the store by one step for the pose window t-H .. t+1; returns the RoI size."""
    window = np.asarray(window, np.float64)
    ids = working_set(store, window[-2:], model.proposer.reach)
    if ids.size == 0:
        store.apply(ids, np.empty((0, 3)))
        return 0
    state = _pack([store.positions[ids]], [store.history(ids)], model.device)
    out = model.step(state, torch.from_numpy(window[None]).to(model.device))
    moved = out.active.cpu().numpy()
    store.apply(ids[moved], out.state.pos[out.active].cpu().numpy())
    return int(moved.size)


def execute(model: LGBND, store: TerrainStore, path: np.ndarray) -> list[int]:
    """Run a whole tool path on the store in place; returns the RoI size of every step."""
    return [step_store(model, store, pose_window(path, t, model.history)) for t in range(len(path) - 1)]


def held_ids(store: TerrainStore, pose: np.ndarray, scoop: ScoopGeometry) -> np.ndarray:
    """Ids of the particles the scoop holds at ``pose``."""
    reach = scoop.box_half_extent()
    ids = store.crop(np.asarray(pose[:2]) - reach, np.asarray(pose[:2]) + reach)
    return ids[held_mask(store.positions[ids], pose, scoop)]


def transport(store: TerrainStore, from_pose: np.ndarray, to_pose: np.ndarray, scoop: ScoopGeometry) -> np.ndarray:
    """Carry what the scoop holds from the end of one motion to the start of the next."""
    ids = held_ids(store, from_pose, scoop)
    store.apply(ids, carry(store.positions[ids], from_pose, to_pose))
    return ids
