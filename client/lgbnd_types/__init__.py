"""Types shared by the L-GBND core library, the planning service and the client SDK (numpy only)."""

# The model's arithmetic: "fp32" (exact, the default) or "bf16" (bfloat16 matrix products;
# lgbnd.model.dynamics.LGBND.precision). A runtime choice, recorded with every result.
PRECISIONS = ("fp32", "bf16")
# What MPPI searches: "all" (every valid motion of lgbnd_types.FAMILIES) or "trained" (only the
# motions the simulator's training episodes span, where the model is interpolating). Recorded with every plan.
MOTIONS = ("all", "trained")

from lgbnd_types.terrain import (
    DENSITY_RANGE,
    ENTRY_RADIUS,
    MAX_COORD,
    MIN_RESOLUTION,
    Grid,
    Heightmap,
    ParticleCloud,
    TerrainError,
    boxes_overlap,
    cloud_heightmap,
    fill_count,
    fill_lattice,
    heightmap_to_particles,
    particles_to_heightmap,
    surface_height,
)
from lgbnd_types.trajectory import (
    DUMP_PARAMS,
    FAMILIES,
    PDS_PARAMS,
    ParamSpec,
    Pose,
    Quaternion,
    TrajectoryError,
    TrajectoryParams,
    euler_to_quaternion,
    param_bounds,
)
from lgbnd_types.verdict import VERDICTS, PlanVerdict
from lgbnd_types.files import is_cloud_file, load_cloud_npy, load_heightmap, save_heightmap

__all__ = [
    "MOTIONS",
    "PRECISIONS",
    "VERDICTS",
    "PlanVerdict",
    "DENSITY_RANGE",
    "ENTRY_RADIUS",
    "MAX_COORD",
    "MIN_RESOLUTION",
    "DUMP_PARAMS",
    "FAMILIES",
    "PDS_PARAMS",
    "Grid",
    "Heightmap",
    "ParamSpec",
    "ParticleCloud",
    "Pose",
    "Quaternion",
    "TerrainError",
    "TrajectoryError",
    "TrajectoryParams",
    "boxes_overlap",
    "cloud_heightmap",
    "euler_to_quaternion",
    "fill_count",
    "fill_lattice",
    "heightmap_to_particles",
    "is_cloud_file",
    "load_cloud_npy",
    "load_heightmap",
    "param_bounds",
    "particles_to_heightmap",
    "save_heightmap",
    "surface_height",
]
