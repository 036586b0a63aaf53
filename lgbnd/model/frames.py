"""The tool frame: origin at the scoop tip, axes of the world rotated by the tool's yaw.

Expressing particles in this frame removes translation and yaw, so the model sees the
same input wherever the robot digs. World coordinates stay float64 (a worksite can be
far from the origin); local coordinates are small and float32 is exact enough.
"""

from __future__ import annotations

import torch


def _rotate_xy(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """(..., 3) vectors turned about z by the angle of cosine ``c`` and sine ``s`` (broadcasting).

    Written out per component: a batched (..., 3, 3) product costs ~10x more here.
    """
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y, v[..., 2]], dim=-1)


def to_local(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """World points (..., 3) -> tool frame; ``origin`` (..., 3) and ``yaw`` (...) broadcast per point."""
    yaw = yaw.double()
    return _rotate_xy(points.double() - origin.double(), torch.cos(yaw), -torch.sin(yaw)).float()


def vectors_to_local(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate free vectors (displacements) into the tool frame; yaw broadcasts over leading dims."""
    yaw = yaw.to(vectors.dtype)
    return _rotate_xy(vectors, torch.cos(yaw), -torch.sin(yaw))


def vectors_to_world(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    yaw = yaw.to(vectors.dtype)
    return _rotate_xy(vectors, torch.cos(yaw), torch.sin(yaw))
