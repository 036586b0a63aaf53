"""One localized L-GBND step over a batch of samples packed into one graph (paper Alg. 1).

For every sample: express its particles in the tool frame at time t, ask the RoI
proposer which terrain particles may move, build the k-NN subgraph of those particles
and the tool, predict their displacements with the GNN and write them back. Particles
outside the RoI are not touched at all (bit-identical), except where the scoop's plates,
solid when the checkpoint says so, push them out of the way. Samples with different RoI
sizes are concatenated, never padded.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import torch
from torch import nn

from lgbnd.model.features import Normalizer, edge_features, estimate_normals, node_features
from lgbnd.model.frames import to_local, vectors_to_local, vectors_to_world
from lgbnd.model.fused import bf16_matmuls
from lgbnd.model.gnn import TERRAIN, TOOL, GNNConfig, ParticleGNN
from lgbnd.model.graph import knn_graph, knn_graph_and_neighbours
from lgbnd.model.machine import cpu_multiplies_bf16
from lgbnd.model.roi import CONTROL_DIM, RoIConfig, StepView, build_proposer
from lgbnd.model.terrain import FALLBACK_DENSITY
from lgbnd.model.tool import (PlateCollision, ScoopGeometry, from_tool_frame, push_out_of_plates, rigid_carry, to_tool_frame,
                        tool_particles)
from lgbnd_types import PRECISIONS


log = logging.getLogger(__name__)
_warned_emulated_bf16 = False


def check_precision(precision: str) -> str:
    """``precision`` if it is one of ``PRECISIONS``, else a ValueError naming them."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


def warn_if_bf16_is_emulated() -> None:
    """Once per process, a warning when bf16 runs on a CPU without bfloat16 instructions (slower than fp32)."""
    global _warned_emulated_bf16
    if not _warned_emulated_bf16 and not cpu_multiplies_bf16():
        _warned_emulated_bf16 = True
        log.warning("precision bf16 on a CPU without AMX or AVX-512 BF16: torch emulates bfloat16, which is slower "
                    "than fp32 (10-15x on an AVX2 EPYC, docs/performance.md); use fp32 here")


@dataclass
class PackedState:
    """Terrain particles of B samples, concatenated and grouped by sample."""

    pos: torch.Tensor  # (N, 3) float64 world positions
    hist: torch.Tensor  # (N, H, 3) float32 world per-step displacements, oldest first
    sample: torch.Tensor  # (N,) long, non-decreasing
    num_samples: int


@dataclass
class GraphInputs:
    """Everything the GNN needs for one step, plus where its output goes."""

    node_x: torch.Tensor  # normalised node features (n_terrain + n_tool, F)
    node_class: torch.Tensor
    edge_x: torch.Tensor  # normalised edge features
    senders: torch.Tensor
    receivers: torch.Tensor
    active: torch.Tensor  # (n_terrain,) row indices into the PackedState
    yaw: torch.Tensor  # (n_terrain,) tool yaw of each active particle's sample
    prior: torch.Tensor  # (n_terrain, 3) tool-frame rigid-carry displacement (zeros without carry_prior)


@dataclass
class TerrainNodes:
    """The active terrain particles in the tool frame at t (``LGBND.prepare``, stage 2)."""

    sample: torch.Tensor  # (n,) long
    yaw: torch.Tensor  # (n,) rad, the tool yaw of each particle's sample
    vel: torch.Tensor  # (n, H, 3) m per step, oldest first
    now: torch.Tensor  # (n, 3) m
    pos_hist: torch.Tensor  # (n, H+1, 3) m, positions at t-H .. t


@dataclass
class ToolNodes:
    """The M tool particles of each of B samples in its tool frame at t (``LGBND.prepare``, stage 3)."""

    world: torch.Tensor  # (B, H+2, M, 3) m, world positions at t-H .. t+1
    pos_hist: torch.Tensor  # (B*M, H+1, 3) m, positions at t-H .. t
    vel: torch.Tensor  # (B*M, H, 3) m per step
    impulse: torch.Tensor  # (B*M, 3) m, the motion t -> t+1
    sample: torch.Tensor  # (B*M,) long


