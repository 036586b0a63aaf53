"""Node and edge features of the particle graph, and their normalisation statistics.

Everything here is relative: velocities, tool impulses, surface normals and
relative positions, all in the tool frame. Only the "+z" ablation adds an absolute
quantity (the particle's world height), to reproduce the paper's Table III.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lgbnd.model.fused import cpu_kernels
from lgbnd.model.graph import knn_graph

NODE_FEATURE_MODES = ("normals", "none", "z")


# Rows whose smallest eigenvalue is this close (relative to the spread of the spectrum) to the
# next one, or whose normal is this close to perpendicular to the point's offset from the centroid,
# are left to ``torch.linalg.eigh``: their eigenvector (or its orientation) is not well defined and
# eigh's choice is what the model was trained with.
_EIGEN_GAP = 1e-4
_ORIENTATION_MARGIN = 1e-5


# the six distinct entries of a symmetric 3 x 3 matrix, (xx, xy, xz, yy, yz, zz), as (row, column)
# pairs, and where each of the nine entries finds its value among them
_UPPER_ROWS, _UPPER_COLS = torch.tensor([0, 0, 0, 1, 1, 2]), torch.tensor([0, 1, 2, 1, 2, 2])
_FULL_FROM_UPPER = torch.tensor([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _outer_upper(v: torch.Tensor) -> torch.Tensor:
    """(n, 3) -> (n, 6): the distinct entries of each row's outer product v v^T (measured: two column
    gathers and one product beat broadcasting to (n, 3, 3) 2.5x)."""
    return v.index_select(1, _UPPER_ROWS.to(v.device)) * v.index_select(1, _UPPER_COLS.to(v.device))


def _norm3(v: torch.Tensor, dim: int) -> torch.Tensor:
    """Euclidean norm over a dimension of size 3, written out (``Tensor.norm`` is slow on such short rows)."""
    x, y, z = v.unbind(dim)
    return torch.sqrt(x * x + y * y + z * z)


def smallest_eigenvectors(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 3, 3) symmetric float64 -> ((n, 3) unit eigenvectors of the smallest eigenvalue, (n,) well-posed)."""
    return _smallest_eigenvectors(cov.reshape(-1, 9)[:, [0, 1, 2, 4, 5, 8]])


