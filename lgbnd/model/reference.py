"""Today's step, frozen: the oracle that the fast path is tested and benchmarked against.

A verbatim copy of the computation as it stood before the CPU fast path (issue 12):
fancy-index gathers and ``torch.cat`` in the GNN, a separate kNN search for the surface
normals, ``torch.linalg.eigh`` for their eigenvectors, and tool-frame rotations as batched
3 x 3 products. It reads the same parameters as
the live model (a ``ParticleGNN`` / ``LGBND``), so both can run on one checkpoint side by
side. Nothing in the library calls it; do not optimise it.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from lgbnd.model.dynamics import LGBND, GraphInputs, PackedState, StepOutput, carried_load_prior
from lgbnd.model.features import edge_features, node_features
from lgbnd.model.gnn import TERRAIN, TOOL, ParticleGNN
from lgbnd.model.graph import knn_graph
from lgbnd.model.roi import CONTROL_DIM, StepView
from lgbnd.model.tool import tool_particles


def _yaw_rotation(yaw: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(yaw.shape + (3, 3))


def to_local(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Today's ``lgbnd.model.frames.to_local`` (batched 3 x 3 products)."""
    rel = (points.double() - origin.double()).unsqueeze(-1)
    return (_yaw_rotation(yaw.double()).transpose(-1, -2) @ rel).squeeze(-1).float()


