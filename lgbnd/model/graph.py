"""Sparse k-nearest-neighbour graphs within a radius, for many samples packed together.

Nodes of all samples are concatenated; ``batch[i]`` says which sample node ``i`` belongs
to, and edges never cross samples. An edge (sender j -> receiver i) exists when j is one
of the k nearest allowed neighbours of i within ``radius``. Tool-tool pairs are not
allowed (the tool is rigid; its particles need no messages from each other).

Three builders give the same graph (up to ties in distance): scipy's KD-tree over all
samples at once (each shifted far from the others; fastest on CPU, measured 11 ms vs
54 ms dense and 135 ms voxel hash for 16 samples of 400 nodes), per-sample distance
matrices stacked in chunks (for GPUs, samples up to ``DENSE_MAX_SAMPLE`` nodes), and a
vectorised voxel-hash search in torch (GPUs, larger samples). The step's own pair of graphs
(``knn_graph_and_neighbours``) comes on CPU from one C++ grid search (``lgbnd.model.fused``), twice as
fast as the KD-trees and edge for edge their graphs; the KD-trees are its fallback.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from scipy.spatial import cKDTree

from lgbnd.model.fused import cpu_kernels

DENSE_MAX_SAMPLE = 2048  # on GPU, "auto" uses per-sample distance matrices when no sample is larger
_DENSE_CHUNK = 8_000_000  # distance-matrix entries computed at once (bounds memory)
_CANDIDATES_PER_CHUNK = 4_000_000  # candidate pairs expanded at once (bounds memory)
_GRID_MAX_CELLS = 1 << 22  # the C++ grid search's limit (its cell tables); sparser point sets use KD-trees

_OFFSETS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.long)


def knn_graph(
    pos: torch.Tensor,
    batch: torch.Tensor,
    radius: float,
    k: int,
    is_tool: torch.Tensor | None = None,
    method: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """(senders, receivers) of the packed graph, sorted by receiver then distance (ties: any order)."""
    if is_tool is None:
        is_tool = torch.zeros(pos.shape[0], dtype=torch.bool, device=pos.device)
    if method == "auto":  # measured: the KD-tree is fastest on CPU at every size we use
        if pos.device.type == "cpu":
            method = "kdtree"
        else:
            largest = int(torch.bincount(batch).max()) if batch.numel() else 0
            method = "dense" if largest <= DENSE_MAX_SAMPLE else "torch"
    if method == "dense":
        return _knn_dense(pos, batch, radius, k, is_tool)
    if method == "torch":
        return _knn_voxel_hash(pos, batch, radius, k, is_tool)
    if method == "kdtree":
        return _knn_kdtree(pos, batch, radius, k, is_tool)
    raise ValueError(f"unknown graph method {method!r}; expected 'auto', 'dense', 'torch' or 'kdtree'")


def _knn_dense(pos, batch, radius, k, is_tool):
    """Per-sample distance matrices, samples of similar size stacked into chunks.

    Only the distance computation is stacked (samples padded to the largest of their
    chunk); the returned graph is packed like the others.
    """
    device = pos.device
    by_sample = torch.argsort(batch, stable=True)
    counts = torch.bincount(batch)
    starts = torch.cumsum(counts, 0) - counts
    order = torch.argsort(counts, stable=True)  # chunk samples of similar size together
    counts_np, starts_np = counts[order].tolist(), starts[order].tolist()
    samples = order.tolist()
    senders, receivers = [], []
    i = 0
    while i < len(samples):
        j = i + 1
        while j < len(samples) and (j + 1 - i) * counts_np[j] ** 2 <= _DENSE_CHUNK:
            j += 1
        m = counts_np[j - 1]
        if m == 0:
            i = j
            continue
        c = j - i
        slot = torch.arange(m, device=device)
        rows = torch.tensor(starts_np[i:j], device=device)[:, None] + slot[None]  # (c, m) into by_sample
        valid = slot[None] < torch.tensor(counts_np[i:j], device=device)[:, None]
        ids = by_sample[rows.clamp_max(by_sample.shape[0] - 1)]  # (c, m) node ids (garbage where not valid)
        p = pos[ids]
        p = p - p[:, :1]  # small coordinates: distances stay exact far from the origin
        d2 = torch.cdist(p, p, compute_mode="donot_use_mm_for_euclid_dist").square()
        tool = is_tool[ids] & valid
        bad = ~(valid[:, :, None] & valid[:, None, :]) | (tool[:, :, None] & tool[:, None, :])
        bad |= torch.eye(m, dtype=torch.bool, device=device)[None]
        d2 = d2.masked_fill(bad | (d2 > radius * radius), float("inf"))
        kk = min(k, m)
        dist, nbr = torch.topk(d2, kk, dim=2, largest=False)  # (c, m, kk), ascending
        ok = torch.isfinite(dist)
        recv = ids[:, :, None].expand(-1, -1, kk)
        send = torch.gather(ids, 1, nbr.reshape(c, -1)).reshape(c, m, kk)
        receivers.append(recv[ok])
        senders.append(send[ok])
        i = j
    if not senders:
        empty = torch.empty(0, dtype=torch.long, device=device)
        return empty, empty
    s, r = torch.cat(senders), torch.cat(receivers)
    order = torch.argsort(r, stable=True)  # group by receiver, keep each one's distance order
    return s[order], r[order]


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
    # one sort by (receiver, distance): the bits of a non-negative float32 order like its value
    order = torch.argsort((recv << 32) | d2.float().view(torch.int32).long())
    recv, send = recv[order], send[order]
    rank = torch.arange(recv.shape[0], device=device) - torch.searchsorted(recv, recv, right=False)
    keep = rank < k
    return send[keep], recv[keep]


def _packed_coordinates(pos: torch.Tensor, batch: torch.Tensor, radius: float) -> np.ndarray:
    """(N, 3) float64 positions with each sample shifted along x far (> radius) from the others."""
    pos_np = pos.detach().cpu().double().numpy()
    batch_np = batch.detach().cpu().numpy()
    lo = pos_np.min(axis=0)
    spread = float((pos_np.max(axis=0) - lo).max()) + 4 * radius
    shifted = pos_np - lo
    shifted[:, 0] += batch_np * spread
    return shifted


def _query(points: np.ndarray, receiver_ids: np.ndarray, candidate_ids: np.ndarray, k: int, radius: float, tree=None):
    """Up to k nearest candidates within ``radius`` of each receiver, itself excluded.

    Returns (senders, distances, valid), each (len(receiver_ids), k): node ids, distances
    (ascending per row) and which entries are neighbours; all-empty rows when there are no candidates.
    """
    n = receiver_ids.size
    if n == 0 or candidate_ids.size == 0:
        return np.zeros((n, 0), np.int64), np.zeros((n, 0)), np.zeros((n, 0), bool)
    kk = min(k + 1, candidate_ids.size)
    tree = cKDTree(points[candidate_ids]) if tree is None else tree
    dist, nbr = tree.query(points[receiver_ids], k=kk, distance_upper_bound=radius * (1 + 1e-12))
    dist, nbr = dist.reshape(n, kk), nbr.reshape(n, kk)
    valid = nbr < candidate_ids.size
    send = np.where(valid, candidate_ids[np.minimum(nbr, candidate_ids.size - 1)], -1)
    valid &= send != receiver_ids[:, None]
    valid &= np.cumsum(valid, axis=1) <= k  # the first k valid neighbours, in distance order
    return send, dist, valid


def _edges(receiver_ids: np.ndarray, send: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return send[valid], np.repeat(receiver_ids[:, None], send.shape[1], axis=1)[valid]


def _to_graph(parts: list[tuple[np.ndarray, np.ndarray]], device) -> tuple[torch.Tensor, torch.Tensor]:
    """(senders, receivers) pieces -> one graph sorted by receiver, each receiver's edges in their order."""
    if not parts:
        empty = torch.empty(0, dtype=torch.long, device=device)
        return empty, empty
    s, r = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    if r.size > 1 and not bool((r[1:] >= r[:-1]).all()):  # parts in receiver order need no sort
        order = np.argsort(r, kind="stable")  # group by receiver, keep distance order
        s, r = s[order], r[order]
    return torch.from_numpy(s).to(device), torch.from_numpy(r).to(device)


