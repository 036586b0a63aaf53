"""Turn trajectory-family parameters into a sequence of tool poses, one per 0.1 s step.

The parameter families, their units and valid ranges are defined once in
``lgbnd_types.trajectory`` (shared with the service and the client).
"""

from __future__ import annotations

import numpy as np

from lgbnd_types import DUMP_PARAMS, PDS_PARAMS, TrajectoryError, TrajectoryParams, param_bounds

STEP_SECONDS = 0.1
TRANSLATION_SPEED = 0.10  # m/s: 1 cm per step
ROTATION_SPEED = 0.40  # rad/s: 0.04 rad per step
ENTRY_CLEARANCE = 0.01  # m above the surface where a scoop starts
DUMP_HOLD_STEPS = 5  # steps held after the dump so material can fall

__all__ = [
    "DUMP_PARAMS",
    "PDS_PARAMS",
    "STEP_SECONDS",
    "TrajectoryError",
    "TrajectoryParams",
    "sample_params",
    "trajectory_poses",
]


def _segment(start: np.ndarray, end: np.ndarray, steps: int) -> np.ndarray:
    """Poses strictly after ``start`` up to and including ``end`` in ``steps`` equal steps."""
    steps = max(int(steps), 1)
    t = np.arange(1, steps + 1)[:, None] / steps
    return start[None, :] + t * (end - start)[None, :]


def _steps(distance: float, speed: float) -> int:
    return int(np.ceil(abs(distance) / (speed * STEP_SECONDS) - 1e-9))


def trajectory_poses(params: TrajectoryParams, surface_z: float) -> np.ndarray:
    """Tool poses (T+1, 6) = [x, y, z, yaw, pitch, roll] for ``params``.

    ``surface_z`` is the terrain height under the entry (or dump) point; all heights in
    the parameters are relative to it.
    """
    if not np.isfinite(surface_z):
        raise TrajectoryError(f"surface_z must be finite, got {surface_z}")
    p = params.as_dict()
    if params.family == "pds":
        return _pds_poses(p, float(surface_z))
    return _dump_poses(p, float(surface_z))


def _pds_poses(p: dict[str, float], surface_z: float) -> np.ndarray:
    heading = np.array([np.cos(p["yaw"]), np.sin(p["yaw"]), 0.0])
    start = np.array([p["x"], p["y"], surface_z + ENTRY_CLEARANCE, p["yaw"], p["attack"], 0.0])
    poses = [start[None, :]]
    # penetrate: straight down to the entry depth
    bottom = start.copy()
    bottom[2] = surface_z - p["depth"]
    poses.append(_segment(start, bottom, _steps(ENTRY_CLEARANCE + p["depth"], TRANSLATION_SPEED)))
    # drag: along the heading, changing depth linearly
    dragged = bottom.copy()
    dragged[:3] += heading * p["drag_length"]
    dragged[2] -= p["drag_dz"]
    drag_dist = float(np.hypot(p["drag_length"], p["drag_dz"]))
    if drag_dist > 0:
        poses.append(_segment(bottom, dragged, _steps(drag_dist, TRANSLATION_SPEED)))
    # curl: rotate tip up about the tip while rising at the translation speed
    curled = dragged.copy()
    curled[4] = p["attack"] - p["curl"]
    curl_steps = _steps(p["curl"], ROTATION_SPEED)
    if curl_steps:
        curled[2] += curl_steps * TRANSLATION_SPEED * STEP_SECONDS * 0.5
        poses.append(_segment(dragged, curled, curl_steps))
    # lift: straight up
    if p["lift"] > 0:
        lifted = curled.copy()
        lifted[2] += p["lift"]
        poses.append(_segment(curled, lifted, _steps(p["lift"], TRANSLATION_SPEED)))
    return np.concatenate(poses)


def _dump_poses(p: dict[str, float], surface_z: float) -> np.ndarray:
    start = np.array([p["x"], p["y"], surface_z + p["height"], p["yaw"], p["pre_pitch"], 0.0])
    end = start.copy()
    end[4] = p["post_pitch"]
    rotate = _segment(start, end, _steps(p["post_pitch"] - p["pre_pitch"], ROTATION_SPEED))
    hold = np.repeat(end[None, :], DUMP_HOLD_STEPS, axis=0)
    return np.concatenate([start[None, :], rotate, hold])


def sample_params(
    family: str,
    rng: np.random.Generator,
    xy_low: tuple[float, float],
    xy_high: tuple[float, float],
) -> TrajectoryParams:
    """Uniform sample of a family with the entry point inside the given x-y box."""
    low, high = param_bounds(family)
    low[:2] = xy_low
    high[:2] = xy_high
    return TrajectoryParams(family, tuple(rng.uniform(low, high)))
