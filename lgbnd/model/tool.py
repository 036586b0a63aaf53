"""The scoop: its geometry as surface particles, rigid poses, and per-step controls.

Tool frame: origin at the scoop tip (the middle of the bottom plate's front edge),
+x forward (the opening), +y left, +z up through the bottom plate. The bucket extends
backwards from the tip: bottom plate x in [-length, 0], side walls at y = +-width/2,
back wall at x = -length, walls rising to ``wall_height``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import sys

import numpy as np


@dataclass(frozen=True)
class ScoopGeometry:
    width: float = 0.08  # m, across the opening (tool y)
    length: float = 0.08  # m, tip to back wall (tool x)
    wall_height: float = 0.04  # m
    spacing: float = 0.0125  # m, distance between sampled surface particles

    def __post_init__(self) -> None:
        for name in ("width", "length", "wall_height", "spacing"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"scoop {name} must be a positive number of metres, got {v}")

    def to_dict(self) -> dict:
        return asdict(self)

    def surface_points(self) -> np.ndarray:
        """(M, 3) particles on the bottom plate, side walls and back wall, in the tool frame."""

        def axis(lo: float, hi: float) -> np.ndarray:
            n = max(2, int(round((hi - lo) / self.spacing)) + 1)
            return np.linspace(lo, hi, n)

        xs = axis(-self.length, 0.0)
        ys = axis(-self.width / 2, self.width / 2)
        zs = axis(0.0, self.wall_height)[1:]  # the z=0 row belongs to the bottom plate
        bottom = np.array([(x, y, 0.0) for x in xs for y in ys])
        back = np.array([(-self.length, y, z) for y in ys for z in zs])
        sides = np.array([(x, s * self.width / 2, z) for s in (-1, 1) for x in xs[1:] for z in zs])
        return np.concatenate([bottom, back, sides]).astype(np.float64)

    def corner_points(self) -> np.ndarray:
        """(8, 3) corners of the scoop's bounding box in the tool frame: its extreme points."""
        return np.array([(x, y, z) for x in (-self.length, 0.0) for y in (-self.width / 2, self.width / 2)
                         for z in (0.0, self.wall_height)], np.float64)

    def box_half_extent(self) -> float:
        """Radius of a vertical cylinder around the tip that contains the whole scoop."""
        return float(np.hypot(self.length, self.width / 2) + self.wall_height)


def _torch_tensor(x) -> bool:
    """Whether ``x`` is a torch tensor, without importing torch (numpy-only callers stay light)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def rotation_matrices(yaw, pitch, roll):
    """R = Rz(yaw) Ry(pitch) Rx(roll), shape (..., 3, 3); positive pitch turns +x downwards.

    Works on numpy arrays and on torch tensors alike.
    """
    lib = sys.modules["torch"] if _torch_tensor(yaw) else np
    cy, sy = lib.cos(yaw), lib.sin(yaw)
    cp, sp = lib.cos(pitch), lib.sin(pitch)
    cr, sr = lib.cos(roll), lib.sin(roll)
    rows = [
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ]
    return lib.stack(rows, -1).reshape(tuple(yaw.shape) + (3, 3))


def tool_particles(local_points, poses):
    """World positions of tool particles at each pose: (..., 6) poses -> (..., M, 3).

    numpy in, numpy out; torch in, torch out (same dtype as ``poses``).
    """
    if not _torch_tensor(poses):
        poses = np.asarray(poses, dtype=np.float64)
    rot = rotation_matrices(poses[..., 3], poses[..., 4], poses[..., 5])
    return (rot[..., None, :, :] @ local_points[..., None]).squeeze(-1) + poses[..., None, :3]


def controls(local_points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Per-step control: displacement of every tool particle, (T-1, M, 3) for T poses."""
    pts = tool_particles(local_points, poses)
    return pts[1:] - pts[:-1]


def to_tool_frame(points, poses):
    """World points (..., 3) -> the full tool frame of ``poses`` (..., 6): R^T (p - t).

    numpy or torch alike; ``poses`` broadcasts against ``points`` (one pose, or one per point).
    """
    rot = rotation_matrices(poses[..., 3], poses[..., 4], poses[..., 5])
    return ((points - poses[..., :3])[..., None, :] @ rot).squeeze(-2)  # row-vector form of R^T (p - t)


def from_tool_frame(local, poses):
    """Inverse of ``to_tool_frame``: R l + t."""
    rot = rotation_matrices(poses[..., 3], poses[..., 4], poses[..., 5])
    return (rot @ local[..., None]).squeeze(-1) + poses[..., :3]


def inside_bucket(local, geometry: ScoopGeometry, margin: float, top_margin: float):
    """Mask of tool-frame points between the bucket's plates, up to ``top_margin`` above the walls."""
    return (
        (local[..., 0] >= -geometry.length - margin)
        & (local[..., 0] <= margin)
        & (abs(local[..., 1]) <= geometry.width / 2 + margin)
        & (local[..., 2] >= -margin)
        & (local[..., 2] <= geometry.wall_height + top_margin)
    )


