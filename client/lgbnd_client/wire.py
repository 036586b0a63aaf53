"""Wire format of the L-GBND planning service (API version 1), shared by server and SDK.

Conventions (the same as ``lgbnd_types``):

* SI units (metres, seconds, radians), right-handed, z up; every terrain names its ``frame_id``.
  Tool poses and targets are in the terrain's frame.
* Arrays (``ArrayMsg``) travel either as ``b64``: base64 of the raw little-endian bytes in C
  (row-major) order, with ``shape`` and ``dtype`` (compact; use it for anything big), or as
  ``values``: a plain JSON list (nested rows for 2-D arrays; ``null`` = NaN) for small inputs.
* A heightmap's ``data[iy][ix]`` is the highest surface point of the cell whose *corner* is
  ``origin + (ix, iy) * resolution``: ``origin`` is the grid's minimum-x, minimum-y corner (ROS
  grid_map gives the centre instead: convert at the boundary). Rows run along y, columns
  along x; NaN = unknown / empty cell.
* A pose is the scoop tip position plus yaw / pitch / roll with named fields, applied as
  R = Rz(yaw) Ry(pitch) Rx(roll); positive pitch turns the tip down. Model steps are 0.1 s.

Only pydantic, numpy and the shared types are imported here, so the SDK stays torch-free.
"""

from __future__ import annotations

import base64
import binascii
import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from lgbnd_types import DENSITY_RANGE, MAX_COORD, MIN_RESOLUTION, MOTIONS, PRECISIONS, VERDICTS, Heightmap, ParticleCloud, Pose

API_VERSION = "v1"
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"  # model names: no '/', no '..' prefix
FRAME_PATTERN = r"^[A-Za-z0-9_./-]{1,64}$"
SESSION_HEADER = "X-Session-Id"  # the HTTP header naming a client's session (its MCAP log)
PLAN_ID_HEADER = "X-Plan-Id"  # a POST /v1/plan answer's id (a plan job's is its id): what an outcome report quotes

_DTYPES = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8"), "uint8": np.dtype("u1")}


class WireError(ValueError):
    """A malformed array or terrain on the wire; ``field`` is the dotted path of the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class _Model(BaseModel):
    """Request-side messages: unknown fields and loose types are errors (``true`` is not 1 m)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class _Out(BaseModel):
    """Answer-only messages: built by the server from numpy values, so not strict."""

    model_config = ConfigDict(extra="forbid")


def _exactly_one(*keys: str, needs: dict[str, list[str]] | None = None) -> dict:
    """JSON-schema ``oneOf`` for "exactly one of ``keys`` is given" (absent and null are the same:
    answers carry the unused key as null); ``needs[k]``: keys that must come with ``k``. The
    model validators enforce the same rule."""
    needs = needs or {}
    not_null, null = {"not": {"type": "null"}}, {"type": "null"}
    return {"oneOf": [{"required": [k, *needs.get(k, [])],
                       "properties": {**{o: (not_null if o == k else null) for o in keys}, **{n: not_null for n in needs.get(k, [])}}}
                      for k in keys]}


def _coord(default=..., **kw):
    """A coordinate in metres: finite and within +-MAX_COORD."""
    return Field(default, ge=-MAX_COORD, le=MAX_COORD, allow_inf_nan=False, **kw)