def _smallest_eigenvectors(upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 6) distinct entries (xx, xy, xz, yy, yz, zz) of symmetric float64 matrices -> ((n, 3) unit
    eigenvectors of the smallest eigenvalue, (n,) well-posed).

    Closed form: the eigenvalues from the trigonometric solution of the characteristic cubic,
    the eigenvector as the largest cross product of two rows of ``cov - lambda_min I``, then one
    Rayleigh-quotient refinement of lambda_min and the cross product again. ``well_posed`` is
    False where the gap between the two smallest eigenvalues is below ``_EIGEN_GAP`` times the
    largest (collinear, duplicate or isotropic points); there the vector is arbitrary. On CPU one
    compiled loop (``lgbnd.model.fused``) does the same operations row by row.
    """
    kernels = cpu_kernels()
    if kernels is not None and upper.device.type == "cpu" and upper.dtype == torch.float64:
        return tuple(kernels.smallest_eigenvectors(upper.contiguous(), _EIGEN_GAP))
    a00, a01, a02, a11, a12, a22 = upper.t().contiguous()  # (n,) each
    q = (a00 + a11 + a22) / 3
    d00, d11, d22 = a00 - q, a11 - q, a22 - q
    p = torch.sqrt((d00 * d00 + d11 * d11 + d22 * d22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    inv_p = 1 / torch.where(p > 0, p, torch.ones_like(p))
    b00, b11, b22, b01, b02, b12 = d00 * inv_p, d11 * inv_p, d22 * inv_p, a01 * inv_p, a02 * inv_p, a12 * inv_p
    det_b = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = torch.acos((det_b / 2).clamp(-1, 1)) / 3
    largest = q + 2 * p * torch.cos(phi)
    smallest = q + 2 * p * torch.cos(phi + 2 * torch.pi / 3)
    middle = 3 * q - largest - smallest
    well_posed = middle - smallest > _EIGEN_GAP * largest

    def null_vector(lam: torch.Tensor) -> torch.Tensor:
        """(n,) eigenvalue -> (n, 3) unit vector spanning the null space of cov - lam I (rank 2)."""
        r00, r11, r22 = a00 - lam, a11 - lam, a22 - lam  # rows (r00 a01 a02), (a01 r11 a12), (a02 a12 r22)
        best = torch.stack([a01 * a12 - a02 * r11, a02 * a01 - r00 * a12, r00 * r11 - a01 * a01])  # row 0 x row 1
        for c in (
            torch.stack([a01 * r22 - a02 * a12, a02 * a02 - r00 * r22, r00 * a12 - a01 * a02]),  # row 0 x row 2
            torch.stack([r11 * r22 - a12 * a12, a12 * a02 - a01 * r22, a01 * a12 - r11 * a02]),  # row 1 x row 2
        ):
            best = torch.where((c * c).sum(0) > (best * best).sum(0), c, best)
        return best / _norm3(best, 0).clamp_min(torch.finfo(upper.dtype).tiny)

    v0, v1, v2 = null_vector(smallest)
    rayleigh = a00 * v0 * v0 + a11 * v1 * v1 + a22 * v2 * v2 + 2 * (a01 * v0 * v1 + a02 * v0 * v2 + a12 * v1 * v2)
    return null_vector(rayleigh).t(), well_posed


def neighbourhood_moments(pos: torch.Tensor, senders: torch.Tensor, receivers: torch.Tensor):
    """(N, 3) points and their neighbour graph -> ((N,) 1 + neighbour count, (N, 3) offset of each point from
    its neighbourhood's centroid (itself included), (N, 6) that neighbourhood's covariance as
    (xx, xy, xz, yy, yz, zz)). One compiled pass on CPU float32 (``lgbnd.model.fused``, the same values)."""
    kernels = cpu_kernels()
    if kernels is not None and pos.device.type == "cpu" and pos.dtype == torch.float32:
        return tuple(kernels.neighbourhood_moments(pos.contiguous(), senders.contiguous(), receivers.contiguous()))
    count = torch.ones(pos.shape[0], device=pos.device, dtype=pos.dtype).index_add_(
        0, receivers, torch.ones_like(receivers, dtype=pos.dtype)
    )
    centroid = pos.clone().index_add_(0, receivers, pos.index_select(0, senders)) / count[:, None]
    rel_self = pos - centroid
    rel = pos.index_select(0, senders) - centroid.index_select(0, receivers)
    return count, rel_self, _outer_upper(rel_self).index_add_(0, receivers, _outer_upper(rel)) / count[:, None]


def estimate_normals(
    pos: torch.Tensor, batch: torch.Tensor, k: int, radius: float, neighbours: tuple[torch.Tensor, torch.Tensor] | None = None
) -> torch.Tensor:
    """(N, 3) points, (N,) sample ids -> (N, 3) PCA surface normals of each sample's point set, oriented outwards.

    The normal is the covariance eigenvector of smallest eigenvalue over the point and its
    k nearest neighbours within ``radius``; its sign is chosen to point away from the
    neighbourhood centroid, so normals on the top face of a slab point up and on the
    bottom face down. Points with fewer than 3 neighbours get a zero normal.
    ``neighbours``: that kNN graph as (senders, receivers) when the caller has it already
    (``lgbnd.model.graph.knn_graph_and_neighbours``); otherwise it is searched here.
    The eigenvectors are closed-form (``smallest_eigenvectors``); ill-posed rows go to eigh.
    """
    pos = pos.detach()  # a feature of the input geometry; eigh has no stable gradient anyway
    senders, receivers = knn_graph(pos, batch, radius, k) if neighbours is None else neighbours
    count, rel_self, cov = neighbourhood_moments(pos, senders, receivers)
    cov = cov.double()
    normal, exact = _smallest_eigenvectors(cov)
    normal = normal.to(pos.dtype)
    facing = (normal * rel_self).sum(-1)
    exact &= facing.abs() > _ORIENTATION_MARGIN * _norm3(rel_self, 1)
    ill_posed = (~exact & (count >= 4)).nonzero().squeeze(1)
    if ill_posed.numel():
        full = cov[ill_posed].index_select(1, _FULL_FROM_UPPER.to(cov.device)).reshape(-1, 3, 3)
        normal[ill_posed] = torch.linalg.eigh(full)[1][:, :, 0].to(pos.dtype)
        facing[ill_posed] = (normal[ill_posed] * rel_self[ill_posed]).sum(-1)
    normal = normal * torch.where(facing < 0, -1.0, 1.0).to(pos.dtype)[:, None]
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
    """(N, H+1, 3) positions, (E,) ids -> (E, 3(H+1)+1): receiver-minus-sender positions over the
    history window, plus their current distance."""
    rel = pos_history.index_select(0, receivers) - pos_history.index_select(0, senders)  # (E, H+1, 3)
    return torch.cat([rel.flatten(1), _norm3(rel[:, -1], 1)[:, None]], dim=1)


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
