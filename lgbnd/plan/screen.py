"""A cheap screen of scoop and push paths: the swept-volume estimate (no model call).

The default model costs about a second of one core per rollout, so a 15 s plan on a CPU judges a
few dozen paths. The screen ranks many more, so that the model judges only the most promising:
for a ``pds`` path (T+1 poses) it takes the lowest height the scoop's surface reaches in each
cell of the target grid over the whole path, cuts the terrain now down to it, and scales the cut
so that at most a scoop-full (``width x length x wall_height``) leaves; the rest stays where it
was (what the scoop cannot hold spills back). The estimate knows nothing about flow, spill
around the walls or where a push piles its material up, which is why the model, not the screen,
gives every verdict and predicted terrain (``plan_mppi(screen=...)``).

``bench/bench_screen.py`` measures how the screen ranks next to the default model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lgbnd.model.tool import ScoopGeometry, tool_particles
from lgbnd.plan.scene import Scorer


@dataclass
class SweptVolumeScreen:
    """Predicted heightmaps of ``pds`` paths by the swept-volume estimate, on ``scorer``'s grid.

    ``now`` is the terrain's heightmap on that grid as the scorer sees it (``Scorer.now``; NaN: no
    material). Construct with :meth:`of`."""

    scorer: Scorer
    now: np.ndarray  # (ny, nx)
    scoop: ScoopGeometry
    points: np.ndarray  # (M, 3) the scoop's surface in the tool frame, sampled at half a cell at most

    @classmethod
    def of(cls, scorer: Scorer, now: np.ndarray, scoop: ScoopGeometry) -> "SweptVolumeScreen":
        # the scoop's own particles are 1.25 cm apart: on 1 cm cells that would leave cells uncut under it
        step = min(scoop.spacing, 0.5 * scorer.grid.resolution)
        dense = ScoopGeometry(scoop.width, scoop.length, scoop.wall_height, step)
        return cls(scorer, np.asarray(now, np.float64), scoop, dense.surface_points())

    @property
    def capacity(self) -> float:
        """m^3: what the scoop holds."""
        return self.scoop.width * self.scoop.length * self.scoop.wall_height

    def predict(self, paths: list[np.ndarray]) -> np.ndarray:
        """(B, ny, nx) estimated heightmaps after each path."""
        grid = self.scorer.grid
        ny, nx = grid.shape
        height = np.where(np.isfinite(self.now), self.now, self.scorer.empty_height)
        cell_area = grid.resolution ** 2
        out = np.empty((len(paths), ny, nx), np.float32)
        for b, path in enumerate(paths):
            pts = tool_particles(self.points, np.asarray(path, np.float64)).reshape(-1, 3)
            ix, iy, inside = grid.cell_index(pts[:, 0], pts[:, 1])
            lowest = np.full(ny * nx, np.inf)
            np.minimum.at(lowest, iy[inside] * nx + ix[inside], pts[inside, 2])
            lowest = lowest.reshape(ny, nx)
            cut = np.clip(height - lowest, 0.0, None)  # inf - inf cannot occur: height is finite
            volume = float(cut.sum()) * cell_area
            if volume > self.capacity:
                cut *= self.capacity / volume
            after = height - cut
            out[b] = np.where(np.isfinite(self.now), after, np.nan)
        return out

    def scores(self, paths: list[np.ndarray]) -> np.ndarray:
        """(B,) the scorer's L1 (m) of each estimate."""
        if not paths:
            return np.empty(0)
        return np.asarray(self.scorer.l1(self.predict(paths)), np.float64)