# -- arrays -------------------------------------------------------------------------
class ArrayMsg(_Model):
    """An n-d numeric array: exactly one of ``b64`` (with ``shape``) or ``values``."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=_exactly_one("b64", "values", needs={"b64": ["shape"]}))

    shape: list[int] | None = Field(
        None, max_length=4, description="dimensions, C order; required with b64, checked against values"
    )
    dtype: Literal["float32", "float64", "uint8"] = Field("float32", description="element type of b64 (little-endian)")
    b64: str | None = Field(None, description="base64 of the raw little-endian bytes, C order")
    values: list[float | None] | list[list[float | None]] | None = Field(
        None, description="plain JSON numbers (1-D or nested 2-D); null = NaN"
    )

    @model_validator(mode="after")
    def _one_encoding(self) -> "ArrayMsg":
        if (self.b64 is None) == (self.values is None):
            raise ValueError("give exactly one of 'b64' or 'values'")
        if self.b64 is not None and self.shape is None:
            raise ValueError("'shape' is required with 'b64'")
        if self.shape is not None and any(d < 0 for d in self.shape):
            raise ValueError("'shape' entries must be >= 0")
        return self

    @classmethod
    def from_numpy(cls, a: np.ndarray, encoding: str = "base64", dtype: str = "float32") -> "ArrayMsg":
        a = np.ascontiguousarray(np.asarray(a), dtype=_DTYPES[dtype])
        if encoding == "list":
            vals = np.where(np.isnan(a), None, a).tolist() if a.dtype.kind == "f" else a.tolist()
            if a.ndim > 2:
                raise ValueError("list encoding supports 1-D and 2-D arrays only")
            return cls(shape=list(a.shape), dtype=dtype, values=vals)
        return cls(shape=list(a.shape), dtype=dtype, b64=base64.b64encode(a.tobytes()).decode("ascii"))

    def to_numpy(self, field: str = "array", max_elements: int | None = None) -> np.ndarray:
        """Decode to a native-endian numpy array; ``WireError`` names ``field`` on any problem."""
        if self.b64 is not None:
            dt = _DTYPES[self.dtype]
            n = math.prod(self.shape or [])
            if max_elements is not None and n > max_elements:
                raise WireError(field, f"has {n} elements, more than the limit {max_elements}")
            try:
                raw = base64.b64decode(self.b64, validate=True)
            except (binascii.Error, ValueError):
                raise WireError(field + ".b64", "is not valid base64") from None
            if len(raw) != n * dt.itemsize:
                raise WireError(
                    field + ".b64",
                    f"holds {len(raw)} bytes but shape {self.shape} of {self.dtype} needs {n * dt.itemsize}",
                )
            return np.frombuffer(raw, dtype=dt).reshape(self.shape).astype(dt.newbyteorder("="))
        vals = self.values
        try:
            a = np.array([[np.nan if v is None else v for v in row] for row in vals]) if vals and isinstance(
                vals[0], list
            ) else np.array([np.nan if v is None else v for v in vals], dtype=np.float64)
        except ValueError:
            raise WireError(field + ".values", "rows of a 2-D list must all have the same length") from None
        if a.dtype == object:
            raise WireError(field + ".values", "rows of a 2-D list must all have the same length")
        if max_elements is not None and a.size > max_elements:
            raise WireError(field, f"has {a.size} elements, more than the limit {max_elements}")
        if self.shape is not None:
            if math.prod(self.shape) != a.size:
                raise WireError(field + ".shape", f"{self.shape} does not match the {a.size} values given")
            a = a.reshape(self.shape)
        with np.errstate(over="ignore"):  # a value beyond the dtype becomes inf, which the terrain checks refuse
            return a.astype(_DTYPES[self.dtype].newbyteorder("="))


# -- geometry -------------------------------------------------------------------------
class Point2(_Model):
    x: float = _coord(0.0)
    y: float = _coord(0.0)


class PoseMsg(_Model):
    """Scoop tip pose (m, rad) in the terrain's frame; R = Rz(yaw) Ry(pitch) Rx(roll)."""

    x: float = _coord()
    y: float = _coord()
    z: float = _coord()
    yaw: float = Field(0.0, allow_inf_nan=False)
    pitch: float = Field(0.0, allow_inf_nan=False)
    roll: float = Field(0.0, allow_inf_nan=False)

    def to_pose(self, frame_id: str = "world") -> Pose:
        return Pose(self.x, self.y, self.z, self.yaw, self.pitch, self.roll, frame_id)

    def to_array(self) -> np.ndarray:
        """(6,) float64: x, y, z, yaw, pitch, roll (the core's pose rows)."""
        return np.array([self.x, self.y, self.z, self.yaw, self.pitch, self.roll], np.float64)

    @classmethod
    def from_array(cls, a) -> "PoseMsg":
        x, y, z, yaw, pitch, roll = (float(v) for v in np.asarray(a, np.float64))
        return cls(x=x, y=y, z=z, yaw=yaw, pitch=pitch, roll=roll)


def poses_to_array(msgs) -> np.ndarray:
    """Pose messages as the core's (T, 6) float64 pose rows."""
    return np.array([m.to_array() for m in msgs], np.float64).reshape(-1, 6)


def poses_to_msgs(poses) -> list[PoseMsg]:
    """(T, 6) pose rows (or ``Pose`` objects) as pose messages."""
    return [PoseMsg.from_array(p.as_array() if isinstance(p, Pose) else p) for p in poses]


