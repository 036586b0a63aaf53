"""Tool poses and the two trajectory families the planner searches over.

A tool pose is the position of the scoop tip (metres) and its orientation as
yaw (about world z), pitch (about the tool's lateral y axis, positive = tip down)
and roll (about the tool's forward x axis), applied as R = Rz(yaw) Ry(pitch) Rx(roll).

Families (paper Sec. III-E):

* ``pds`` penetrate-drag-scoop, 9 parameters, zero roll. Covers scooping and pushing
  (a push is a PDS with ``curl`` = 0 and little ``lift``). Allowed with an empty scoop.
* ``dump`` 6 parameters (location, height, yaw, pre/post pitch). Allowed when the
  scoop holds material.

Heights are relative to the terrain surface under the entry point, so the same
parameters mean the same motion on a terrain at any absolute elevation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lgbnd_types.terrain import MAX_COORD


class TrajectoryError(ValueError):
    """Raised for invalid trajectory parameters; the message names the parameter."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    unit: str
    low: float
    high: float
    doc: str


# x/y are bounded by the terrain and the workspace the caller gives; here only the bound every coordinate
# has (a map frame such as UTM puts a bed at hundreds of km)
_XY_LIMIT = MAX_COORD

PDS_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("x", "m", -_XY_LIMIT, _XY_LIMIT, "entry point of the scoop tip, world x"),
    ParamSpec("y", "m", -_XY_LIMIT, _XY_LIMIT, "entry point of the scoop tip, world y"),
    ParamSpec("yaw", "rad", -math.pi, math.pi, "heading of the drag (tool forward axis)"),
    ParamSpec("depth", "m", 0.0, 0.08, "penetration depth of the tip below the surface at the entry point"),
    ParamSpec("attack", "rad", 0.0, 0.8, "pitch (tip down) held during penetration and drag"),
    ParamSpec("drag_length", "m", 0.0, 0.30, "horizontal distance dragged along the heading"),
    ParamSpec("drag_dz", "m", -0.04, 0.04, "extra depth gained over the drag (negative = rising)"),
    ParamSpec("curl", "rad", 0.0, 1.6, "pitch rotation (tip up) that closes the scoop after the drag"),
    ParamSpec("lift", "m", 0.0, 0.15, "vertical lift of the tip after the curl"),
)

DUMP_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("x", "m", -_XY_LIMIT, _XY_LIMIT, "dump location, world x of the tip"),
    ParamSpec("y", "m", -_XY_LIMIT, _XY_LIMIT, "dump location, world y of the tip"),
    ParamSpec("height", "m", 0.02, 0.30, "tip height above the surface under the dump location"),
    ParamSpec("yaw", "rad", -math.pi, math.pi, "heading of the scoop while dumping"),
    ParamSpec("pre_pitch", "rad", -1.6, 0.0, "pitch while carrying (tip up holds material)"),
    ParamSpec("post_pitch", "rad", 0.0, 1.6, "pitch at the end of the dump (tip down pours)"),
)

FAMILIES: dict[str, tuple[ParamSpec, ...]] = {"pds": PDS_PARAMS, "dump": DUMP_PARAMS}


def param_bounds(family: str) -> tuple[np.ndarray, np.ndarray]:
    specs = _specs(family)
    return np.array([s.low for s in specs]), np.array([s.high for s in specs])


def _specs(family: str) -> tuple[ParamSpec, ...]:
    try:
        return FAMILIES[family]
    except KeyError:
        raise TrajectoryError(f"unknown trajectory family {family!r}; expected one of {sorted(FAMILIES)}") from None


@dataclass(frozen=True)
class TrajectoryParams:
    """A validated point of a trajectory family, in the order of its ``ParamSpec``s."""

    family: str
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        specs = _specs(self.family)
        values = tuple(float(v) for v in np.asarray(self.values, dtype=np.float64).ravel())
        if len(values) != len(specs):
            raise TrajectoryError(
                f"family {self.family!r} takes {len(specs)} parameters "
                f"({', '.join(s.name for s in specs)}), got {len(values)}"
            )
        for spec, v in zip(specs, values):
            if not math.isfinite(v):
                raise TrajectoryError(f"parameter {spec.name!r} of {self.family!r} must be finite, got {v}")
            if not spec.low <= v <= spec.high:
                raise TrajectoryError(
                    f"parameter {spec.name!r} of {self.family!r} = {v:g} {spec.unit} is outside "
                    f"[{spec.low:g}, {spec.high:g}] ({spec.doc})"
                )
        object.__setattr__(self, "values", values)

    @classmethod
    def from_dict(cls, family: str, params: dict[str, float]) -> "TrajectoryParams":
        specs = _specs(family)
        names = [s.name for s in specs]
        unknown = sorted(set(params) - set(names))
        missing = [n for n in names if n not in params]
        if unknown or missing:
            raise TrajectoryError(
                f"family {family!r} parameters: unknown {unknown or 'none'}, missing {missing or 'none'}"
            )
        return cls(family, tuple(params[n] for n in names))

    def as_dict(self) -> dict[str, float]:
        return {s.name: v for s, v in zip(_specs(self.family), self.values)}

    def __getitem__(self, name: str) -> float:
        return self.as_dict()[name]


class Quaternion(NamedTuple):
    """A unit quaternion with named parts; SAPIEN takes (w, x, y, z), ROS and Foxglove ``xyzw``."""

    w: float
    x: float
    y: float
    z: float

    @property
    def xyzw(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.z, self.w)


def euler_to_quaternion(yaw: float, pitch: float, roll: float) -> Quaternion:
    """The rotation R = Rz(yaw) Ry(pitch) Rx(roll) of a pose (radians) as a quaternion."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return Quaternion(
        w=cy * cp * cr + sy * sp * sr,
        x=cy * cp * sr - sy * sp * cr,
        y=cy * sp * cr + sy * cp * sr,
        z=sy * cp * cr - cy * sp * sr,
    )


@dataclass(frozen=True)
class Pose:
    """Scoop tip position (m) and orientation (rad) in ``frame_id``."""

    x: float
    y: float
    z: float
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    frame_id: str = "world"

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.yaw, self.pitch, self.roll], dtype=np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray, frame_id: str = "world") -> "Pose":
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (6,) or not np.isfinite(a).all():
            raise TrajectoryError(f"pose must be 6 finite numbers (x, y, z, yaw, pitch, roll), got {a}")
        return cls(*(float(v) for v in a), frame_id=frame_id)
