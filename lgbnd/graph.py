"""Sparse k-nearest-neighbour graphs within a radius, for many samples packed together.

Nodes of all samples are concatenated; ``batch[i]`` says which sample node ``i`` belongs
to, and edges never cross samples. An edge (sender j -> receiver i) exists when j is one
of the k nearest allowed neighbours of i within ``radius``. Tool-tool pairs are not
allowed (the tool is rigid; its particles need no messages from each other).

Two builders give the same graph: a vectorised voxel-hash search in torch (CPU or CUDA,
for the small per-sample sets of a batched step) and scipy's KD-tree (large clouds on CPU).
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from scipy.spatial import cKDTree

KDTREE_MIN_NODES = 200_000  # "auto" switches to the KD-tree on CPU above this many nodes
_CANDIDATES_PER_CHUNK = 4_000_000  # candidate pairs expanded at once (bounds memory)

_OFFSETS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.long)


def knn_graph(
    pos: torch.Tensor,
    batch: torch.Tensor,
    radius: float,
    k: int,
    is_tool: torch.Tensor | None = None,
    method: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """(senders, receivers) of the packed graph, sorted by receiver then distance."""
    if method == "auto":
        method = "kdtree" if (pos.device.type == "cpu" and pos.shape[0] > KDTREE_MIN_NODES) else "torch"
    if is_tool is None:
        is_tool = torch.zeros(pos.shape[0], dtype=torch.bool, device=pos.device)
    if method == "torch":
        return _knn_voxel_hash(pos, batch, radius, k, is_tool)
    if method == "kdtree":
        return _knn_kdtree(pos, batch, radius, k, is_tool)
    raise ValueError(f"unknown graph method {method!r}; expected 'auto', 'torch' or 'kdtree'")


def _knn_voxel_hash(pos, batch, radius, k, is_tool):
    device = pos.device
    n = pos.shape[0]
    empty = torch.empty(0, dtype=torch.long, device=device)
    if n == 0:
        return empty, empty
    cell = torch.floor(pos.double() / radius).long()
    cell = cell - cell.min(dim=0).values + 1  # >= 1 so that offset -1 stays non-negative
    dims = cell.max(dim=0).values + 2
    batch = batch.long()

    def key_of(c: torch.Tensor) -> torch.Tensor:
        return ((batch * dims[0] + c[:, 0]) * dims[1] + c[:, 1]) * dims[2] + c[:, 2]

    keys = key_of(cell)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    r2 = radius * radius
    # every (node, neighbouring cell) query at once: start and length of that cell's run
    offsets = _OFFSETS.to(device)
    query_keys = torch.stack([key_of(cell + o) for o in offsets], dim=1).reshape(-1)  # (N*27,)
    query_node = torch.arange(n, device=device).repeat_interleave(len(offsets))
    start = torch.searchsorted(sorted_keys, query_keys, right=False)
    count = torch.searchsorted(sorted_keys, query_keys, right=True) - start
    hit = count > 0
    query_node, start, count = query_node[hit], start[hit], count[hit]
    # expand the runs into candidate pairs in chunks that bound the memory
    cum = torch.cumsum(count, 0)
    recv_parts, send_parts, dist_parts = [], [], []
    lo = 0
    while lo < count.shape[0]:
        budget = (cum[lo] - count[lo]) + _CANDIDATES_PER_CHUNK
        hi = max(int(torch.searchsorted(cum, budget, right=True)), lo + 1)
        c = count[lo:hi]
        total = int(c.sum())
        recv = torch.repeat_interleave(query_node[lo:hi], c)
        first = torch.repeat_interleave(torch.cumsum(c, 0) - c, c)
        send = order[torch.repeat_interleave(start[lo:hi], c) + torch.arange(total, device=device) - first]
        d2 = ((pos[recv] - pos[send]) ** 2).sum(-1)
        keep = (d2 <= r2) & (recv != send) & ~(is_tool[recv] & is_tool[send])
        recv_parts.append(recv[keep])
        send_parts.append(send[keep])
        dist_parts.append(d2[keep])
        lo = hi
    if not recv_parts:
        return empty, empty
    recv, send, d2 = torch.cat(recv_parts), torch.cat(send_parts), torch.cat(dist_parts)
    # sort by (receiver, distance, sender) and keep the first k of each receiver
    order = torch.argsort(send, stable=True)
    order = order[torch.argsort(d2[order], stable=True)]
    order = order[torch.argsort(recv[order], stable=True)]
    recv, send = recv[order], send[order]
    group_start = torch.searchsorted(recv, recv, right=False)
    rank = torch.arange(recv.shape[0], device=device) - group_start
    keep = rank < k
    return send[keep], recv[keep]


def _knn_kdtree(pos, batch, radius, k, is_tool):
    pos_np = pos.detach().cpu().double().numpy()
    batch_np = batch.detach().cpu().numpy()
    tool_np = is_tool.detach().cpu().numpy()
    senders, receivers = [], []
    by_sample = np.argsort(batch_np, kind="stable")
    bounds = np.flatnonzero(np.diff(batch_np[by_sample])) + 1
    for ids in np.split(by_sample, bounds):
        if ids.size == 0:
            continue
        p, tool = pos_np[ids], tool_np[ids]
        terrain_ids = ids[~tool]
        for receivers_local, candidates in ((np.flatnonzero(~tool), ids), (np.flatnonzero(tool), terrain_ids)):
            if receivers_local.size == 0 or candidates.size == 0:
                continue
            tree = cKDTree(pos_np[candidates])
            kk = min(k + 1, candidates.size)
            dist, nbr = tree.query(p[receivers_local], k=kk, distance_upper_bound=radius * (1 + 1e-12))
            dist, nbr = dist.reshape(len(receivers_local), kk), nbr.reshape(len(receivers_local), kk)
            recv_global = ids[receivers_local][:, None].repeat(kk, 1)
            valid = nbr < candidates.size
            send_global = np.where(valid, candidates[np.minimum(nbr, candidates.size - 1)], -1)
            valid &= send_global != recv_global
            # exact tie-break as the torch path: distance, then sender index
            d2 = np.where(valid, ((pos_np[recv_global] - pos_np[np.maximum(send_global, 0)]) ** 2).sum(-1), np.inf)
            order = np.lexsort((np.where(valid, send_global, np.iinfo(np.int64).max), d2), axis=1)
            send_sorted = np.take_along_axis(send_global, order, 1)[:, :k]
            valid_sorted = np.take_along_axis(valid, order, 1)[:, :k]
            receivers.append(recv_global[:, :k][valid_sorted])
            senders.append(send_sorted[valid_sorted])
    if not senders:
        empty = torch.empty(0, dtype=torch.long, device=pos.device)
        return empty, empty
    s = torch.from_numpy(np.concatenate(senders))
    r = torch.from_numpy(np.concatenate(receivers))
    order = np.lexsort((np.arange(len(r)), r.numpy()))  # group by receiver, keep distance order
    return s[order].to(pos.device), r[order].to(pos.device)