class HeightmapMsg(_Model):
    """Heightmap: ``data`` (ny, nx) float32, rows along y; ``origin`` = min-x, min-y corner."""

    data: ArrayMsg
    resolution: float = Field(ge=MIN_RESOLUTION, le=10.0, allow_inf_nan=False, description="metres per cell")
    origin: Point2 = Field(default_factory=Point2, description="grid corner (min x, min y), metres")
    frame_id: str = Field("world", pattern=FRAME_PATTERN)

    def to_heightmap(self, field: str = "heightmap", max_cells: int | None = None) -> Heightmap:
        data = self.data.to_numpy(field + ".data", max_cells)
        if data.ndim != 2 or 0 in data.shape:
            raise WireError(field + ".data", f"must be a non-empty 2-D array (ny, nx), got shape {list(data.shape)}")
        if np.isinf(data).any():
            raise WireError(field + ".data", "contains inf (use NaN / null for unknown cells)")
        if np.nanmax(np.abs(data), initial=0.0) > MAX_COORD:
            raise WireError(field + ".data", f"holds heights beyond +-{MAX_COORD:g} m")
        return Heightmap(data.astype(np.float32), self.resolution, (self.origin.x, self.origin.y), self.frame_id)

    @classmethod
    def from_heightmap(cls, hm: Heightmap, encoding: str = "base64") -> "HeightmapMsg":
        return cls(
            data=ArrayMsg.from_numpy(hm.data, encoding),
            resolution=hm.resolution,
            origin=Point2(x=hm.origin[0], y=hm.origin[1]),
            frame_id=hm.frame_id,
        )


class CloudMsg(_Model):
    """Particle cloud: ``positions`` (N, 3) metres in ``frame_id``."""

    positions: ArrayMsg
    frame_id: str = Field("world", pattern=FRAME_PATTERN)

    def to_cloud(self, field: str = "cloud", max_points: int | None = None) -> ParticleCloud:
        pos = self.positions.to_numpy(field + ".positions", None if max_points is None else 3 * max_points)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise WireError(field + ".positions", f"must have shape (N, 3), got {list(pos.shape)}")
        if pos.shape[0] == 0:
            raise WireError(field + ".positions", "is empty (a cloud needs at least one particle)")
        if not np.isfinite(pos).all():
            raise WireError(field + ".positions", "contains NaN or inf")
        if np.abs(pos).max() > MAX_COORD:
            raise WireError(field + ".positions", f"holds coordinates beyond +-{MAX_COORD:g} m")
        return ParticleCloud(pos.astype(np.float64), self.frame_id)

    @classmethod
    def from_cloud(cls, cloud: ParticleCloud, encoding: str = "base64", dtype: str = "float32") -> "CloudMsg":
        return cls(positions=ArrayMsg.from_numpy(cloud.positions, encoding, dtype=dtype), frame_id=cloud.frame_id)


class TerrainMsg(_Model):
    """The current terrain: exactly one of ``heightmap`` or ``cloud``.

    A heightmap is turned into particles by filling each known cell from its surface down to
    ``fill_depth`` at ``density`` particles per m^3 (jittered lattice, ``seed``); without a
    ``density``, at the density of the model's training terrain (``GET /v1/models``).
    """

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=_exactly_one("heightmap", "cloud"))

    heightmap: HeightmapMsg | None = None
    cloud: CloudMsg | None = None
    fill_depth: float = Field(0.05, gt=0, le=1.0, allow_inf_nan=False, description="m below the surface")
    density: float | None = Field(None, ge=DENSITY_RANGE[0], le=DENSITY_RANGE[1], allow_inf_nan=False,
                                  description="particles per m^3 (default: the model's training density)")
    seed: int = Field(0, ge=0, le=2**31 - 1)

    @model_validator(mode="after")
    def _one_terrain(self) -> "TerrainMsg":
        if (self.heightmap is None) == (self.cloud is None):
            raise ValueError("give exactly one of 'heightmap' or 'cloud'")
        return self


class TrajectoryMsg(_Model):
    """A point of a trajectory family (see ``GET /v1/families`` / ``lgbnd families``)."""

    family: Literal["pds", "dump"]
    params: dict[str, float] = Field(description="parameter name -> value, all parameters of the family")


class GridSpec(_Model):
    """Where to render output heightmaps (default: the input heightmap's grid, or the cloud's bounding box)."""

    resolution: float = Field(ge=MIN_RESOLUTION, le=10.0, allow_inf_nan=False)
    origin: Point2 = Field(default_factory=Point2)
    shape: list[int] = Field(min_length=2, max_length=2, description="[ny, nx]")

    @model_validator(mode="after")
    def _positive(self) -> "GridSpec":
        if any(d < 1 for d in self.shape):
            raise ValueError("'shape' entries must be >= 1")
        return self


