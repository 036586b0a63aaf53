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


MIN_CELLS = 4  # a side of a bumpy bed: fewer cells show no bumps (1 cm on a 4 cm bed made 2x2 cells of 2 cm)


def bumpy_cells(side: float, resolution: float) -> int:
    """Cells a side of a ``side`` m bumpy bed at about ``resolution`` m per cell (the cells are ``side / n``);
    fewer than ``MIN_CELLS`` is a ValueError."""
    if not (np.isfinite(side) and side > 0 and np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"side and resolution must be positive numbers of metres, got {side}, {resolution}")
    n = int(round(side / resolution))
    if n < MIN_CELLS:
        raise ValueError(f"{n} cell(s) a side; a bumpy bed needs at least {MIN_CELLS} (a resolution of at most "
                         f"{side / (MIN_CELLS - 0.5):.3g} m, as cells a side are side / resolution rounded)")
    return n


def bumpy_bed(seed: int, side: float = 0.4, resolution: float = 0.0125, height: float = 0.05,
              amplitude: float = 0.01, roughness: float = 0.5) -> Heightmap:
    """A diamond-square surface (the simulator's bed generator) ``height`` high, +-``amplitude``, on
    ``bumpy_cells`` cells a side."""
    from lgbnd.sim.terrain_gen import TerrainParams, sample_surface

    n = bumpy_cells(side, resolution)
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
