"""Region-of-interest proposers: which terrain particles may move in this step.

All proposers see the step in the tool frame (origin at the scoop tip, yaw removed)
and return a boolean mask over terrain particles. Tool particles are always active.

* ``LearnedRoI`` (paper Sec. III-C): a U-Net reads a 0.4 m x 0.4 m tool-centred crop
  rendered as a 32 x 32 heightmap (1.25 cm cells; height relative to the tip plus an
  occupancy channel), each pixel concatenated with a 16-D embedding of the control,
  and outputs a 16 x 16 depth map g~ (2.5 cm cells). A particle is active iff it lies
  in the crop and z >= g~(x, y). The output is a residual on a fixed bowl prior, so an
  untrained proposer selects a shallow bowl under the scoop instead of noise.
* ``GeoRoI``: a vertical cylinder of the given diameter around the tip (Geo-X).
* ``FullRoI``: every particle (plain GBND).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

CONTROL_DIM = 8  # [tip dx, dy, dz, dyaw, pitch, dpitch, roll, droll] in the tool frame


@dataclass(frozen=True)
class RoIConfig:
    kind: str = "learned"  # "learned" | "geo" | "full"
    diameter: float = 0.12  # m, for "geo"
    crop: float = 0.4  # m, side of the learned proposer's square crop
    in_cells: int = 32
    out_cells: int = 16
    control_embedding: int = 16
    channels: int = 16
    prior_center_x: float = -0.04  # m, bowl centre behind the tip (middle of the scoop)
    prior_depth: float = 0.03  # m below the tip at the bowl centre
    prior_curvature: float = 10.0  # 1/m, bowl rises as curvature * r^2

    def __post_init__(self) -> None:
        if self.kind not in ("learned", "geo", "full"):
            raise ValueError(f"RoI kind must be 'learned', 'geo' or 'full', got {self.kind!r}")
        if self.in_cells != 2 * self.out_cells or self.out_cells % 4:
            raise ValueError("RoI in_cells must be 2 x out_cells and out_cells divisible by 4")
        if not (self.diameter > 0 and self.crop > 0):
            raise ValueError("RoI diameter and crop must be positive")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_spec(cls, spec: str) -> "RoIConfig":
        """The command line's proposer names: "learned", "full", "geo:DIAMETER_CM" (default 12 cm)."""
        kind, _, diameter = spec.strip().partition(":")
        return cls(kind=kind, diameter=float(diameter) / 100 if diameter else 0.12)

    @property
    def name(self) -> str:
        return {"learned": "L-GBND", "full": "GBND"}.get(self.kind, f"Geo-{self.diameter * 100:g}")


@dataclass
class StepView:
    """What a proposer sees of a packed batch step, in each sample's tool frame at time t."""

    local_pos: torch.Tensor  # (N, 3) float32 terrain particles
    sample: torch.Tensor  # (N,) long
    num_samples: int
    control: torch.Tensor  # (B, CONTROL_DIM) float32


class RoIProposer(nn.Module):
    #: horizontal distance from the tip beyond which nothing is ever active (None: unbounded)
    reach: float | None = None

    def forward(self, view: StepView) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class FullRoI(RoIProposer):
    reach = None

    def forward(self, view: StepView) -> torch.Tensor:
        return torch.ones(view.local_pos.shape[0], dtype=torch.bool, device=view.local_pos.device)


class GeoRoI(RoIProposer):
    def __init__(self, diameter: float):
        super().__init__()
        self.diameter = float(diameter)
        self.reach = self.diameter / 2

    def forward(self, view: StepView) -> torch.Tensor:
        xy = view.local_pos[:, :2]
        return (xy * xy).sum(-1) <= (self.diameter / 2) ** 2


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(), nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU())


