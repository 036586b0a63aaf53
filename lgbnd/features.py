"""Node and edge features of the particle graph, and their normalisation statistics.

Everything here is relative: velocities, tool impulses, surface normals and
relative positions, all in the tool frame. Only the "+z" ablation adds an absolute
quantity (the particle's world height), to reproduce the paper's Table III.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lgbnd.graph import knn_graph

NODE_FEATURE_MODES = ("normals", "none", "z")


def estimate_normals(pos: torch.Tensor, batch: torch.Tensor, k: int, radius: float) -> torch.Tensor:
    """PCA surface normals of each sample's point set, oriented outwards.

    The normal is the covariance eigenvector of smallest eigenvalue over the point and its
    k nearest neighbours within ``radius``; its sign is chosen to point away from the
    neighbourhood centroid, so normals on the top face of a slab point up and on the
    bottom face down. Points with fewer than 3 neighbours get a zero normal.
    """
    pos = pos.detach()  # a feature of the input geometry; eigh has no stable gradient anyway
    n = pos.shape[0]
    senders, receivers = knn_graph(pos, batch, radius, k)
    count = torch.ones(n, device=pos.device, dtype=pos.dtype).index_add_(
        0, receivers, torch.ones_like(receivers, dtype=pos.dtype)
    )
    centroid = pos.clone().index_add_(0, receivers, pos[senders]) / count[:, None]
    rel_self = pos - centroid
    rel = pos[senders] - centroid[receivers]
    cov = rel_self[:, :, None] * rel_self[:, None, :]
    cov = cov.index_add_(0, receivers, rel[:, :, None] * rel[:, None, :]) / count[:, None, None]
    _, vecs = torch.linalg.eigh(cov.double())
    normal = vecs[:, :, 0].to(pos.dtype)
    sign = torch.where((normal * rel_self).sum(-1) < 0, -1.0, 1.0).to(pos.dtype)
    normal = normal * sign[:, None]
    return torch.where((count >= 4)[:, None], normal, torch.zeros_like(normal))


def node_feature_dim(history: int, mode: str) -> int:
    return 3 * history + 3 + {"normals": 3, "none": 0, "z": 1}[mode]


def edge_feature_dim(history: int) -> int:
    return 3 * (history + 1) + 1


def node_features(
    velocities: torch.Tensor, impulse: torch.Tensor, mode: str, normals: torch.Tensor | None, z: torch.Tensor | None
) -> torch.Tensor:
    """[H past displacements, tool impulse, (normal | world z | nothing)] per node."""
    parts = [velocities.flatten(1), impulse]
    if mode == "normals":
        parts.append(normals)
    elif mode == "z":
        parts.append(z[:, None])
    return torch.cat(parts, dim=1)


def edge_features(pos_history: torch.Tensor, senders: torch.Tensor, receivers: torch.Tensor) -> torch.Tensor:
    """Receiver-minus-sender positions over the history window, plus their current distance."""
    rel = pos_history[receivers] - pos_history[senders]  # (E, H+1, 3)
    return torch.cat([rel.flatten(1), rel[:, -1].norm(dim=-1, keepdim=True)], dim=1)


@dataclass
class Normalizer:
    """Explicit per-feature statistics (stored in the checkpoint config)."""

    mean: torch.Tensor
    std: torch.Tensor

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        return cls(torch.zeros(dim), torch.ones(dim))

    @classmethod
    def from_samples(cls, x: torch.Tensor, min_std: float = 1e-6) -> "Normalizer":
        return cls(x.mean(0), x.std(0).clamp_min(min_std))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean.to(x)) / self.std.to(x)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std.to(x) + self.mean.to(x)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(torch.tensor(d["mean"], dtype=torch.float32), torch.tensor(d["std"], dtype=torch.float32))
