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

from lgbnd.model.features import NODE_FEATURE_MODES, edge_feature_dim, node_feature_dim
from lgbnd.model.fused import kernels_for, mlp_kernel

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
    # node feature and the network predicts only the residual on it (lgbnd.model.tool.rigid_carry)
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


EDGE_CHUNK = 8192  # edges per slice of an inference round: its (chunk, hidden) temporaries stay in L2
FUSED_WIDTH = 64  # the hidden width lgbnd.model.fused's whole-MLP kernel is written for


def linear(x: torch.Tensor, layer: nn.Linear, relu: bool) -> torch.Tensor:
    """(rows, in) -> (rows, out): ``layer(x)``, then ReLU if ``relu``.

    Not oneDNN's fused linear + ReLU: it builds a new primitive for every new row count (0.9
    against 0.06 ms for 300 rows here), and a rollout's row counts change at every step.
    """
    x = torch.addmm(layer.bias, x, layer.weight.t())
    return torch.relu_(x) if relu else x


def run_mlp(layers: nn.Sequential, x: torch.Tensor, start: int = 0, stop: int | None = None) -> torch.Tensor:
    """``layers[start:stop](x)`` for an ``mlp``: each Linear fused with the ReLU after it.

    With ``start`` = 1, ``x`` is the (rows, hidden) output of the first Linear, computed by the
    caller; it must then be a fresh tensor (its ReLU runs in place).
    """
    mods = list(layers)[:stop]
    i = start
    while i < len(mods):
        layer = mods[i]
        relu = i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)
        if isinstance(layer, nn.Linear):
            x = linear(x, layer, relu)
            i += 2 if relu else 1
            continue
        if isinstance(layer, nn.ReLU):
            x = torch.relu_(x)
        else:
            x = F.layer_norm(x, layer.normalized_shape, layer.weight, layer.bias, layer.eps)
        i += 1
    return x


def mlp_kernels(x: torch.Tensor, hidden: int):
    """``lgbnd.model.fused``'s kernels when its whole-MLP pass may run on ``x`` (float32 CPU inference,
    AVX-512 or AVX2, hidden width FUSED_WIDTH), else None."""
    kernels = kernels_for(x)
    return kernels if kernels is not None and kernels.has_mlp_rows() and hidden == FUSED_WIDTH else None


def fused_mlp(kernels, layers: nn.Sequential, x, w_first, table_a, index_a, table_b=None, index_b=None,
              out=None, residual=None, incoming=None) -> torch.Tensor:
    """``layers`` (an ``mlp`` ending in its layer norm) over the rows of ``x`` in one fused pass
    (``lgbnd.model.fused``'s ``mlp_rows``; ``mlp_rows_bf16`` inside ``bf16_matmuls``).

    The first layer is ``x @ w_first + table_a[index_a] (+ table_b[index_b])``, its bias in
    ``table_a``. Writes ``out`` (a new (rows, h) tensor if None, else in place; ``residual``
    (rows, h) is added, and may be ``out``) and, with ``incoming``, sums the result into
    ``incoming[index_a]``. Returns ``out``.
    """
    hidden = [m for m in list(layers)[2:-1] if isinstance(m, nn.Linear)]
    norm = layers[-1]
    if out is None:
        out = x.new_empty(x.shape[0], norm.normalized_shape[0])
    none = x.new_empty(0)
    mlp_kernel(kernels)(x.contiguous(), w_first, table_a, index_a.contiguous(), none if table_b is None else table_b,
                        index_a.new_empty(0) if index_b is None else index_b,
                        [m.weight.t().contiguous() for m in hidden], [m.bias for m in hidden],
                        norm.weight, norm.bias, norm.eps, out, none if residual is None else residual,
                        none if incoming is None else incoming)
    return out