class UNet(nn.Module):
    """Three pooling levels with skip connections.

    Input (B, C, 2S, 2S) -> output (B, 1, S, S); with ``full_resolution`` one more
    up-sampling level gives (B, 1, 2S, 2S) (the heightmap CNN baseline).
    """

    def __init__(self, c_in: int, c: int, full_resolution: bool = False):
        super().__init__()
        self.enc0 = _conv_block(c_in, c)  # 2S
        self.enc1 = _conv_block(c, 2 * c)  # S
        self.enc2 = _conv_block(2 * c, 4 * c)  # S/2
        self.bottom = _conv_block(4 * c, 4 * c)  # S/4
        self.up2 = _conv_block(8 * c, 2 * c)  # S/2
        self.up1 = _conv_block(4 * c, c)  # S
        self.up0 = _conv_block(2 * c, c) if full_resolution else None  # 2S
        self.head = nn.Conv2d(c, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s0 = self.enc0(x)
        s1 = self.enc1(F.max_pool2d(s0, 2))
        s2 = self.enc2(F.max_pool2d(s1, 2))
        b = self.bottom(F.max_pool2d(s2, 2))
        u = self.up2(torch.cat([F.interpolate(b, scale_factor=2.0), s2], 1))
        u = self.up1(torch.cat([F.interpolate(u, scale_factor=2.0), s1], 1))
        if self.up0 is not None:
            u = self.up0(torch.cat([F.interpolate(u, scale_factor=2.0), s0], 1))
        return self.head(u)


class LearnedRoI(RoIProposer):
    def __init__(self, config: RoIConfig):
        super().__init__()
        self.config = config
        self.reach = config.crop / 2 * 2**0.5
        self.control_encoder = nn.Sequential(
            nn.Linear(CONTROL_DIM, 32), nn.ReLU(), nn.Linear(32, config.control_embedding)
        )
        self.unet = UNet(2 + config.control_embedding, config.channels)
        s, half = config.out_cells, config.crop / 2
        centers = -half + (torch.arange(s) + 0.5) * (config.crop / s)
        gy, gx = torch.meshgrid(centers, centers, indexing="ij")
        prior = -config.prior_depth + config.prior_curvature * ((gx - config.prior_center_x) ** 2 + gy**2)
        self.register_buffer("prior", prior, persistent=False)

    def render(self, view: StepView) -> torch.Tensor:
        """(B, 2, 2S, 2S): max local height per cell (0 where empty) and occupancy."""
        cfg = self.config
        n = cfg.in_cells
        cell = torch.floor((view.local_pos[:, :2] + cfg.crop / 2) / (cfg.crop / n)).long()
        inside = ((cell >= 0) & (cell < n)).all(dim=1)
        flat = (view.sample * n + cell[:, 1]) * n + cell[:, 0]
        z = view.local_pos[:, 2]
        height = torch.full((view.num_samples * n * n,), float("-inf"), device=z.device)
        height = height.scatter_reduce(0, flat[inside], z[inside], reduce="amax")
        occupied = torch.isfinite(height)
        height = torch.where(occupied, height, torch.zeros_like(height))
        return torch.stack([height, occupied.float()], dim=1).reshape(view.num_samples, n, n, 2).permute(0, 3, 1, 2)

    def depth_map(self, view: StepView) -> torch.Tensor:
        """g~ as (B, S, S) heights in the tool frame (rows along y, columns along x)."""
        hm = self.render(view)
        emb = self.control_encoder(view.control)[:, :, None, None].expand(-1, -1, hm.shape[2], hm.shape[3])
        x = torch.cat([hm, emb], dim=1)
        if not torch.is_grad_enabled():  # oneDNN's convolutions run 1.6x faster on channels-last inputs here
            x = x.contiguous(memory_format=torch.channels_last)
        return self.unet(x)[:, 0] + self.prior

    def lookup(self, depth: torch.Tensor, view: StepView) -> torch.Tensor:
        cfg = self.config
        s = cfg.out_cells
        cell = torch.floor((view.local_pos[:, :2] + cfg.crop / 2) / (cfg.crop / s)).long()
        inside = ((cell >= 0) & (cell < s)).all(dim=1)
        cell = cell.clamp(0, s - 1)
        g = depth[view.sample, cell[:, 1], cell[:, 0]]
        return inside & (view.local_pos[:, 2] >= g)

    def forward(self, view: StepView) -> torch.Tensor:
        return self.lookup(self.depth_map(view), view)


def build_proposer(config: RoIConfig) -> RoIProposer:
    if config.kind == "learned":
        return LearnedRoI(config)
    if config.kind == "geo":
        return GeoRoI(config.diameter)
    return FullRoI()
