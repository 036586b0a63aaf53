"""The graph network: encode, L rounds of message passing with residuals, decode.

Message passing follows the usual split: an edge update from the edge and both
endpoint latents, a sum aggregation of incoming edges into each receiver
(``index_add_``), and a node update from the node latent and that sum.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from lgbnd.features import NODE_FEATURE_MODES, edge_feature_dim, node_feature_dim

NUM_CLASSES = 2  # 0 = terrain, 1 = tool
TERRAIN, TOOL = 0, 1


@dataclass(frozen=True)
class GNNConfig:
    history: int = 3  # H past steps of velocity / relative position
    hidden: int = 64  # latent width
    rounds: int = 3  # L message-passing rounds
    mlp_layers: int = 2  # hidden layers per MLP
    class_embedding: int = 4
    k: int = 8  # neighbours per receiver
    radius: float = 0.03  # m, neighbour search radius
    normal_k: int = 12
    normal_radius: float = 0.03
    node_features: str = "normals"  # "normals" (L-GBND) | "none" (plain GBND) | "z" (GBND + z)
    # carried-load prior: terrain particles the scoop holds get the rigid-carry displacement as a
    # node feature and the network predicts only the residual on it (lgbnd.tool.rigid_carry)
    carry_prior: bool = False

    def __post_init__(self) -> None:
        if self.node_features not in NODE_FEATURE_MODES:
            raise ValueError(f"node_features must be one of {NODE_FEATURE_MODES}, got {self.node_features!r}")
        for name in ("history", "hidden", "rounds", "mlp_layers", "k", "normal_k", "class_embedding"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"GNN config {name} must be >= 1, got {getattr(self, name)}")
        for name in ("radius", "normal_radius"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"GNN config {name} must be > 0 m, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def node_in(self) -> int:
        return node_feature_dim(self.history, self.node_features) + (3 if self.carry_prior else 0)

    @property
    def edge_in(self) -> int:
        return edge_feature_dim(self.history)


def mlp(d_in: int, hidden: int, d_out: int, layers: int, layer_norm: bool = True) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    if layer_norm:
        mods.append(nn.LayerNorm(d_out))
    return nn.Sequential(*mods)


class InteractionRound(nn.Module):
    def __init__(self, hidden: int, layers: int):
        super().__init__()
        self.edge_update = mlp(3 * hidden, hidden, hidden, layers)
        self.node_update = mlp(2 * hidden, hidden, hidden, layers)

    def forward(self, nodes, edges, senders, receivers):
        # The first edge layer acts on [edge, receiver, sender]; applying its node blocks per
        # node and gathering is the same product at a fraction of the cost (E >> N).
        first, h = self.edge_update[0], nodes.shape[1]
        w = first.weight
        x = F.linear(edges, w[:, :h], first.bias)
        x = x + F.linear(nodes, w[:, h : 2 * h])[receivers] + F.linear(nodes, w[:, 2 * h :])[senders]
        for layer in list(self.edge_update)[1:]:
            x = layer(x)
        edges = edges + x
        incoming = torch.zeros_like(nodes).index_add_(0, receivers, edges)
        nodes = nodes + self.node_update(torch.cat([nodes, incoming], dim=1))
        return nodes, edges


class ParticleGNN(nn.Module):
    """Maps normalised node/edge features to normalised per-node displacements."""

    def __init__(self, config: GNNConfig):
        super().__init__()
        self.config = config
        h, layers = config.hidden, config.mlp_layers
        self.class_embedding = nn.Embedding(NUM_CLASSES, config.class_embedding)
        self.node_encoder = mlp(config.node_in + config.class_embedding, h, h, layers)
        self.edge_encoder = mlp(config.edge_in + 2 * config.class_embedding, h, h, layers)
        self.rounds = nn.ModuleList(InteractionRound(h, layers) for _ in range(config.rounds))
        self.decoder = mlp(h, h, 3, layers, layer_norm=False)

    def forward(self, node_x, node_class, edge_x, senders, receivers):
        emb = self.class_embedding(node_class)
        nodes = self.node_encoder(torch.cat([node_x, emb], dim=1))
        edges = self.edge_encoder(torch.cat([edge_x, emb[receivers], emb[senders]], dim=1))
        for block in self.rounds:
            nodes, edges = block(nodes, edges, senders, receivers)
        return self.decoder(nodes)