def vectors_to_local(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    rot = _yaw_rotation(yaw.to(vectors.dtype)).transpose(-1, -2)
    return (rot @ vectors.unsqueeze(-1)).squeeze(-1)


def vectors_to_world(vectors: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    rot = _yaw_rotation(yaw.to(vectors.dtype))
    return (rot @ vectors.unsqueeze(-1)).squeeze(-1)


def reference_view(model: LGBND, state: PackedState, tool_poses: torch.Tensor) -> StepView:
    """Today's ``LGBND.view``."""
    h = model.history
    pose_t, pose_next = tool_poses[:, h], tool_poses[:, h + 1]
    local = to_local(state.pos, pose_t[state.sample, :3], pose_t[state.sample, 3])
    dpos = vectors_to_local((pose_next[:, :3] - pose_t[:, :3]).float(), pose_t[:, 3])
    d = (pose_next[:, 3:] - pose_t[:, 3:]).float()
    control = torch.stack([dpos[:, 0], dpos[:, 1], dpos[:, 2], d[:, 0], pose_t[:, 4].float(), d[:, 1],
                           pose_t[:, 5].float(), d[:, 2]], dim=1)
    assert control.shape[1] == CONTROL_DIM
    return StepView(local, state.sample, state.num_samples, control)


def reference_estimate_normals(pos: torch.Tensor, batch: torch.Tensor, k: int, radius: float) -> torch.Tensor:
    """(N, 3) float32 points, (N,) sample ids -> (N, 3) oriented PCA normals (eigh; zero below 3 neighbours)."""
    pos = pos.detach()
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


def _reference_round(block, nodes, edges, senders, receivers):
    first, h = block.edge_update[0], nodes.shape[1]
    w = first.weight
    x = F.linear(edges, w[:, :h], first.bias)
    x = x + F.linear(nodes, w[:, h : 2 * h])[receivers] + F.linear(nodes, w[:, 2 * h :])[senders]
    for layer in list(block.edge_update)[1:]:
        x = layer(x)
    edges = edges + x
    incoming = torch.zeros_like(nodes).index_add_(0, receivers, edges)
    nodes = nodes + block.node_update(torch.cat([nodes, incoming], dim=1))
    return nodes, edges


def reference_gnn_forward(gnn: ParticleGNN, node_x, node_class, edge_x, senders, receivers) -> torch.Tensor:
    """Today's ``ParticleGNN.forward``: (N, F) nodes, (E, F_e) edges -> (N, 3) normalised displacements."""
    emb = gnn.class_embedding(node_class)
    nodes = gnn.node_encoder(torch.cat([node_x, emb], dim=1))
    edges = gnn.edge_encoder(torch.cat([edge_x, emb[receivers], emb[senders]], dim=1))
    for block in gnn.rounds:
        nodes, edges = _reference_round(block, nodes, edges, senders, receivers)
    return gnn.decoder(nodes)


def reference_prepare(model: LGBND, state: PackedState, tool_poses: torch.Tensor, active_mask=None) -> GraphInputs:
    """Today's ``LGBND.prepare`` (two kNN searches, eigh normals)."""
    cfg = model.gnn_config
    h = cfg.history
    b = state.num_samples
    origin, yaw = tool_poses[:, h, :3], tool_poses[:, h, 3]
    tool_world = tool_particles(model.tool_local, tool_poses)
    tool_loc = to_local(tool_world, origin[:, None, None], yaw[:, None, None])
    view = reference_view(model, state, tool_poses)
    local = view.local_pos
    active = (model.proposer(view) if active_mask is None else active_mask).nonzero().squeeze(1)

    t_sample = state.sample[active]
    t_yaw = yaw[t_sample]
    t_vel = vectors_to_local(state.hist[active], t_yaw[:, None])
    t_now = local[active]
    behind = torch.flip(torch.cumsum(torch.flip(t_vel, [1]), 1), [1])
    t_pos_hist = torch.cat([t_now[:, None] - behind, t_now[:, None]], dim=1)

    m = tool_loc.shape[2]
    k_pos_hist = tool_loc[:, : h + 1].transpose(1, 2).reshape(b * m, h + 1, 3)
    k_vel = k_pos_hist[:, 1:] - k_pos_hist[:, :-1]
    k_impulse = (tool_loc[:, h + 1] - tool_loc[:, h]).reshape(b * m, 3)
    k_sample = torch.arange(b, device=local.device).repeat_interleave(m)

    n = active.shape[0]
    pos_hist = torch.cat([t_pos_hist, k_pos_hist])
    node_batch = torch.cat([t_sample, k_sample])
    node_class = torch.cat(
        [torch.full((n,), TERRAIN, device=local.device), torch.full((b * m,), TOOL, device=local.device)]
    ).long()
    is_tool = node_class == TOOL
    senders, receivers = knn_graph(pos_hist[:, -1], node_batch, cfg.radius, cfg.k, is_tool)

    normals = z = None
    if cfg.node_features == "normals":
        t_normals = reference_estimate_normals(t_now, t_sample, cfg.normal_k, cfg.normal_radius)
        normals = torch.cat([t_normals, torch.zeros(b * m, 3, device=local.device)])
    elif cfg.node_features == "z":
        z = torch.cat([state.pos[active, 2], tool_world[:, h, :, 2].reshape(-1)]).float()
    velocities = torch.cat([t_vel, k_vel])
    impulse = torch.cat([torch.zeros(n, 3, device=local.device), k_impulse])
    features = node_features(velocities, impulse, cfg.node_features, normals, z)
    prior = torch.zeros(n, 3, device=local.device)
    if cfg.carry_prior:  # not part of the fast path: the same rule as LGBND.prepare
        prior = carried_load_prior(state.pos[active], tool_poses[t_sample], t_yaw, h, model.scoop)
        features = torch.cat([features, torch.cat([prior, torch.zeros(b * m, 3, device=local.device)])], dim=1)
    node_x = model.normalizers["node"].normalize(features)
    edge_x = model.normalizers["edge"].normalize(edge_features(pos_hist, senders, receivers))
    return GraphInputs(node_x, node_class, edge_x, senders, receivers, active, t_yaw, prior)


@torch.no_grad()
def reference_step(model: LGBND, state: PackedState, tool_poses: torch.Tensor) -> StepOutput:
    """Today's ``LGBND.step`` on ``model``'s parameters."""
    g = reference_prepare(model, state, tool_poses)
    out = reference_gnn_forward(model.gnn, g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
    disp = g.prior + model.normalizers["target"].denormalize(out[: g.active.shape[0]])
    disp = vectors_to_world(disp.double(), g.yaw.double())
    pos = state.pos.clone()
    pos[g.active] += disp
    hist = torch.cat([state.hist[:, 1:], torch.zeros_like(state.hist[:, :1])], dim=1)
    hist[g.active, -1] = disp.float()
    counts = torch.bincount(state.sample[g.active], minlength=state.num_samples)
    return StepOutput(PackedState(pos, hist, state.sample, state.num_samples), g.active, counts)