class OutputSpec(_Model):
    heightmap: bool = True
    cloud: bool = False
    per_step: bool = Field(False, description="also return the terrain after every 0.1 s step")
    grid: GridSpec | None = None
    encoding: Literal["base64", "list"] = "base64"
    cloud_dtype: Literal["float32", "float64"] = Field(
        "float32", description="element type of returned particle positions: float32 is exact to ~0.1 mm only "
        "within ~1 km of the frame's origin (at 4,000 km its step is 25 cm); ask for float64 at survey-grid "
        "coordinates")


_EXAMPLE_HM = {
    "data": {"values": [[0.05, 0.05, 0.051, 0.05], [0.05, 0.049, 0.05, 0.05], [0.05, 0.05, 0.05, 0.052], [0.05, 0.05, 0.05, 0.05]]},
    "resolution": 0.025,
    "origin": {"x": 0.0, "y": 0.0},
    "frame_id": "world",
}
_EXAMPLE_PREDICT = {
    "terrain": {"heightmap": _EXAMPLE_HM, "fill_depth": 0.03, "density": 500000.0},
    "poses": [
        {"x": 0.03, "y": 0.05, "z": 0.045, "yaw": 0.0, "pitch": 0.3, "roll": 0.0},
        {"x": 0.04, "y": 0.05, "z": 0.043, "yaw": 0.0, "pitch": 0.3, "roll": 0.0},
    ],
    "output": {"heightmap": True, "cloud": False, "per_step": False, "encoding": "list"},
}
_EXAMPLE_PLAN = {
    "terrain": {"heightmap": _EXAMPLE_HM, "fill_depth": 0.03},
    "target": {**_EXAMPLE_HM, "data": {"values": [[0.05, 0.05, 0.05, 0.05], [0.05, 0.03, 0.03, 0.05], [0.05, 0.03, 0.03, 0.05], [0.05, 0.05, 0.05, 0.05]]}},
    "scoop": "empty",
    "budget_s": 0.2,
    "batch_size": 2,
    "iterations": 1,
    "seed": 0,
    "encoding": "list",
}


# -- predict --------------------------------------------------------------------------
PRECISION_DOC = ("GNN arithmetic: fp32 (exact) or bf16 (bfloat16 matrix products: AMX tiles on CPUs that have them, "
                 "autocast elsewhere; faster on AMX or AVX-512 BF16 CPUs and GPUs, many times slower on CPUs with "
                 "neither; rollouts drift slightly from fp32's)")
MOTIONS_DOC = ("motions MPPI searches: trained (the default: only the depths, drags, curls, lifts and dump heights "
               "of the simulator's training episodes, where the model's predictions hold) or all (every valid "
               "scoop and dump)")


class PredictRequest(_Model):
    model_config = ConfigDict(extra="forbid", strict=True,
                              json_schema_extra={"examples": [_EXAMPLE_PREDICT], **_exactly_one("trajectory", "poses")})

    model: str | None = Field(None, pattern=NAME_PATTERN, description="model name (GET /v1/models); default model if unset")
    terrain: TerrainMsg
    trajectory: TrajectoryMsg | None = None
    poses: list[PoseMsg] | None = Field(None, min_length=2, max_length=2000, description="explicit tool poses, one per step")
    output: OutputSpec = Field(default_factory=OutputSpec)
    precision: Literal[PRECISIONS] = Field("fp32", description=PRECISION_DOC)
    timeout_s: float | None = Field(None, gt=0, le=600, allow_inf_nan=False, description="drop the request after this long")

    @model_validator(mode="after")
    def _one_motion(self) -> "PredictRequest":
        if (self.trajectory is None) == (self.poses is None):
            raise ValueError("give exactly one of 'trajectory' or 'poses'")
        return self


class StepTerrain(_Out):
    step: int
    heightmap: HeightmapMsg | None = None
    cloud: CloudMsg | None = None


class Timing(_Out):
    queue_ms: float = Field(description="time waiting for a batch")
    model_ms: float = Field(description="time of the batched model call this request was part of")
    total_ms: float = Field(description="server-side time from arrival to response")
    batch_size: int = Field(description="requests merged into that model call")
    batch_particles: int = Field(description="particles in reach of the tool, summed over the batch")


