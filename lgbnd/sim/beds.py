"""Terrains and targets a user can make without code (``lgbnd terrain``): the default bed,
a bumpy bed from a seed, and hole / moat targets cut into a bed. numpy only."""

from __future__ import annotations

import numpy as np

from lgbnd_types import Heightmap

TASKS = ("hole", "moat")
HOLE_RADIUS = 0.06  # m
MOAT_OUTER = (0.10, 0.07)  # m, half sizes in x, y of the moat's outer edge
MOAT_INNER = (0.05, 0.02)  # m, half sizes of the island it leaves


def default_bed() -> Heightmap:
    """A gently undulating 0.5 m x 0.5 m bed, 5 cm high (``lgbnd predict`` without --terrain)."""
    x = np.linspace(0, np.pi, 20)
    return Heightmap((0.05 + 0.01 * np.sin(2 * x)[None] * np.cos(x)[:, None]).astype(np.float32), 0.025)


def bumpy_bed(seed: int, side: float = 0.4, resolution: float = 0.0125, height: float = 0.05,
              amplitude: float = 0.01, roughness: float = 0.5) -> Heightmap:
    """A diamond-square surface (the simulator's bed generator) ``height`` high, +-``amplitude``."""
    from lgbnd.sim.terrain_gen import TerrainParams, sample_surface

    n = max(2, int(round(side / resolution)))
    z = sample_surface(TerrainParams(seed=seed, roughness=roughness, amplitude=amplitude), side, n)
    return Heightmap((height + np.asarray(z)).astype(np.float32).reshape(n, n), side / n, (0.0, 0.0))


def cut(task: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cells (centres x, y relative to the task's centre) that a hole or a moat digs out."""
    if task == "hole":
        return np.hypot(x, y) <= HOLE_RADIUS
    if task == "moat":
        outer = (np.abs(x) <= MOAT_OUTER[0]) & (np.abs(y) <= MOAT_OUTER[1])
        inner = (np.abs(x) <= MOAT_INNER[0]) & (np.abs(y) <= MOAT_INNER[1])
        return outer & ~inner
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")


def dig_target(bed: Heightmap, task: str, depth: float = 0.03, centre: tuple[float, float] | None = None) -> Heightmap:
    """``bed`` with a hole or moat ``depth`` deep cut in around ``centre`` (default: the bed's middle)."""
    if not (np.isfinite(depth) and depth > 0):
        raise ValueError(f"depth must be a positive number of metres, got {depth}")
    x0, x1, y0, y1 = bed.extent
    cx, cy = centre if centre is not None else ((x0 + x1) / 2, (y0 + y1) / 2)
    xs, ys = bed.cell_centers()
    mask = cut(task, xs[None, :] - cx, ys[:, None] - cy)
    return Heightmap(np.where(mask, bed.data - depth, bed.data).astype(np.float32), bed.resolution, bed.origin, bed.frame_id)