class InteractionRound(nn.Module):
    def __init__(self, hidden: int, layers: int):
        super().__init__()
        self.edge_update = mlp(3 * hidden, hidden, hidden, layers)
        self.node_update = mlp(2 * hidden, hidden, hidden, layers)

    def edge_messages(self, edges, w_edge, at_receiver, at_sender, senders, receivers) -> torch.Tensor:
        """(e, h) edges of a slice -> (e, h) edge-MLP outputs (the residual is the caller's).

        The first edge layer acts on [edge, receiver, sender]; its node blocks were applied
        per node (``at_receiver`` / ``at_sender``, (N, h)) and are gathered here, the same
        product at a fraction of the cost (E >> N); the layer's bias is in ``at_receiver``.
        ``w_edge`` (h, h) is the edge block, transposed; the product is added in the GEMM.
        """
        x = at_receiver.index_select(0, receivers)
        x += at_sender.index_select(0, senders)
        if torch.is_grad_enabled() or torch.is_autocast_enabled(x.device.type):  # in-place ops are not autocast
            return run_mlp(self.edge_update, torch.addmm(x, edges, w_edge), start=1)
        return run_mlp(self.edge_update, x.addmm_(edges, w_edge), start=1)

    def forward(self, nodes, edges, senders, receivers, outputs: int | None = None):
        """(N, h) nodes, (E, h) edges, (E,) sender / receiver ids -> updated (nodes, edges).

        ``outputs``: only the first ``outputs`` nodes are wanted after this round (the last one),
        so only the edges into them are updated and summed and only they are updated; ``receivers``
        must then be sorted (the graph builders' order), which makes those edges a prefix.
        Under ``torch.no_grad`` the edges are updated in place, ``EDGE_CHUNK`` at a time.
        """
        h = nodes.shape[1]
        if outputs is not None:
            kept = int(torch.searchsorted(receivers, outputs))  # edges into nodes < outputs
            edges, senders, receivers = edges[:kept], senders[:kept], receivers[:kept]
        first = self.edge_update[0]
        w = first.weight
        wanted = nodes if outputs is None else nodes[:outputs]
        # dense copies of the weight's column blocks: a product with a strided slice is ~3x slower here
        at_receiver = F.linear(wanted, w[:, h : 2 * h].contiguous(), first.bias)
        at_sender = F.linear(nodes, w[:, 2 * h :].contiguous())
        incoming = torch.zeros_like(wanted)
        if torch.is_grad_enabled():
            edges = edges + self.edge_messages(edges, w[:, :h].t(), at_receiver, at_sender, senders, receivers)
            incoming.index_add_(0, receivers, edges)
        else:
            w_edge = w[:, :h].t().contiguous()
            whole = mlp_kernels(edges, h)
            if whole is not None:
                # the whole edge MLP, residual and scatter in one pass over the edges (lgbnd.model.fused)
                fused_mlp(whole, self.edge_update, edges, w_edge, at_receiver, receivers, at_sender, senders,
                          out=edges, residual=edges, incoming=incoming)
                return self.update_nodes(wanted, incoming), edges
            kernels = kernels_for(edges)
            norm = self.edge_update[-1]
            for lo in range(0, edges.shape[0], EDGE_CHUNK):
                part, send, recv = edges[lo : lo + EDGE_CHUNK], senders[lo : lo + EDGE_CHUNK], receivers[lo : lo + EDGE_CHUNK]
                if kernels is None:
                    part += self.edge_messages(part, w_edge, at_receiver, at_sender, send, recv)
                    incoming.index_add_(0, recv, part)
                    continue
                # the same round with its memory passes fused (lgbnd.model.fused): first layer, its gathers and
                # ReLU; the middle layers; the layer norm, residual and scatter into the receivers
                x = torch.mm(part, w_edge)
                kernels.gather_add_relu(x, at_receiver, recv, at_sender, send)
                x = run_mlp(self.edge_update, x, start=2, stop=-1)
                kernels.layer_norm_residual_scatter(x, norm.weight, norm.bias, norm.eps, part, recv, incoming)
        return self.update_nodes(wanted, incoming), edges

    def update_nodes(self, nodes, incoming) -> torch.Tensor:
        """(n, h) nodes and their (n, h) summed incoming edges -> (n, h) updated nodes (with the residual)."""
        if torch.is_grad_enabled() or torch.is_autocast_enabled(nodes.device.type):  # in-place ops are not autocast
            return nodes + run_mlp(self.node_update, torch.cat([nodes, incoming], dim=1))
        # the first layer's two column blocks as two products: no (n, 2h) concatenation
        first, h = self.node_update[0], nodes.shape[1]
        at_node = torch.addmm(first.bias, nodes, first.weight[:, :h].t())
        kernels = mlp_kernels(nodes, h)
        if kernels is not None:
            rows = torch.arange(nodes.shape[0], device=nodes.device)
            return fused_mlp(kernels, self.node_update, incoming, first.weight[:, h:].t().contiguous(), at_node, rows,
                             residual=nodes)
        return nodes + run_mlp(self.node_update, at_node.addmm_(incoming, first.weight[:, h:].t()), start=1)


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

    def fused_kernels(self, x: torch.Tensor):
        """``lgbnd.model.fused``'s kernels when every MLP but the decoder runs as one fused pass on inputs
        like ``x`` (float32 CPU inference, AVX-512 or AVX2, hidden width and input features <= FUSED_WIDTH), else None."""
        cfg = self.config
        return mlp_kernels(x, cfg.hidden) if max(cfg.node_in, cfg.edge_in) <= FUSED_WIDTH else None

    def encode(self, node_x, node_class, edge_x, senders, receivers) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, F) node and (E, F_e) edge features -> (N, h) node and (E, h) edge latents.

        The encoders' inputs end in class embeddings; their share of the first layer is one
        row per class (nodes) or per (receiver class, sender class) pair (edges), looked up
        instead of concatenated.
        """
        emb = self.class_embedding.weight  # (C, c)
        c, f_node, f_edge = emb.shape[1], node_x.shape[1], edge_x.shape[1]
        first = self.node_encoder[0]
        per_class = F.linear(emb, first.weight[:, f_node:], first.bias)  # (C, h)
        kernels = self.fused_kernels(node_x)
        if kernels is not None:
            nodes = fused_mlp(kernels, self.node_encoder, node_x, first.weight[:, :f_node].t().contiguous(), per_class, node_class)
        else:
            x = torch.addmm(per_class.index_select(0, node_class), node_x, first.weight[:, :f_node].t())
            nodes = run_mlp(self.node_encoder, x, start=1)

        first = self.edge_encoder[0]
        w_receiver, w_sender = first.weight[:, f_edge : f_edge + c], first.weight[:, f_edge + c :]
        per_pair = (F.linear(emb, w_receiver, first.bias)[:, None] + F.linear(emb, w_sender)[None]).flatten(0, 1)
        pair = node_class.index_select(0, receivers) * NUM_CLASSES + node_class.index_select(0, senders)
        w_edge = first.weight[:, :f_edge].t()

        def edge_latents(part: slice) -> torch.Tensor:
            x = torch.addmm(per_pair.index_select(0, pair[part]), edge_x[part], w_edge)
            return run_mlp(self.edge_encoder, x, start=1)

        if kernels is not None:
            return nodes, fused_mlp(kernels, self.edge_encoder, edge_x, w_edge.contiguous(), per_pair, pair)
        e = edge_x.shape[0]
        if torch.is_grad_enabled() or e <= EDGE_CHUNK:
            return nodes, edge_latents(slice(None))
        # inference: EDGE_CHUNK edges at a time, so the MLP's temporaries stay in cache
        return nodes, torch.cat([edge_latents(slice(lo, lo + EDGE_CHUNK)) for lo in range(0, e, EDGE_CHUNK)])

    def forward(self, node_x, node_class, edge_x, senders, receivers, outputs: int | None = None):
        """Normalised displacement of every node over one step (of the first ``outputs`` nodes if given).

        ``node_x`` (N, F) float32 normalised node features (velocities in the tool frame, tool
        impulse, surface normal: ``lgbnd.model.features.node_features``), ``node_class`` (N,) long
        (TERRAIN / TOOL), ``edge_x`` (E, F_e) float32 normalised relative positions over the
        history window, ``senders`` / ``receivers`` (E,) long node ids. Returns (N, 3) float32 in
        the target normaliser's units (``LGBND.predict_displacement`` maps it to metres per
        step in the tool frame). Only the terrain rows are used: with ``outputs`` = the number of
        terrain nodes (which come first; ``receivers`` sorted) the last round and the decoder skip
        what only the tool rows need, (outputs, 3) with the same values.
        """
        nodes, edges = self.encode(node_x, node_class, edge_x, senders, receivers)
        prune = outputs is not None and not bool((receivers[1:] < receivers[:-1]).any())  # else no prefix: all
        last = len(self.rounds) - 1
        for i, block in enumerate(self.rounds):
            nodes, edges = block(nodes, edges, senders, receivers, outputs if prune and i == last else None)
        return run_mlp(self.decoder, nodes[:outputs])