class PredictResponse(_Out):
    model: str
    heightmap: HeightmapMsg | None = None
    cloud: CloudMsg | None = None
    steps: list[StepTerrain] | None = None
    poses: list[PoseMsg] = Field(description="the tool poses that were executed (T+1)")
    roi_sizes: list[int] = Field(description="active (RoI) particles per step")
    num_particles: int
    precision: Literal[PRECISIONS] = Field("fp32", description="the GNN arithmetic the prediction ran in")
    timing: Timing


# -- plan -----------------------------------------------------------------------------
class Box2(_Model):
    x_min: float = _coord()
    x_max: float = _coord()
    y_min: float = _coord()
    y_max: float = _coord()

    @model_validator(mode="after")
    def _ordered(self) -> "Box2":
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError("need x_min < x_max and y_min < y_max")
        return self


class PlanRequest(_Model):
    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [_EXAMPLE_PLAN]})

    model: str | None = Field(None, pattern=NAME_PATTERN)
    terrain: TerrainMsg
    target: HeightmapMsg = Field(description="desired heightmap; its grid is the scoring grid (NaN = don't care)")
    mask: ArrayMsg | None = Field(None, description="(ny, nx) like target; non-zero = the cell counts in the score")
    scoop: Literal["empty", "holding"] = Field("empty", description="empty: scoop/push (pds); holding: dump")
    tool_pose: PoseMsg | None = Field(None, description="where the scoop is now (with 'holding': what it carries)")
    budget_s: float | None = Field(None, gt=0, le=600, allow_inf_nan=False,
                                   description="planning time budget, s (default: the server's LGBND_PLAN_BUDGET_S, "
                                   "10 s unless set: about 20 scoops judged on one CPU core)")
    batch_size: int = Field(64, ge=1, le=4096, description="trajectories rolled out per MPPI iteration")
    iterations: int | None = Field(None, ge=1, le=10000, description="stop after this many iterations (default: budget)")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    workspace: Box2 | None = Field(None, description="x-y box the scoop tip stays in at every pose of the motion; entry "
                                   "and dump points are sampled in it (default: target extent)")
    tool_box: Box2 | None = Field(None, description="x-y box every point of the scoop must stay in during the motion, "
                                  "e.g. inside the bed's walls; samples that leave it are redrawn (default: no limit)")
    encoding: Literal["base64", "list"] = "base64"
    precision: Literal[PRECISIONS] = Field("fp32", description=PRECISION_DOC)
    motions: Literal[MOTIONS] = Field("trained", description=MOTIONS_DOC)
    screen: int = Field(8, ge=1, le=64, description="scoops drawn and ranked by the cheap swept-volume screen per "
                        "scoop the model judges (1: no screen, every draw is judged)")


class PlanProgress(_Out):
    iterations: int = 0
    rollouts: int = 0
    best_score: float | None = Field(None, description="best masked L1 so far, m")
    elapsed_s: float = Field(0.0, description="seconds since a runner started the plan, to its end once it is done, "
                             "failed or cancelled; never decreases")


Verdict = Literal[VERDICTS]


class CandidateMsg(_Out):
    """The best evaluated trajectory when it was rejected: predicted not to beat doing nothing."""

    trajectory: TrajectoryMsg
    poses: list[PoseMsg] = Field(description="its tool poses, one per 0.1 s step")
    predicted: HeightmapMsg | None = Field(None, description="its predicted terrain on the target grid")
    score: float = Field(description="its predicted masked L1 to the target, m (not below current_score)")
    state_after: str = Field(description="its predicted scoop state")


class BatchStep(_Out):
    """One MPPI iteration as it ran: what a replay needs to evaluate the same trajectories."""

    drawn: int = Field(description="trajectories drawn")
    pool: int | None = Field(None, description="how many of them the swept-volume screen kept, best first (None: "
                             "all drawn, no screen)")
    chosen: list[int] = Field(description="which of them were rolled out (indices into the drawn ones)")
    done: list[int] = Field(description="which of those finished before the deadline (indices into chosen)")


