"""The 2-D baseline of paper Sec. V-B: heightmap dynamics with the RoI proposer's U-Net.

The terrain is a world-aligned heightmap (``CELL`` m cells). Each step the model reads a
0.4 m crop centred on the scoop tip (snapped to the grid): the last H+1 heightmaps
relative to the tip height plus an occupancy channel, each pixel concatenated with the
16-D control embedding, and predicts the height change of every crop cell. Cells
outside the crop do not change (the same locality the particle model gets from its RoI).
Trained with L1 on cells known before and after the step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from lgbnd.model.dynamics import control_vector
from lgbnd.model.roi import CONTROL_DIM, UNet
from lgbnd_types import Grid

CELL = 0.0125  # m
CROP = 32  # cells (0.4 m)


@dataclass(frozen=True)
class CNNConfig:
    history: int = 3
    channels: int = 16
    control_embedding: int = 16

    def to_dict(self) -> dict:
        return asdict(self)


class HeightmapCNN(nn.Module):
    def __init__(self, config: CNNConfig | None = None):
        super().__init__()
        self.config = config or CNNConfig()
        c = self.config
        self.control_encoder = nn.Sequential(nn.Linear(CONTROL_DIM, 32), nn.ReLU(), nn.Linear(32, c.control_embedding))
        self.unet = UNet(c.history + 2 + c.control_embedding, c.channels, full_resolution=True)

    def forward(self, crops: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """crops (B, H+1, S, S) heights relative to the tip, NaN = empty -> (B, S, S) change."""
        occupied = torch.isfinite(crops[:, -1:]).float()
        x = torch.nan_to_num(crops, nan=0.0)
        emb = self.control_encoder(control)[:, :, None, None].expand(-1, -1, crops.shape[2], crops.shape[3])
        return self.unet(torch.cat([x, occupied, emb], dim=1))[:, 0]


def bed_grid(positions: np.ndarray, margin: float = 0.25) -> Grid:
    """The CNN's world-aligned grid over a bed: ``CELL`` cells, the corner on a multiple of ``CELL``."""
    return Grid.covering(positions, CELL, margin, snap=True)


def bed_heights(grid: Grid, positions: np.ndarray) -> np.ndarray:
    """Max-z heightmap (ny, nx) of a bed, NaN where empty; float64, as the baseline was trained on."""
    return grid.render(positions, np.float64)


def crop_corner(grid: Grid, tip_xy: np.ndarray) -> tuple[int, int]:
    """(row, col) of the crop's corner cell for a tip position (crop centred on the tip)."""
    c = np.floor((tip_xy - grid.lo) / CELL).astype(int) - CROP // 2
    return int(c[1]), int(c[0])


def _crop(maps: np.ndarray, corner: tuple[int, int]) -> np.ndarray:
    """(..., ny, nx) -> (..., CROP, CROP) with NaN outside the grid."""
    r, c = corner
    out = np.full(maps.shape[:-2] + (CROP, CROP), np.nan)
    ny, nx = maps.shape[-2:]
    r0, c0, r1, c1 = max(r, 0), max(c, 0), min(r + CROP, ny), min(c + CROP, nx)
    if r1 > r0 and c1 > c0:
        out[..., r0 - r : r1 - r, c0 - c : c1 - c] = maps[..., r0:r1, c0:c1]
    return out


def step_inputs(maps: np.ndarray, poses: np.ndarray, grid: Grid, history: int):
    """Heightmaps t-H..t (H+1, ny, nx) and poses t-H..t+1 -> crops relative to the tip, control, corner."""
    tip = poses[history]
    corner = crop_corner(grid, tip[:2])
    crops = _crop(maps, corner) - tip[2]
    ctrl = control_vector(torch.from_numpy(poses[history][None]), torch.from_numpy(poses[history + 1][None]))[0]
    return crops.astype(np.float32), ctrl, corner


def apply_change(current: np.ndarray, delta: np.ndarray, corner: tuple[int, int]) -> np.ndarray:
    """Add a crop's predicted change to the known cells of the full heightmap."""
    out = current.copy()
    r, c = corner
    ny, nx = out.shape
    r0, c0, r1, c1 = max(r, 0), max(c, 0), min(r + CROP, ny), min(c + CROP, nx)
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] += delta[r0 - r : r1 - r, c0 - c : c1 - c]
    return out
