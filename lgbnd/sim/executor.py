"""The SAPIEN simulator as a planning executor: closed-loop tasks run on real physics.

Implements ``lgbnd.plan.Executor``: ``execute`` carries the scoop (unrecorded transit
above the pile) to the path's first pose, follows the path kinematically at 0.1 s per
pose, lets the material settle for a moment and observes the cube centres as the new
terrain. The scoop holds material when at least ``hold_threshold`` cubes lie inside it
(``lgbnd.model.tool.held_mask``, the planner's rule).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lgbnd.plan import Observation
from lgbnd.sim.episode import Bed, SimConfig
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import held_mask

SETTLE_FRAMES = 5  # 0.5 s of rest after each motion, before observing


def flat_bed_config(**overrides) -> SimConfig:
    """A flat bed (zero relief) for the shaping tasks of the paper's Sec. V-D."""
    return replace(SimConfig(), amplitude_range=(0.0, 0.0), **overrides)


class SimExecutor:
    def __init__(self, seed: int, cfg: SimConfig | None = None, hold_threshold: int = 3, history: int = 3):
        self.cfg = cfg or flat_bed_config()
        self.bed = Bed(seed, self.cfg)
        self.bed.settle()
        self.hold_threshold = int(hold_threshold)
        self.history = int(history)
        self.tool_pose: np.ndarray | None = None
        self.holding = False

    def _store(self) -> TerrainStore:
        return TerrainStore(self.bed.positions().astype(np.float64), history=self.history)

    def observe(self) -> Observation:
        return Observation(self._store(), self.holding, self.tool_pose)

    def execute(self, poses: np.ndarray, family: str) -> Observation:
        poses = np.asarray(poses, np.float64)
        self.bed.transit(poses[0], self.bed.positions())
        self.bed.record(poses, np.arange(len(self.bed.cubes)))
        self.bed.hold(SETTLE_FRAMES)
        self.tool_pose = poses[-1].copy()
        held = held_mask(self.bed.positions().astype(np.float64), self.tool_pose, self.cfg.scoop)
        self.holding = int(held.sum()) >= self.hold_threshold
        return self.observe()

    @property
    def half_side(self) -> float:
        return self.cfg.bed_side / 2