@dataclass
class StepOutput:
    state: PackedState
    active: torch.Tensor  # row indices that were in the RoI
    active_per_sample: torch.Tensor  # (B,) long


def control_vector(pose_t: torch.Tensor, pose_next: torch.Tensor) -> torch.Tensor:
    """(B, 6) poses at t and t+1 -> (B, CONTROL_DIM) tool motion in the tool frame at t."""
    dpos = vectors_to_local((pose_next[:, :3] - pose_t[:, :3]).float(), pose_t[:, 3])
    d = (pose_next[:, 3:] - pose_t[:, 3:]).float()
    ctrl = torch.stack(
        [dpos[:, 0], dpos[:, 1], dpos[:, 2], d[:, 0], pose_t[:, 4].float(), d[:, 1], pose_t[:, 5].float(), d[:, 2]],
        dim=1,
    )
    assert ctrl.shape[1] == CONTROL_DIM
    return ctrl


def carried_load_prior(pos: torch.Tensor, tool_poses: torch.Tensor, yaw: torch.Tensor, h: int,
                       scoop: ScoopGeometry) -> torch.Tensor:
    """The carried-load prior: each terrain particle's rigid-carry displacement (zero unless the
    scoop holds it), in its sample's tool frame.

    pos (n, 3) float64 world; tool_poses (n, H+2, 6) float64 of each particle's sample; yaw (n,)
    -> (n, 3) float32 displacement over the step t -> t+1 (t = pose index ``h``).
    """
    _, carried = rigid_carry(pos, tool_poses[:, h], tool_poses[:, h + 1], scoop)
    return vectors_to_local(carried.float(), yaw)


MOVING_STEP = 1e-3  # m per 0.1 s step: a particle that moved more than this is still in motion