def in_scoop(
    points: np.ndarray, pose: np.ndarray, geometry: ScoopGeometry, margin: float = 0.005, top_margin: float | None = None
) -> np.ndarray:
    """Mask of world points inside the bucket (between its plates, up to ``top_margin`` above the walls)."""
    top_margin = margin if top_margin is None else top_margin
    local = to_tool_frame(np.asarray(points, np.float64), np.asarray(pose, dtype=np.float64))
    return inside_bucket(local, geometry, margin, top_margin)


HEAP_MARGIN = 0.03  # m, material heaped this far above the walls still rides with the scoop
HELD_MARGIN = 0.005  # m, tolerance around the plates for what the scoop holds


def held_mask(points: np.ndarray, pose: np.ndarray, geometry: ScoopGeometry) -> np.ndarray:
    """Mask of points the scoop holds at ``pose``: inside it, heap above the walls included."""
    return in_scoop(points, pose, geometry, margin=HELD_MARGIN, top_margin=HEAP_MARGIN)


def carry(points: np.ndarray, from_pose: np.ndarray, to_pose: np.ndarray) -> np.ndarray:
    """Move points rigidly with the tool from one pose to another (transit between motions)."""
    a, b = np.asarray(from_pose, np.float64), np.asarray(to_pose, np.float64)
    return from_tool_frame(to_tool_frame(np.asarray(points, np.float64), a), b)


def rigid_carry(points, pose_now, pose_next, geometry: ScoopGeometry):
    """What the rigid-carry rule predicts for one step: the points the scoop holds at ``pose_now``
    (``held_mask``'s rule) move rigidly with it to ``pose_next``, all others stay.

    points (n, 3), poses (n, 6) or (6,), float64, numpy or torch -> (held (n,) bool, displacement (n, 3)).
    It is both a baseline predictor and the dynamics model's carried-load prior.
    """
    local = to_tool_frame(points, pose_now)
    held = inside_bucket(local, geometry, HELD_MARGIN, HEAP_MARGIN)
    moved = from_tool_frame(local, pose_next) - points
    return held, moved * held[..., None]


@dataclass(frozen=True)
class PlateCollision:
    """The scoop as a solid for terrain particles: its plates' thickness (they lie below / outside
    the surface points, as in the simulator's tool boxes) and the clearance a particle's centre
    keeps from a plate (half a particle: in the simulator's episodes no cube centre comes closer
    than 6 mm to a plate, docs/model.md)."""

    plate_thickness: float = 0.004  # m, SimConfig.plate_thickness
    clearance: float = 0.00625  # m, half the simulator's 1.25 cm cube

    def __post_init__(self) -> None:
        for name in ("plate_thickness", "clearance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"plate collision {name} must be >= 0 m, got {v}")

    def to_dict(self) -> dict:
        return asdict(self)

    def plates(self, geometry: ScoopGeometry) -> list[tuple[int, float, float, tuple]]:
        """Each plate grown by the clearance: (normal axis, solid interval lo, hi along it, and
        ((axis, lo, hi), (axis, lo, hi)) its extent along the other two), tool frame, m."""
        L, W, H, t, c = geometry.length, geometry.width, geometry.wall_height, self.plate_thickness, self.clearance
        across, up = (1, -W / 2 - t - c, W / 2 + t + c), (2, -t - c, H + t / 2 + c)
        along = (0, -L - t - c, c)
        return [
            (2, -t - c, c, (along, across)),  # bottom
            (0, -L - t - c, -L + c, (across, up)),  # back
            (1, W / 2 - c, W / 2 + t + c, (along, up)),  # left
            (1, -W / 2 - t - c, -W / 2 + c, (along, up)),  # right
        ]


PUSH_PAST = 1e-6  # m: how far past a plate's face a pushed point lands


def push_out_of_plates(local, local_before, geometry: ScoopGeometry, collision: PlateCollision):
    """Tool-frame points (n, 3) that end a step inside a plate (grown by the clearance) moved out
    along its normal, to the side they were on before the step (``local_before``, the same points
    in the tool frame before it): a plate is solid, nothing passes through it. numpy or torch.
    """
    out = local.clone() if _torch_tensor(local) else np.array(local, copy=True)
    for axis, lo, hi, extent in collision.plates(geometry):
        inside = (out[:, axis] > lo) & (out[:, axis] < hi)
        for a, elo, ehi in extent:
            inside = inside & (out[:, a] > elo) & (out[:, a] < ehi)
        below = local_before[:, axis] < (lo + hi) / 2
        # just past the face: a point pushed onto another plate's edge must not sit on it, where
        # rounding (e.g. of a scene 100 m up) would decide whether that plate pushes it too
        out[inside & below, axis] = lo - PUSH_PAST
        out[inside & ~below, axis] = hi + PUSH_PAST
    return out
