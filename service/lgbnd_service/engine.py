"""Wire -> core conversion (once, at the boundary) and batched model execution.

``prepare_predict`` validates a request and turns it into a ``PredictJob`` (numpy only).
``run_predict_batch`` runs many jobs as *one* ``lgbnd.model.rollout.rollout`` call: every job's
terrain is translated to its own strip of one merged ``TerrainStore`` (the model works in
the tool frame, so it is translation invariant), far enough apart that no tool can reach a
neighbour's particles; results are translated back. Jobs that ask for per-step terrains are
recorded by the same call (``rollout(..., record=[...])``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lgbnd_client.wire import (
    CloudMsg,
    GridSpec,
    HeightmapMsg,
    PredictRequest,
    PredictResponse,
    StepTerrain,
    Timing,
    WireError,
    poses_to_array,
    poses_to_msgs,
)
from lgbnd_service.config import Settings
from lgbnd_types import (
    ENTRY_RADIUS,
    Grid,
    ParticleCloud,
    TerrainError,
    TrajectoryError,
    TrajectoryParams,
    fill_count,
    heightmap_to_particles,
    surface_height,
)

CLOUD_GRID_RESOLUTION = 0.025  # m, output grid for cloud terrains when no grid is given
STRIP_GAP = 1.0  # m between the translated terrains of a merged batch


class RequestError(ValueError):
    """A request that is well-formed JSON but cannot be served; ``field`` names the culprit."""

    def __init__(self, field: str, message: str, status: int = 422):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
        self.status = status


@dataclass
class PredictJob:
    model: str
    positions: np.ndarray  # (N, 3) float64, terrain frame
    frame_id: str
    path: np.ndarray  # (T+1, 6)
    grid: Grid
    want_heightmap: bool = True
    want_cloud: bool = False
    per_step: bool = False
    encoding: str = "base64"
    cloud_dtype: str = "float32"  # of returned positions (float64 for survey-grid coordinates)
    precision: str = "fp32"  # the GNN arithmetic (lgbnd_types.PRECISIONS)
    cost: int = 0  # particles in reach of the tool (what the batch bound counts)
    arrived: float = field(default_factory=time.perf_counter)


@dataclass
class PredictOutcome:
    final: np.ndarray  # (N, 3) positions after the path
    steps: list[np.ndarray] | None  # per step (N, 3), if asked
    roi_sizes: list[int]
    model_ms: float = 0.0
    batch_size: int = 1
    batch_particles: int = 0
    started: float = 0.0


# -- boundary conversion ---------------------------------------------------------------
def terrain_cloud(msg, settings: Settings, fill_density: float, field: str = "terrain") -> tuple[ParticleCloud, Grid | None]:
    """A TerrainMsg as particles (+ the heightmap's grid, if it came as one).

    A heightmap is filled at the message's ``density``, or else at ``fill_density`` (the
    served model's training density).
    """
    density = msg.density if msg.density is not None else fill_density
    try:
        if msg.heightmap is not None:
            hm = msg.heightmap.to_heightmap(field + ".heightmap", settings.max_heightmap_cells)
            known = int(np.isfinite(hm.data).sum())
            if known == 0:
                raise RequestError(field + ".heightmap.data", "has no known (non-NaN) cells")
            expected = fill_count(hm, msg.fill_depth, density)
            if expected > settings.max_particles:
                raise RequestError(
                    field + ".density",
                    f"filling {known} cells {msg.fill_depth:g} m deep at {density:g}/m^3 gives {expected} "
                    f"particles, more than the limit {settings.max_particles}",
                )
            cloud = heightmap_to_particles(hm, msg.fill_depth, density, seed=msg.seed)
            if len(cloud) > settings.max_particles:
                raise RequestError(field + ".density", f"gives {len(cloud)} particles, limit {settings.max_particles}")
            return cloud, Grid(hm.resolution, hm.origin, hm.shape)
        cloud = msg.cloud.to_cloud(field + ".cloud", settings.max_particles)
        return cloud, None
    except WireError as e:
        raise RequestError(e.field, e.message) from None
    except TerrainError as e:
        raise RequestError(field, str(e)) from None


def output_grid(spec: GridSpec | None, fallback: Grid | None, cloud: ParticleCloud, settings: Settings) -> Grid:
    if spec is not None:
        grid = Grid(spec.resolution, (spec.origin.x, spec.origin.y), (spec.shape[0], spec.shape[1]))
        where = "output.grid.shape"
    elif fallback is not None:
        return fallback
    else:
        grid = Grid.covering(cloud.positions, CLOUD_GRID_RESOLUTION)
        where = "terrain.cloud.positions"
    cells = grid.shape[0] * grid.shape[1]
    if cells > settings.max_heightmap_cells:
        raise RequestError(where, f"output grid of {cells} cells exceeds the limit {settings.max_heightmap_cells}")
    return grid


def trajectory_path(req, positions: np.ndarray, settings: Settings) -> np.ndarray:
    from lgbnd.model.trajectory import trajectory_poses

    if req.poses is not None:
        if len(req.poses) - 1 > settings.max_steps:
            raise RequestError("poses", f"{len(req.poses) - 1} steps exceed the limit {settings.max_steps}")
        return poses_to_array(req.poses)
    t = req.trajectory
    try:
        params = TrajectoryParams.from_dict(t.family, t.params)
    except TrajectoryError as e:
        raise RequestError("trajectory.params", str(e)) from None
    p = params.as_dict()
    z = surface_height(positions, p["x"], p["y"])
    if not np.isfinite(z):
        raise RequestError(
            "trajectory.params", f"no terrain within {ENTRY_RADIUS} m of the entry point ({p['x']:g}, {p['y']:g})"
        )
    path = trajectory_poses(params, z)
    if len(path) - 1 > settings.max_steps:
        raise RequestError("trajectory.params", f"{len(path) - 1} steps exceed the limit {settings.max_steps}")
    return path


def reach_cost(positions: np.ndarray, path: np.ndarray, reach: float | None) -> int:
    if reach is None:
        return len(positions)
    lo = path[:, :2].min(0) - reach
    hi = path[:, :2].max(0) + reach
    xy = positions[:, :2]
    return int(np.all((xy >= lo) & (xy <= hi), axis=1).sum())


def prepare_predict(req: PredictRequest, model_name: str, model, settings: Settings) -> PredictJob:
    """Validate and convert a request for ``model``: a ``ModelMeta`` (the API side) or a loaded LGBND,
    for its tool reach and fill density."""
    from lgbnd_service.models import ModelMeta

    meta = model if isinstance(model, ModelMeta) else ModelMeta.of_model(model_name, model)
    cloud, grid = terrain_cloud(req.terrain, settings, meta.fill_density)
    path = trajectory_path(req, cloud.positions, settings)
    out = req.output
    grid = output_grid(out.grid, grid, cloud, settings)
    frames = (len(path) - 1 if out.per_step else 0) + 1
    values = frames * ((grid.shape[0] * grid.shape[1] if out.heightmap else 0) + (3 * len(cloud) if out.cloud else 0))
    if values > settings.max_output_values:
        raise RequestError(
            "output.per_step" if out.per_step else "output",
            f"the response would hold {values} numbers ({frames} terrain(s)), more than the limit "
            f"{settings.max_output_values}; ask for fewer steps, no per-step output or no cloud",
        )
    return PredictJob(
        model=model_name,
        positions=np.asarray(cloud.positions, np.float64),
        frame_id=cloud.frame_id,
        path=path,
        grid=grid,
        want_heightmap=out.heightmap,
        want_cloud=out.cloud,
        per_step=out.per_step,
        encoding=out.encoding,
        cloud_dtype=out.cloud_dtype,
        precision=req.precision,
        cost=reach_cost(cloud.positions, path, meta.reach),
    )


def predict_response(job: PredictJob, outcome: PredictOutcome, finished: float) -> PredictResponse:
    from lgbnd.model.terrain import render_radius

    g = Grid(job.grid.resolution, job.grid.origin, job.grid.shape, job.frame_id)
    radius = render_radius(job.positions)  # as the planners render a store of these particles

    def hm(pos):
        return HeightmapMsg.from_heightmap(g.heightmap(g.render(pos, radius=radius)), job.encoding)

    def cl(pos):
        return CloudMsg.from_cloud(ParticleCloud(pos, job.frame_id), job.encoding, job.cloud_dtype)

    steps = None
    if outcome.steps is not None:
        steps = [
            StepTerrain(
                step=i + 1,
                heightmap=hm(p) if job.want_heightmap else None,
                cloud=cl(p) if job.want_cloud else None,
            )
            for i, p in enumerate(outcome.steps)
        ]
    return PredictResponse(
        model=job.model,
        heightmap=hm(outcome.final) if job.want_heightmap else None,
        cloud=cl(outcome.final) if job.want_cloud else None,
        steps=steps,
        poses=poses_to_msgs(job.path),
        roi_sizes=outcome.roi_sizes,
        num_particles=len(job.positions),
        precision=job.precision,
        timing=Timing(
            queue_ms=(outcome.started - job.arrived) * 1e3,
            model_ms=outcome.model_ms,
            total_ms=(finished - job.arrived) * 1e3,
            batch_size=outcome.batch_size,
            batch_particles=outcome.batch_particles,
        ),
    )


# -- batched execution ------------------------------------------------------------------
def _run_merged_rollout(model, jobs: list[PredictJob]) -> list[PredictOutcome]:
    from lgbnd.model.rollout import rollout
    from lgbnd.model.terrain import TerrainStore

    reach = model.proposer.reach
    margin = (reach or 0.0) + 0.5
    shifted, paths, shifts, bases = [], [], [], []
    cursor, base = 0.0, 0
    for j in jobs:
        lo = np.minimum(j.positions[:, :2].min(0), j.path[:, :2].min(0)) - margin
        hi = np.maximum(j.positions[:, :2].max(0), j.path[:, :2].max(0)) + margin
        shift = np.array([cursor - lo[0], -lo[1], 0.0])
        cursor += (hi[0] - lo[0]) + STRIP_GAP
        shifted.append(j.positions + shift)
        p = j.path.copy()
        p[:, :3] += shift
        paths.append(p)
        shifts.append(shift)
        bases.append(base)
        base += len(j.positions)
    store = TerrainStore(np.concatenate(shifted), history=model.history, frame_id=jobs[0].frame_id)
    record = [j.per_step for j in jobs]
    t0 = time.perf_counter()
    result = rollout(model, store, paths, record=record) if any(record) else rollout(model, store, paths)
    snaps = result.steps if result.steps is not None else [[] for _ in jobs]
    ms = (time.perf_counter() - t0) * 1e3
    outcomes = []
    for b, j in enumerate(jobs):
        local = result.ids[b] - bases[b]
        final = j.positions.copy()
        final[local] = result.positions[b] - shifts[b]
        steps = None
        if j.per_step:
            steps = []
            for snap in snaps[b]:
                s = j.positions.copy()
                s[local] = snap - shifts[b]
                steps.append(s)
        n_steps = len(j.path) - 1
        outcomes.append(
            PredictOutcome(final, steps, [int(c) for c in result.active_counts[b][:n_steps]], model_ms=ms, started=t0)
        )
    return outcomes


def run_predict_batch(model, jobs: list[PredictJob]) -> list[PredictOutcome | BaseException]:
    """One batched model call for all ``jobs`` (a full-graph model runs them one by one).

    If the batched call fails, every job is retried alone so that only the culprit fails.
    """
    by_precision: dict[str, list[int]] = {}
    for i, j in enumerate(jobs):  # one rollout per arithmetic: the jobs of a batch may ask for different ones
        by_precision.setdefault(j.precision, []).append(i)
    groups = list(by_precision.values()) if model.proposer.reach is not None else [[i] for i in range(len(jobs))]
    results: list[PredictOutcome | BaseException | None] = [None] * len(jobs)  # in the order of ``jobs``
    total = sum(j.cost for j in jobs)
    for group in groups:
        variant = model.with_precision(jobs[group[0]].precision)
        try:
            outs: list = _run_merged_rollout(variant, [jobs[i] for i in group])
        except Exception:
            outs = []
            for i in group:
                try:
                    outs.extend(_run_merged_rollout(variant, [jobs[i]]))
                except Exception as e:  # noqa: BLE001 - reported to that request only
                    outs.append(e)
        for i, o in zip(group, outs):
            if isinstance(o, PredictOutcome):
                o.batch_size = len(jobs)
                o.batch_particles = total
            results[i] = o
    return results