class LGBND(nn.Module):
    """RoI proposer + particle GNN + tool geometry + normalisation statistics."""

    def __init__(
        self,
        gnn: GNNConfig | None = None,
        roi: RoIConfig | None = None,
        scoop: ScoopGeometry | None = None,
        normalizers: dict[str, Normalizer] | None = None,
        terrain_density: float | None = None,
        plate_collision: PlateCollision | None = None,
        trained_motions: dict[str, dict[str, tuple[float, float]]] | None = None,
    ):
        super().__init__()
        # per trajectory family, the box of parameters the training episodes span (None: not recorded,
        # an untrained model); the planner's motions="trained" searches inside it
        self.trained_motions = trained_motions
        # particles per m^3 of the training terrain (lgbnd.model.terrain.surface_density); heightmaps
        # are filled at this density so the model sees the particle spacing it was trained on
        self.terrain_density = terrain_density
        self.gnn_config = gnn or GNNConfig()
        self.roi_config = roi or RoIConfig()
        self.scoop = scoop or ScoopGeometry()
        self.gnn = ParticleGNN(self.gnn_config)
        self.proposer = build_proposer(self.roi_config)
        self.normalizers = normalizers or {
            "node": Normalizer.identity(self.gnn_config.node_in),
            "edge": Normalizer.identity(self.gnn_config.edge_in),
            "target": Normalizer(torch.zeros(3), torch.full((3,), 0.005)),  # ~0.5 cm per step
        }
        self.register_buffer("tool_local", torch.from_numpy(self.scoop.surface_points()), persistent=False)
        self.scoop_radius = float(torch.from_numpy(self.scoop.corner_points()).norm(dim=1).max())  # m, from the tip
        # PRECISIONS: "bf16" runs the GNN's matrix products in bfloat16 (AMX tiles via lgbnd.model.fused on
        # CPUs that have them, autocast elsewhere); layer norms, sums and positions stay float32/64.
        # Not part of a checkpoint; measured in bench/bench_precision.py.
        self.precision = "fp32"
        # contact gate: a sample with nothing in reach of its scoop and nothing in motion is a quiet step
        # (no proposer, no GNN); off only to measure what it changes (docs/performance.md)
        self.contact_gate = True
        # the scoop's plates as solids: what a step moves into a plate is pushed back out (None: off;
        # checkpoints from before it have none)
        self.plate_collision = plate_collision

    @property
    def history(self) -> int:
        return self.gnn_config.history

    @property
    def fill_density(self) -> float:
        """Particles per m^3 to fill heightmaps with: the training terrain's, else the paper's 5e5."""
        return self.terrain_density or FALLBACK_DENSITY

    @property
    def device(self) -> torch.device:
        return self.tool_local.device

    def with_proposer(self, roi: RoIConfig) -> "LGBND":
        """The same dynamics with another RoI proposer (for Geo-X / full-graph comparisons)."""
        other = LGBND(self.gnn_config, roi, self.scoop, self.normalizers, self.terrain_density,
                      self.plate_collision, self.trained_motions).to(self.device)
        other.precision, other.contact_gate = self.precision, self.contact_gate
        other.gnn.load_state_dict(self.gnn.state_dict())
        if roi.kind == "learned" and self.roi_config.kind == "learned":
            other.proposer.load_state_dict(self.proposer.state_dict())
        return other

    def with_precision(self, precision: str) -> "LGBND":
        """This model in another arithmetic, sharing its weights (``self`` if it already runs in it).

        A shallow copy, made once per precision, so that threads running different precisions
        never change each other's model; its modules, parameters and buffers are this model's.
        """
        if check_precision(precision) == self.precision:
            return self
        variants = self.__dict__.setdefault("_precision_variants", {self.precision: self})  # shared by the copies
        if precision not in variants:
            other = copy.copy(self)
            other.precision = precision
            variants[precision] = other
        return variants[precision]

    # -- the step ------------------------------------------------------------------
    def view(self, state: PackedState, tool_poses: torch.Tensor) -> StepView:
        """The step as the RoI proposer sees it: particles in the tool frame at t, control."""
        h = self.history
        origin, yaw = tool_poses[:, h, :3], tool_poses[:, h, 3]
        local = to_local(state.pos, origin[state.sample], yaw[state.sample])
        return StepView(local, state.sample, state.num_samples, control_vector(tool_poses[:, h], tool_poses[:, h + 1]))

    def prepare(
        self, state: PackedState, tool_poses: torch.Tensor, active_mask: torch.Tensor | None = None
    ) -> GraphInputs:
        """Propose the RoI and build the normalised graph of one step, in four named stages.

        ``state``: N terrain particles of B samples (positions in m, world frame; history in m
        per 0.1 s step). ``tool_poses`` (B, H+2, 6) float64: each sample's tool pose (x, y, z in
        m, yaw, pitch, roll in rad) at t-H .. t and at t+1. ``active_mask`` (N,) bool replaces the
        proposer (training uses the observed moving set). Returns the graph of the n active
        terrain particles followed by the B*M tool particles, with features in the tool frame
        at t (:class:`GraphInputs`).
        """
        h = self.gnn_config.history
        b = state.num_samples
        if tool_poses.shape != (b, h + 2, 6):
            raise ValueError(f"tool_poses must have shape ({b}, {h + 2}, 6), got {tuple(tool_poses.shape)}")
        active = self._active_set(state, tool_poses, active_mask)
        terrain = self._terrain_nodes(state, active, tool_poses[:, h])
        tool = self._tool_nodes(tool_poses)
        return self._graph_inputs(state, tool_poses, active, terrain, tool)

    def _active_set(self, state: PackedState, tool_poses: torch.Tensor, active_mask: torch.Tensor | None) -> torch.Tensor:
        """Stage 1, the RoI: the (n,) row ids of active particles (the proposer's, unless ``active_mask`` is given)."""
        mask = self.proposer(self.view(state, tool_poses)) if active_mask is None else active_mask
        return mask.nonzero().squeeze(1)

    def _terrain_nodes(self, state: PackedState, active: torch.Tensor, pose: torch.Tensor) -> TerrainNodes:
        """Stage 2, the active terrain particles in the tool frame at t (``pose`` (B, 6): each sample's tool pose at t)."""
        t_sample = state.sample[active]
        t_yaw = pose[t_sample, 3]
        t_vel = vectors_to_local(state.hist[active], t_yaw[:, None])  # (n, H, 3)
        t_now = to_local(state.pos[active], pose[t_sample, :3], t_yaw)  # as in ``view``, for the active rows only
        behind = torch.flip(torch.cumsum(torch.flip(t_vel, [1]), 1), [1])  # sum of displacements since t-H+k
        t_pos_hist = torch.cat([t_now[:, None] - behind, t_now[:, None]], dim=1)  # (n, H+1, 3)
        return TerrainNodes(t_sample, t_yaw, t_vel, t_now, t_pos_hist)

    def _tool_nodes(self, tool_poses: torch.Tensor) -> ToolNodes:
        """Stage 3, the scoop's surface particles of each sample in its tool frame at t."""
        h = self.gnn_config.history
        b = tool_poses.shape[0]
        origin, yaw = tool_poses[:, h, :3], tool_poses[:, h, 3]
        tool_world = tool_particles(self.tool_local, tool_poses)  # (B, H+2, M, 3)
        tool_loc = to_local(tool_world, origin[:, None, None], yaw[:, None, None])
        m = tool_loc.shape[2]
        k_pos_hist = tool_loc[:, : h + 1].transpose(1, 2).reshape(b * m, h + 1, 3)
        k_vel = k_pos_hist[:, 1:] - k_pos_hist[:, :-1]
        k_impulse = (tool_loc[:, h + 1] - tool_loc[:, h]).reshape(b * m, 3)
        k_sample = torch.arange(b, device=tool_loc.device).repeat_interleave(m)
        return ToolNodes(tool_world, k_pos_hist, k_vel, k_impulse, k_sample)

    def _graph_inputs(self, state: PackedState, tool_poses: torch.Tensor, active: torch.Tensor, terrain: TerrainNodes,
                      tool: ToolNodes) -> GraphInputs:
        """Stage 4, graph and features: k-NN edges within the radius (tool-tool dropped), surface
        normals of the active set, node and edge features, normalised."""
        cfg = self.gnn_config
        h = cfg.history
        device = terrain.now.device
        n, bm = active.shape[0], tool.sample.shape[0]
        pos_hist = torch.cat([terrain.pos_hist, tool.pos_hist])
        node_batch = torch.cat([terrain.sample, tool.sample])
        node_class = torch.cat([torch.full((n,), TERRAIN, device=device), torch.full((bm,), TOOL, device=device)]).long()
        is_tool = node_class == TOOL
        normals = z = None
        if cfg.node_features == "normals":  # one neighbour search for the graph and the normals
            (senders, receivers), terrain_neighbours = knn_graph_and_neighbours(
                pos_hist[:, -1], node_batch, cfg.radius, cfg.k, is_tool, cfg.normal_radius, cfg.normal_k
            )
            # terrain nodes come first, so the neighbours' ids index the terrain positions as well
            t_normals = estimate_normals(terrain.now, terrain.sample, cfg.normal_k, cfg.normal_radius,
                                         terrain_neighbours)
            normals = torch.cat([t_normals, torch.zeros(bm, 3, device=device)])
        else:
            senders, receivers = knn_graph(pos_hist[:, -1], node_batch, cfg.radius, cfg.k, is_tool)
        if cfg.node_features == "z":
            z = torch.cat([state.pos[active, 2], tool.world[:, h, :, 2].reshape(-1)]).float()
        velocities = torch.cat([terrain.vel, tool.vel])
        impulse = torch.cat([torch.zeros(n, 3, device=device), tool.impulse])
        features = node_features(velocities, impulse, cfg.node_features, normals, z)
        prior = torch.zeros(n, 3, device=device)
        t_yaw = terrain.yaw
        if cfg.carry_prior:
            prior = carried_load_prior(state.pos[active], tool_poses[terrain.sample], t_yaw, h, self.scoop)
            features = torch.cat([features, torch.cat([prior, torch.zeros(bm, 3, device=device)])], dim=1)
        node_x = self.normalizers["node"].normalize(features)
        edge_x = self.normalizers["edge"].normalize(edge_features(pos_hist, senders, receivers))
        return GraphInputs(node_x, node_class, edge_x, senders, receivers, active, t_yaw, prior)

    def predict_normalized(self, g: GraphInputs) -> torch.Tensor:
        """The GNN's raw output for each active terrain particle: the normalised (residual) displacement,
        (n_terrain, 3) float32 whatever ``precision``.

        bf16: on a CPU with AMX the fused MLP kernels take bfloat16 GEMM inputs and keep the rest
        float32 (``lgbnd.model.fused.bf16_matmuls``); elsewhere torch's bf16 autocast runs the GNN."""
        args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
        bf16 = check_precision(self.precision) == "bf16"
        if bf16 and self.device.type == "cpu":
            warn_if_bf16_is_emulated()
        kernels = self.gnn.fused_kernels(g.node_x) if bf16 else None
        if kernels is not None and kernels.has_mlp_rows_bf16():
            with bf16_matmuls():
                return self.gnn(*args, outputs=g.active.shape[0])
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            out = self.gnn(*args, outputs=g.active.shape[0])
        return out.float()

    def normalized_target(self, g: GraphInputs, displacement: torch.Tensor) -> torch.Tensor:
        """Tool-frame displacements (n_terrain, 3) -> what ``predict_normalized`` should output."""
        return self.normalizers["target"].normalize(displacement - g.prior)

    def predict_displacement(self, g: GraphInputs) -> torch.Tensor:
        """Tool-frame displacement (n_terrain, 3) of each active terrain particle."""
        return g.prior + self.normalizers["target"].denormalize(self.predict_normalized(g))

    @torch.no_grad()
    def step(self, state: PackedState, tool_poses: torch.Tensor, active_mask: torch.Tensor | None = None) -> StepOutput:
        """One 0.1 s step of every sample (paper Alg. 1).

        ``state``: N terrain particles of B samples, ``pos`` (N, 3) float64 m in the world frame,
        ``hist`` (N, H, 3) float32 m per step (oldest first), ``sample`` (N,). ``tool_poses``
        (B, H+2, 6) float64: each sample's tool pose at t-H .. t and t+1 (x, y, z in m; yaw,
        pitch, roll in rad); the control is the motion t -> t+1. ``active_mask`` (N,) bool
        replaces the proposer (training's push-forward step). Returns the state at t+1 (active
        particles moved by the GNN's displacement, world frame, m; every other particle
        bit-identical unless a plate pushes it, :meth:`collide`), the (n,) active row ids and the
        RoI size of each sample (B,).

        A step whose RoI is empty costs no graph and no GNN call; with no particle within the
        proposer's reach of any tool it costs no proposer call either (the tool in the air). With
        the contact gate on (``contact_gate``), a sample with no particle within contact reach of
        its scoop and none in motion (:meth:`live_samples`) keeps every particle where it is.
        """
        if active_mask is None:
            view = self.view(state, tool_poses)
            reach = self.proposer.reach
            if reach is not None and not bool((view.local_pos[:, :2].square().sum(1) <= reach**2).any()):
                return self.quiet_step(state)
            if self.contact_gate:
                live = self.live_samples(view, state, tool_poses)
                if not bool(live.any()):
                    return self.quiet_step(state)
                active_mask = self.proposer(view) & live[state.sample]
            else:
                active_mask = self.proposer(view)
        if not bool(active_mask.any()):
            return self.collide(state, self.quiet_step(state), tool_poses)
        g = self.prepare(state, tool_poses, active_mask)
        disp = vectors_to_world(self.predict_displacement(g).double(), g.yaw.double())
        pos = state.pos.clone()
        pos[g.active] += disp
        hist = torch.cat([state.hist[:, 1:], torch.zeros_like(state.hist[:, :1])], dim=1)
        hist[g.active, -1] = disp.float()
        counts = torch.bincount(state.sample[g.active], minlength=state.num_samples)
        return self.collide(state, StepOutput(PackedState(pos, hist, state.sample, state.num_samples), g.active, counts),
                            tool_poses)

    def collide(self, before: PackedState, out: StepOutput, tool_poses: torch.Tensor) -> StepOutput:
        """``out`` with every particle that the step left inside one of the scoop's plates pushed
        back out to the side it came from (``lgbnd.model.tool.push_out_of_plates``), its history updated
        to the displacement it made; ``out`` itself when ``plate_collision`` is off or nothing is inside.
        Only particles near the scoop at t+1 are tested."""
        if self.plate_collision is None:
            return out
        h = self.history
        now, nxt = tool_poses[:, h], tool_poses[:, h + 1]
        state = out.state
        reach = self.scoop_radius + self.plate_collision.plate_thickness + self.plate_collision.clearance
        near = ((state.pos - nxt[state.sample, :3]).square().sum(1) <= reach**2).nonzero().squeeze(1)
        if near.numel() == 0:
            return out
        s = before.sample[near]
        after = to_tool_frame(state.pos[near], nxt[s])
        pushed = push_out_of_plates(after, to_tool_frame(before.pos[near], now[s]), self.scoop, self.plate_collision)
        inside = (pushed != after).any(1)
        if not bool(inside.any()):
            return out
        ids = near[inside]
        pos, hist = state.pos.clone(), state.hist.clone()
        pos[ids] = from_tool_frame(pushed[inside], nxt[s[inside]])
        hist[ids, -1] = (pos[ids] - before.pos[ids]).float()
        return StepOutput(PackedState(pos, hist, state.sample, state.num_samples), out.active, out.active_per_sample)

    def live_samples(self, view: StepView, state: PackedState, tool_poses: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether anything can move in each sample's step.

        Something can when a terrain particle lies within contact reach of the scoop during the
        step: the graph radius (no tool edge is longer) beyond a sphere around the tip at t that
        holds the whole scoop, grown by how far the step moves and turns it; or when a particle is
        still in motion (moved more than ``MOVING_STEP`` in the last step). Otherwise the graph
        would carry no tool information and no motion, and whatever the GNN predicted would be
        false motion.
        """
        h = self.history
        now, nxt = tool_poses[:, h], tool_poses[:, h + 1]
        r = self.scoop_radius
        sweep = (nxt[:, :3] - now[:, :3]).norm(dim=1) + r * (nxt[:, 3:] - now[:, 3:]).abs().sum(1)
        reach = (r + self.gnn_config.radius + sweep).to(view.local_pos.dtype)
        near = view.local_pos.square().sum(1) <= reach[state.sample].square()
        moving = state.hist[:, -1].square().sum(1) > MOVING_STEP**2
        return torch.bincount(state.sample[near | moving], minlength=state.num_samples) > 0

    @staticmethod
    def quiet_step(state: PackedState) -> StepOutput:
        """The step in which nothing is in the RoI: positions kept, history shifted in zeros."""
        hist = torch.cat([state.hist[:, 1:], torch.zeros_like(state.hist[:, :1])], dim=1)
        none = torch.empty(0, dtype=torch.long, device=state.pos.device)
        counts = torch.zeros(state.num_samples, dtype=torch.long, device=state.pos.device)
        return StepOutput(PackedState(state.pos, hist, state.sample, state.num_samples), none, counts)
