"""The SAPIEN simulator as a planning executor: closed-loop tasks run on real physics.

Implements ``lgbnd.plan.Executor``: ``execute`` carries the scoop (unrecorded transit
above the pile) to the path's first pose, follows the path kinematically at 0.1 s per
pose, lets the material settle for a moment and observes the cube centres as the new
terrain. The scoop holds material when at least ``hold_threshold`` cubes lie inside it
(``lgbnd.model.tool.held_mask``, the planner's rule). With ``record=True`` every executed
path is also kept as a dataset episode (``recorded``, written by ``write_recording``): training
data from exactly the terrains planning creates.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from lgbnd.plan import Observation
from lgbnd.sim.dataset import write_shard
from lgbnd.sim.episode import GENERATOR_DEFAULTS, Bed, SimConfig, describe_bed, record_episode
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import held_mask
from lgbnd_types import TrajectoryParams

SETTLE_FRAMES = 5  # 0.5 s of rest after each motion, before observing


SETTLE_SETTINGS = ("settle_rounds", "settle_max_seconds", "settle_wakes")


def flat_bed_config(settle: int = 1, **overrides) -> SimConfig:
    """A flat bed (zero relief) for the shaping tasks of the paper's Sec. V-D, settled as generator ``settle``
    settles its beds: 1 (the default, and every published closed-loop number) leaves a bed that sinks
    ~1 mm far from a scoop while it works; 2 wakes it and lets it sleep again 6 times first (~0.4 mm;
    35 s more)."""
    settling = {k: v for k, v in GENERATOR_DEFAULTS[settle].items() if k in SETTLE_SETTINGS}
    return replace(SimConfig(), amplitude_range=(0.0, 0.0), **{**settling, **overrides})


class SimExecutor:
    def __init__(self, seed: int, cfg: SimConfig | None = None, hold_threshold: int = 3, history: int = 3,
                 record: bool = False):
        self.cfg = cfg or flat_bed_config()
        self.bed = Bed(seed, self.cfg)
        self.rest = self.bed.settle()
        self.hold_threshold = int(hold_threshold)
        self.history = int(history)
        self.tool_pose: np.ndarray | None = None
        self.holding = False
        self.record = bool(record)
        self.recorded: list[dict] = []  # with record: each executed path as a dataset episode

    def _store(self) -> TerrainStore:
        return TerrainStore(self.bed.positions().astype(np.float64), history=self.history)

    def observe(self) -> Observation:
        return Observation(self._store(), self.holding, self.tool_pose)

    def execute(self, poses: np.ndarray, family: str, params: TrajectoryParams | None = None) -> Observation:
        poses = np.asarray(poses, np.float64)
        self.bed.transit(poses[0], self.bed.positions())
        if self.record:
            # a pds path that never changes pitch is a push (curl 0)
            mode = "dump" if family == "dump" else ("scoop" if np.ptp(poses[:, 4]) > 1e-9 else "push")
            surface = self.bed.surface_z(self.bed.positions(), float(poses[0][0]), float(poses[0][1]))
            self.recorded.append(record_episode(self.bed, self.rest, len(self.recorded), mode, params, poses, surface))
        else:
            self.bed.record(poses, np.arange(len(self.bed.cubes)))
        self.bed.hold(SETTLE_FRAMES)
        self.tool_pose = poses[-1].copy()
        held = held_mask(self.bed.positions().astype(np.float64), self.tool_pose, self.cfg.scoop)
        self.holding = int(held.sum()) >= self.hold_threshold
        return self.observe()

    def snapshot(self) -> tuple:
        """The whole state (every body, by PhysX's ``pack``, and the executor's own), for :meth:`restore`:
        several motions can then be executed from one state. PhysX restores poses exactly but not its
        contact caches, so the same motion from a restored state scatters a little."""
        return (self.bed.scene.physx_system.pack(), self.bed.tool_pose.copy(), self.bed.sim_seconds,
                None if self.tool_pose is None else self.tool_pose.copy(), self.holding)

    def restore(self, snapshot: tuple) -> None:
        self.bed.scene.physx_system.unpack(snapshot[0])
        self.bed.tool_pose, self.bed.sim_seconds = snapshot[1].copy(), snapshot[2]
        self.tool_pose = None if snapshot[3] is None else snapshot[3].copy()
        self.holding = snapshot[4]

    @property
    def half_side(self) -> float:
        return self.cfg.bed_side / 2


def write_recording(executor: SimExecutor, out_dir: str | Path, split: str, source: dict) -> dict | None:
    """Write what ``executor`` recorded as one shard of the dataset folder ``out_dir`` (its bed's seed names
    it); ``source`` (e.g. task, planner, trial) goes into the bed's record. None when nothing was executed."""
    if not executor.recorded:
        return None
    info = describe_bed(executor.bed, executor.rest)
    # the motions are a planner's, not a generator's: the data's motion box is none of the generators'
    info["simulator"] = {**info["simulator"], "generator": None, "bed_generator": executor.cfg.version}
    return write_shard(Path(out_dir), split, {**info, "source": source}, executor.recorded)