class PlanResult(_Out):
    model: str
    planner: str
    family: Literal["pds", "dump"] = Field(description="the trajectory family searched (pds: scoop, dump)")
    verdict: Verdict = Field(description="improves: execute `trajectory`; no_improvement: nothing evaluated beats doing "
                             "nothing (the best is in `candidate`); not_evaluated: no rollout finished within the "
                             "budget. Unless it is improves, the plan is to do nothing (no trajectory, no poses)")
    trajectory: TrajectoryMsg | None = Field(None, description="the trajectory to execute (None: do nothing)")
    poses: list[PoseMsg] = Field(description="its tool poses, one per 0.1 s step (empty: do nothing)")
    predicted: HeightmapMsg | None = Field(None, description="predicted terrain after the plan on the target grid "
                                           "(doing nothing: the terrain now)")
    score: float | None = Field(None, description="predicted masked mean |terrain - target| after the plan, m; "
                                "never above current_score (doing nothing: equal to it)")
    current_score: float = Field(description="the same score of the terrain before the trajectory, m")
    rollouts: int = Field(description="trajectories evaluated with the model")
    screened: int = Field(0, description="trajectories ranked by the cheap swept-volume screen, whose best the model "
                          "judged (0: no screen, e.g. a dump)")
    iterations: int = Field(description="sampling iterations started")
    batch_sizes: list[int] = Field(default_factory=list, description="trajectories rolled out in each iteration "
                                   "(sized to the time left)")
    time_s: float
    score_history: list[float | None] = Field(description="best score of each iteration (None: nothing finished)")
    stopped_by: str
    state_after: str = Field(description="predicted scoop state after the plan")
    candidate: CandidateMsg | None = Field(None, description="with verdict no_improvement: the best rejected trajectory")
    seed: int | None = None
    rollout_s: float | None = Field(None, description="with verdict not_evaluated: about how long one rollout of the "
                                    "shortest trajectory drawn takes on this worker, s (its measured step time x that "
                                    "trajectory's steps), the least budget that could evaluate one; None when unknown")
    first_improving_s: float | None = Field(None, description="seconds into the search when the first trajectory "
                                            "predicted to beat doing nothing was found (None: none was)")
    schedule: list[BatchStep] = Field(default_factory=list, description="each iteration as it ran; with `seed` and "
                                      "`shards`, `lgbnd replay` re-runs the plan to the same answer without its clock")
    shards: int = Field(1, description="processes each batch was split over")
    precision: Literal[PRECISIONS] = Field("fp32", description="the GNN arithmetic the rollouts ran in")
    motions: Literal[MOTIONS] = Field("trained", description="the motions MPPI searched")


class PlanJob(_Out):
    id: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: PlanProgress
    result: PlanResult | None = None
    error: str | None = None
    created_at: float = Field(description="unix time the job was accepted; its budget counts from here")
    started_at: float | None = Field(None, description="unix time a model runner started it (after a worker "
                                     "died: when another one took it over)")
    finished_at: float | None = None


# -- outcomes -------------------------------------------------------------------------
PLAN_ID_PATTERN = r"^[0-9a-f]{32}$"


class OutcomeRequest(_Model):
    """After executing a plan: the terrain observed, to be compared with what the plan predicted."""

    plan_id: str = Field(pattern=PLAN_ID_PATTERN, description="the plan_id of an improves plan of this session")
    terrain: TerrainMsg = Field(description="the terrain observed after executing the plan, in the plan's frame; "
                                "a heightmap is filled into particles as in requests; material still in the scoop "
                                "does not belong in it")


class OutcomeResult(_Out):
    """A plan's outcome on its scored cells (m; L1 = mean |terrain - target| over them)."""

    plan_id: str
    model: str
    predicted_gain: float = Field(description="the L1 before - the L1 the plan predicted")
    observed_gain: float = Field(description="the L1 before - the L1 observed (negative: further from the target)")
    prediction_error: float = Field(description="mean |observed - predicted| over the scored cells")
    made_worse: bool = Field(description="the observed L1 rose (by at least 0.01 mm, the planner's gain resolution)")
    current_score: float = Field(description="the L1 before the plan")
    predicted_score: float = Field(description="the L1 the plan predicted after it")
    observed_score: float = Field(description="the L1 observed after it")
    cells: int = Field(description="scored cells")


# -- misc -----------------------------------------------------------------------------
class ModelInfo(_Out):
    name: str
    default: bool
    loaded: bool
    source: str = Field(description="'checkpoint' or 'random-init'")
    config: dict = Field(default_factory=dict)
    fill_density: float = Field(description="particles per m^3 a heightmap terrain is filled at when a request gives no density")
    card: str | None = Field(None, description="model card text (model_card.md / README.md in the checkpoint folder)")


class ModelsResponse(_Out):
    models: list[ModelInfo]


class ErrorBody(BaseModel):
    error: str
    message: str
    field: str | None = None