def _knn_kdtree(pos, batch, radius, k, is_tool):
    """One KD-tree over all samples, each shifted along x far from the others."""
    n = pos.shape[0]
    if n == 0:
        return _to_graph([], pos.device)
    shifted = _packed_coordinates(pos, batch, radius)
    tool_np = is_tool.detach().cpu().numpy()
    parts = []
    # terrain receivers may hear anyone; tool receivers only terrain (no tool-tool edges)
    for receiver_ids, candidate_ids in ((np.flatnonzero(~tool_np), np.arange(n)), (np.flatnonzero(tool_np), np.flatnonzero(~tool_np))):
        send, _, valid = _query(shifted, receiver_ids, candidate_ids, k, radius)
        parts.append(_edges(receiver_ids, send, valid))
    return _to_graph(parts, pos.device)


def knn_graph_and_neighbours(
    pos: torch.Tensor,
    batch: torch.Tensor,
    radius: float,
    k: int,
    is_tool: torch.Tensor,
    neighbour_radius: float,
    neighbour_k: int,
) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """Two graphs of (N, 3) points from one neighbour search: the step's and the terrain's own.

    Returns ``knn_graph(pos, batch, radius, k, is_tool)`` and ``knn_graph`` of the non-tool
    points alone with ``neighbour_radius`` / ``neighbour_k`` (the surface-normal neighbourhoods),
    its ids indexing ``pos``; each (senders, receivers) of (E,) long, the same graphs up to
    ties in distance. On CPU one KD-tree over the terrain answers both terrain queries (its
    ``max(k, neighbour_k)`` nearest hold the step graph's terrain neighbours), merged with a
    small tree over the tool; elsewhere the two graphs are built separately.
    """
    terrain = (~is_tool).nonzero().squeeze(1)
    if pos.device.type != "cpu" or pos.shape[0] == 0:
        graph = knn_graph(pos, batch, radius, k, is_tool)
        s, r = knn_graph(pos[terrain], batch[terrain], neighbour_radius, neighbour_k)
        return graph, (terrain[s], terrain[r])
    shifted = _packed_coordinates(pos, batch, max(radius, neighbour_radius))
    tool_np = is_tool.detach().cpu().numpy()
    terrain_ids, tool_ids = np.flatnonzero(~tool_np), np.flatnonzero(tool_np)
    kernels = cpu_kernels()
    if kernels is not None and not tool_np[: terrain_ids.size].any() and max(k, neighbour_k) <= 16:
        # terrain first, then tool (the step's layout): one grid search in C++ answers all three queries
        found = kernels.knn_step_graphs(torch.from_numpy(shifted), terrain_ids.size, radius, k, neighbour_radius,
                                        neighbour_k, _GRID_MAX_CELLS)
        if found:
            return (found[0], found[1]), (found[2], found[3])
    terrain_tree = cKDTree(shifted[terrain_ids]) if terrain_ids.size else None
    wide = max(radius, neighbour_radius)
    send, dist, valid = _query(shifted, terrain_ids, terrain_ids, max(k, neighbour_k), wide, terrain_tree)

    def first(keep: np.ndarray, count: int) -> np.ndarray:
        return keep & (np.cumsum(keep, axis=1) <= count)

    bound = 1 + 1e-12
    neighbours = _edges(terrain_ids, send, first(valid & (dist < neighbour_radius * bound), neighbour_k))
    # the step graph's terrain receivers: their k nearest of the terrain's and the tool's candidates
    tool_send, tool_dist, tool_valid = _query(shifted, terrain_ids, tool_ids, k, radius)
    in_graph = first(valid & (dist < radius * bound), k)
    send = np.concatenate([send, tool_send], axis=1)
    dist = np.where(np.concatenate([in_graph, tool_valid], axis=1), np.concatenate([dist, tool_dist], axis=1), np.inf)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    send, dist = np.take_along_axis(send, nearest, 1), np.take_along_axis(dist, nearest, 1)
    parts = [_edges(terrain_ids, send, np.isfinite(dist))]
    tool_send, _, tool_valid = _query(shifted, tool_ids, terrain_ids, k, radius, terrain_tree)
    parts.append(_edges(tool_ids, tool_send, tool_valid))
    return _to_graph(parts, pos.device), _to_graph([neighbours], pos.device)
