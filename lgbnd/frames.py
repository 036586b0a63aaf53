"""The tool frame: origin at the scoop tip, axes of the world rotated by the tool's yaw.

Expressing particles in this frame removes translation and yaw, so the model sees the
same input wherever the robot digs. World coordinates stay float64 (a worksite can be
far from the origin); local coordinates are small and float32 is exact enough.
"""

from __future__ import annotations

import torch


def yaw_rotation(yaw: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 3, 3) rotations about z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(yaw.shape + (3, 3))


def to_local(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """World points (..., 3) -> tool frame; ``origin`` (..., 3) and ``yaw`` (...) broadcast per point."""
    rel = (points.double() - origin.double()).unsqueeze(-1)
    return (yaw_rotation(yaw.double()).transpose(-1, -2) @ rel).squeeze(-1).float()


def vectors_to_local(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate free vectors (displacements) into the tool frame; yaw broadcasts over leading dims."""
    rot = yaw_rotation(yaw.to(vectors.dtype)).transpose(-1, -2)
    return (rot @ vectors.unsqueeze(-1)).squeeze(-1)


def vectors_to_world(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    rot = yaw_rotation(yaw.to(vectors.dtype))
    return (rot @ vectors.unsqueeze(-1)).squeeze(-1)
