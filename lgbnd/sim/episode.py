"""One simulated terrain bed in SAPIEN (PhysX CPU) and the episodes run on it.

A *bed* is the unit of work and of determinism: everything in it derives from one
integer seed. ``run_bed(seed, config)``

1. generates a diamond-square surface (``terrain_gen``) with roughness and amplitude
   drawn from the configured ranges,
2. pours ``n_cubes`` randomly oriented cubes loosely (jittered columns whose heights
   follow the surface) into a walled square bed and lets them settle until the whole
   pile falls asleep,
3. checks the settled bed for creep at rest,
4. runs ``episodes_per_bed`` episodes in sequence with a kinematic scoop (exactly
   ``lgbnd.model.tool.ScoopGeometry`` built as thin boxes) following trajectories from
   ``lgbnd.model.trajectory.trajectory_poses``: scoops and pushes (family ``pds``) and dumps
   (family ``dump``), a dump only directly after a scoop that holds material (the
   scoop carries its load to another place, unrecorded, and the dump is recorded).

Physics steps at ``dt`` (0.01 s); the tool follows ``set_kinematic_target`` every
step, linearly interpolated between the 0.1 s poses; particles are recorded every
0.1 s (one frame per trajectory pose). Rebuilding a bed from its seed replays it
bit-identically (SAPIEN CPU, single thread).

SAPIEN is imported lazily so this module can be imported without it.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from lgbnd.sim.terrain_gen import TerrainParams, sample_surface
from lgbnd.model.tool import ScoopGeometry, in_scoop, tool_particles
from lgbnd.model.trajectory import STEP_SECONDS, TrajectoryParams, trajectory_poses
from lgbnd_types import FAMILIES, euler_to_quaternion, particles_to_heightmap, surface_height

GENERATORS = (1, 2)  # generator versions: what an episode's motions are drawn from (MOTIONS_OF_GENERATOR)
DEFAULT_GENERATOR = 2  # what `lgbnd simulate` makes unless told otherwise
FAR_FROM_TOOL = 0.15  # m: cubes this far (in x-y) from everywhere the tool went should not move


class SimConfigError(ValueError):
    """Bad simulation setting; the message names the option."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise SimConfigError(msg)


@dataclass(frozen=True)
class Material:
    """The granular material: equal cubes."""

    cube_size: float = 0.0125  # m, edge length
    density: float = 1500.0  # kg/m^3 of a cube
    static_friction: float = 0.9
    dynamic_friction: float = 0.8
    restitution: float = 0.0

    def validate(self) -> None:
        _check(0.002 <= self.cube_size <= 0.1, f"cube size must be in [0.002, 0.1] m, got {self.cube_size}")
        _check(10.0 <= self.density <= 20000.0, f"cube density must be in [10, 20000] kg/m^3, got {self.density}")
        _check(0.0 <= self.static_friction <= 3.0, f"static friction must be in [0, 3], got {self.static_friction}")
        _check(0.0 <= self.dynamic_friction <= 3.0, f"dynamic friction must be in [0, 3], got {self.dynamic_friction}")
        _check(0.0 <= self.restitution <= 1.0, f"restitution must be in [0, 1], got {self.restitution}")


@dataclass(frozen=True)
class SimConfig:
    """Everything a bed and its episodes derive from, besides the seed. ``SimConfig()`` holds generator 1's
    settings (data made before ``generator`` was recorded read as 1); ``for_generator(n)`` gives version
    ``n``'s."""

    material: Material = field(default_factory=Material)
    scoop: ScoopGeometry = field(default_factory=ScoopGeometry)
    # bed: a square of side ``bed_side`` centred on the origin, walls around it, floor z = 0
    n_cubes: int = 3200
    bed_side: float = 0.40
    bed_wall_height: float = 0.20
    packing: float = 0.55  # bulk packing fraction assumed when allocating cubes to columns
    roughness_range: tuple[float, float] = (0.35, 0.65)
    amplitude_range: tuple[float, float] = (0.005, 0.025)  # m, half of the peak-to-peak relief
    # physics
    dt: float = 0.01
    position_iterations: int = 4
    velocity_iterations: int = 1
    contact_offset: float = 0.002
    sleep_threshold: float = 0.005
    plate_thickness: float = 0.004  # m, tool boxes lie this far below/outside the surface points
    settle_max_seconds: float = 4.0
    rest_check_seconds: float = 0.3
    settle_rounds: int = 1  # wake-and-watch rounds of the creep check
    # after settling, every cube is woken and the bed held until it sleeps again this many times: a freshly
    # poured bed sinks a few mm the first times it wakes, which would otherwise happen in its first episode
    settle_wakes: int = 0
    # episodes
    episodes_per_bed: int = 6
    max_steps: int = 32  # trajectory steps (0.1 s each) per episode at most
    wall_margin: float = 0.03  # m, every tool point stays this far inside the walls
    floor_clearance: float = 0.012  # m, every tool point stays this far above the floor
    n_tracked: int = 3000  # farthest-point-sampled cube centres recorded
    heightmap_resolution: float = 0.01  # m; 0 disables per-frame heightmaps
    p_scoop: float = 0.6  # when not dumping: scoop with this probability, else push
    # a scoop or push starts next to the last scoop or push's entry with this probability, cutting
    # into the ground it dug (as a planner digging a hole does); 0 draws nothing, so beds stay as they were
    p_revisit: float = 0.0
    min_held: int = 8  # cubes in the scoop needed before a dump
    # quality filters
    flung_speed: float = 3.0  # m/s, any cube faster than this between frames
    flung_up_speed: float = 0.8  # m/s upward between frames (falling from a dump is fast but downward)
    creep_disp: float = 0.005  # m, 99th percentile cube displacement over the rest check (bed woken)
    generator: int = 1  # the motions episodes are drawn from (MOTIONS_OF_GENERATOR)

    @classmethod
    def for_generator(cls, generator: int = DEFAULT_GENERATOR, **overrides) -> "SimConfig":
        """Generator ``generator``'s settings, ``overrides`` on top."""
        _check(generator in GENERATORS, f"--generator must be one of {GENERATORS}, got {generator}")
        return cls(**{"generator": generator, **GENERATOR_DEFAULTS[generator], **overrides})

    @property
    def version(self) -> str:
        """The generator's name in every shard's sidecar (``bed.simulator.generator``)."""
        return generator_version(self.generator)

    def validate(self) -> None:
        _check(self.generator in GENERATORS, f"--generator must be one of {GENERATORS}, got {self.generator}")
        self.material.validate()
        _check(20 <= self.n_cubes <= 100000, f"--cubes must be in [20, 100000], got {self.n_cubes}")
        _check(0.15 <= self.bed_side <= 5.0, f"--bed-side must be in [0.15, 5] m, got {self.bed_side}")
        lo, hi = self.roughness_range
        _check(0 < lo <= hi <= 1, f"roughness range must satisfy 0 < low <= high <= 1, got {lo}, {hi}")
        lo, hi = self.amplitude_range
        _check(0 <= lo <= hi <= 0.2, f"amplitude range must satisfy 0 <= low <= high <= 0.2 m, got {lo}, {hi}")
        _check(1e-4 <= self.dt <= 0.05 and abs(round(STEP_SECONDS / self.dt) * self.dt - STEP_SECONDS) < 1e-9,
               f"--dt must divide {STEP_SECONDS} s and be in [1e-4, 0.05], got {self.dt}")
        _check(1 <= self.position_iterations <= 64, f"position iterations must be in [1, 64], got {self.position_iterations}")
        _check(1 <= self.episodes_per_bed <= 100, f"--episodes-per-bed must be in [1, 100], got {self.episodes_per_bed}")
        fewest = MOTIONS_OF_GENERATOR[self.generator].fewest_max_steps
        _check(fewest <= self.max_steps <= 200,
               f"--max-steps must be in [{fewest}, 200] for generator {self.generator} (in fewer steps almost none of "
               f"its pushes fit, and every bed fails), got {self.max_steps}")
        _check(1 <= self.n_tracked, f"--tracked must be positive, got {self.n_tracked}")
        _check(0 <= self.p_scoop <= 1, f"p_scoop must be in [0, 1], got {self.p_scoop}")
        _check(0 <= self.p_revisit <= 1, f"--revisit must be in [0, 1], got {self.p_revisit}")
        _check(0 <= self.settle_wakes <= 20, f"settle wakes must be in [0, 20], got {self.settle_wakes}")
        _check(self.heightmap_resolution >= 0, f"heightmap resolution must be >= 0, got {self.heightmap_resolution}")
        need = 2 * (self.wall_margin + self.scoop.length + 0.02)
        _check(self.bed_side >= need, f"--bed-side {self.bed_side} m is too small for the scoop (needs >= {need:.2f} m)")

    @property
    def substeps(self) -> int:
        return int(round(STEP_SECONDS / self.dt))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SimConfig":
        d = dict(d)
        d["material"] = Material(**d["material"])
        d["scoop"] = ScoopGeometry(**d["scoop"])
        for k in ("roughness_range", "amplitude_range"):
            d[k] = tuple(d[k])
        return cls(**d)


# ----------------------------------------------------------------------------- geometry


def scoop_boxes(scoop: ScoopGeometry, t: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, half size) in the tool frame of the bottom plate, back wall and two side walls.

    The surface points of ``ScoopGeometry`` lie on the inner faces; the boxes extend ``t``
    below the plate and outside the walls.
    """
    L, W, H = scoop.length, scoop.width, scoop.wall_height
    return [
        (np.array([-L / 2, 0.0, -t / 2]), np.array([L / 2, W / 2 + t, t / 2])),  # bottom
        (np.array([-L - t / 2, 0.0, H / 2]), np.array([t / 2, W / 2 + t, H / 2 + t / 2])),  # back
        (np.array([-L / 2, W / 2 + t / 2, H / 2]), np.array([L / 2, t / 2, H / 2 + t / 2])),  # left
        (np.array([-L / 2, -W / 2 - t / 2, H / 2]), np.array([L / 2, t / 2, H / 2 + t / 2])),  # right
    ]


def scoop_hull_points(scoop: ScoopGeometry, t: float) -> np.ndarray:
    """Corners of all scoop boxes (tool frame): the extreme points of the rigid tool."""
    pts = []
    for c, h in scoop_boxes(scoop, t):
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    pts.append(c + h * np.array([sx, sy, sz]))
    return np.array(pts)


def inside_scoop(points: np.ndarray, pose: np.ndarray, scoop: ScoopGeometry) -> np.ndarray:
    """Mask of world points inside the scoop's bucket volume at ``pose`` (up to 2 cm above the walls)."""
    return in_scoop(points, pose, scoop, margin=0.0, top_margin=0.02)


def farthest_point_indices(points: np.ndarray, k: int) -> np.ndarray:
    """Deterministic farthest-point sampling (starting at index 0); sorted indices."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = 0
    d = np.sum((points - points[0]) ** 2, axis=1)
    for i in range(1, k):
        j = int(np.argmax(d))
        chosen[i] = j
        d = np.minimum(d, np.sum((points - points[j]) ** 2, axis=1))
    return np.sort(chosen)


# ----------------------------------------------------------------------------- the scene
def import_sapien():
    """SAPIEN, imported lazily (an optional extra) and without its GPU-renderer warning:
    we build physics-only scenes, so the missing system libvulkan does not matter."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
        import sapien
        import sapien.physx  # noqa: F401
    return sapien



class Bed:
    """A SAPIEN scene: floor, walls, cubes poured from a diamond-square surface, the scoop."""

    def __init__(self, seed: int, cfg: SimConfig):
        sapien = import_sapien()
        px = sapien.physx

        self.sapien = sapien
        self.cfg = cfg
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0xB3D])
        self.rng_episodes = np.random.default_rng([self.seed, 0xE915])
        self.terrain = TerrainParams(
            seed=self.seed,
            roughness=float(rng.uniform(*cfg.roughness_range)),
            amplitude=float(rng.uniform(*cfg.amplitude_range)),
        )
        px.set_scene_config(
            gravity=np.array([0.0, 0.0, -9.81], dtype=np.float32), bounce_threshold=2.0, enable_pcm=True,
            enable_tgs=True, enable_ccd=False, enable_enhanced_determinism=False,
            enable_friction_every_iteration=True, cpu_workers=0,
        )
        px.set_shape_config(contact_offset=cfg.contact_offset, rest_offset=0.0)
        px.set_body_config(
            solver_position_iterations=cfg.position_iterations,
            solver_velocity_iterations=cfg.velocity_iterations,
            sleep_threshold=cfg.sleep_threshold,
        )
        scene = sapien.Scene([px.PhysxCpuSystem()])
        scene.set_timestep(cfg.dt)
        scene.add_ground(0.0, render=False)
        self.scene = scene
        m = cfg.material
        mat = px.PhysxMaterial(m.static_friction, m.dynamic_friction, m.restitution)
        self.physx_material = mat

        # walls: static boxes just outside the bed square
        half, wt, wh = cfg.bed_side / 2, 0.02, cfg.bed_wall_height
        self.walls = []
        for c, h in (
            ((half + wt / 2, 0, wh / 2), (wt / 2, half + wt, wh / 2)),
            ((-half - wt / 2, 0, wh / 2), (wt / 2, half + wt, wh / 2)),
            ((0, half + wt / 2, wh / 2), (half + wt, wt / 2, wh / 2)),
            ((0, -half - wt / 2, wh / 2), (half + wt, wt / 2, wh / 2)),
        ):
            b = scene.create_actor_builder()
            b.add_box_collision(half_size=list(h), material=mat)
            b.set_physx_body_type("static")
            b.set_initial_pose(sapien.Pose(list(c)))
            b.build(name="wall")
            self.walls.append({"centre": list(c), "half_size": list(h)})

        # cubes: loose jittered columns whose heights follow the surface
        s = m.cube_size
        ncell = max(4, int(round(cfg.bed_side / (2.0 * s))))
        cell = cfg.bed_side / ncell
        surf = sample_surface(self.terrain, cfg.bed_side, ncell)  # [iy, ix], zero mean
        area = cfg.bed_side ** 2
        mean_depth = cfg.n_cubes * s ** 3 / (cfg.packing * area)
        self.mean_depth = float(mean_depth)
        depth = np.clip(mean_depth + surf, 0.25 * mean_depth, None)
        share = depth.ravel() / depth.sum() * cfg.n_cubes
        counts = np.floor(share).astype(int)
        rest = cfg.n_cubes - counts.sum()
        counts[np.argsort(-(share - counts), kind="stable")[:rest]] += 1
        pos = []
        spacing_z = 1.5 * s
        for flat, cnt in enumerate(counts):
            iy, ix = divmod(flat, ncell)
            x0 = -half + (ix + 0.5) * cell
            y0 = -half + (iy + 0.5) * cell
            for k in range(cnt):
                pos.append((x0, y0, 0.8 * s + k * spacing_z))
        pos = np.array(pos)
        jit = 0.5 * (cell - 1.75 * s)
        pos[:, :2] += rng.uniform(-jit, jit, size=(len(pos), 2)) if jit > 0 else 0.0
        pos[:, 2] += rng.uniform(0.0, 0.2 * s, size=len(pos))
        quats = rng.normal(size=(len(pos), 4))
        quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        self.cubes = []
        for p, q in zip(pos, quats):
            b = scene.create_actor_builder()
            b.add_box_collision(half_size=[s / 2] * 3, material=mat, density=m.density)
            b.set_physx_body_type("dynamic")
            b.set_initial_pose(sapien.Pose(p.tolist(), q.tolist()))
            a = b.build(name="cube")
            self.cubes.append(a.find_component_by_type(px.PhysxRigidDynamicComponent))

        # the scoop, kinematic, parked high above the bed
        b = scene.create_actor_builder()
        for c, h in scoop_boxes(cfg.scoop, cfg.plate_thickness):
            b.add_box_collision(pose=sapien.Pose(c.tolist()), half_size=h.tolist(), material=mat)
        b.set_physx_body_type("kinematic")
        self.park = np.array([0.0, 0.0, cfg.bed_wall_height + 0.3, 0.0, 0.0, 0.0])
        b.set_initial_pose(self._pose(self.park))
        self.tool = b.build(name="scoop").find_component_by_type(px.PhysxRigidDynamicComponent)
        self.tool_pose = self.park.copy()
        self.hull = scoop_hull_points(cfg.scoop, cfg.plate_thickness)
        self.sim_seconds = 0.0

    # -- low level
    def _pose(self, p: np.ndarray):
        return self.sapien.Pose(np.asarray(p[:3], dtype=np.float64).tolist(), list(euler_to_quaternion(*p[3:6])))

    def positions(self) -> np.ndarray:
        return np.array([c.entity_pose.p for c in self.cubes], dtype=np.float32)

    def step_to(self, target: np.ndarray) -> None:
        """One 0.1 s frame: tool moves linearly from its current pose to ``target``."""
        start = self.tool_pose
        n = self.cfg.substeps
        for j in range(1, n + 1):
            self.tool.set_kinematic_target(self._pose(start + (target - start) * (j / n)))
            self.scene.step()
        self.tool_pose = np.array(target, dtype=np.float64)
        self.sim_seconds += STEP_SECONDS

    def hold(self, frames: int) -> None:
        for _ in range(frames):
            self.step_to(self.tool_pose)

    # -- pour and settle
    def settle(self) -> dict:
        """Step until every cube sleeps (or ``settle_max_seconds``), then measure creep at rest."""
        frames = 0
        max_frames = int(round(self.cfg.settle_max_seconds / STEP_SECONDS))
        while frames < max_frames:
            self.hold(1)
            frames += 1
            if frames >= 5 and all(c.is_sleeping for c in self.cubes):
                break
        settled_asleep = all(c.is_sleeping for c in self.cubes)
        # sleeping bodies cannot creep: wake them all and watch; a pile that fell asleep before it
        # had fully relaxed moves a little, so let it settle again (up to ``settle_rounds`` times)
        check = max(1, int(round(self.cfg.rest_check_seconds / STEP_SECONDS)))
        for rnd in range(self.cfg.settle_rounds):
            for c in self.cubes:
                c.wake_up()
            p0 = self.positions().astype(np.float64)
            self.hold(check)
            p1 = self.positions().astype(np.float64)
            disp = np.linalg.norm(p1 - p0, axis=1)
            if np.percentile(disp, 99) <= self.cfg.creep_disp or rnd == self.cfg.settle_rounds - 1:
                break
            for _ in range(max_frames):
                self.hold(1)
                frames += 1
                if all(c.is_sleeping for c in self.cubes):
                    break
        # the check woke the pile: let it fall asleep again so the first episode starts at rest
        for _ in range(max_frames):
            if all(c.is_sleeping for c in self.cubes):
                break
            self.hold(1)
            frames += 1
        for _ in range(self.cfg.settle_wakes):  # the first wakes' sinking happens here, not in an episode
            for c in self.cubes:
                c.wake_up()
            for k in range(max_frames):
                self.hold(1)
                frames += 1
                if k >= check and all(c.is_sleeping for c in self.cubes):
                    break
        return {
            "settle_seconds": round(frames * STEP_SECONDS, 3),
            "asleep": bool(settled_asleep),
            "settle_rounds": rnd + 1,
            "creep_p99_m": float(np.percentile(disp, 99)),
            "creep_max_m": float(disp.max()),
            "creep": bool(np.percentile(disp, 99) > self.cfg.creep_disp),
            "bed_top_m": float(p1[:, 2].max() + self.cfg.material.cube_size / 2),
            "bed_mean_height_m": float(np.mean(p1[:, 2])),
        }

    # -- terrain queries
    def surface_z(self, pos: np.ndarray, x: float, y: float, radius: float = 0.02) -> float:
        """The top of the cubes under (x, y): the surface rule of the model's inputs
        (``lgbnd_types.surface_height``) on cube centres, plus half a cube; 0 (the floor) where
        none. The radius stays the recorded episodes' 2 cm, so a seed replays the same motion."""
        top = surface_height(pos, x, y, radius)
        return top + self.cfg.material.cube_size / 2 if np.isfinite(top) else 0.0

    def tool_extremes(self, poses: np.ndarray) -> np.ndarray:
        return tool_particles(self.hull, poses).reshape(-1, 3)

    def trajectory_ok(self, poses: np.ndarray) -> bool:
        pts = self.tool_extremes(poses)
        lim = self.cfg.bed_side / 2 - self.cfg.wall_margin
        return bool(
            len(poses) - 1 <= self.cfg.max_steps
            and np.all(np.abs(pts[:, :2]) <= lim)
            and np.all(pts[:, 2] >= self.cfg.floor_clearance)
        )

    # -- unrecorded motion between episodes
    def transit(self, target: np.ndarray, pos: np.ndarray, speed: float = 0.25, rot_speed: float = 1.0) -> None:
        """Rise, travel above the pile, descend onto ``target`` (not recorded)."""
        top = float(pos[:, 2].max()) + self.cfg.material.cube_size

        def clear_z(pose: np.ndarray) -> float:
            low = self.tool_extremes(pose[None])[:, 2].min() - pose[2]
            return top + 0.03 - low

        cur = self.tool_pose.copy()
        up = cur.copy()
        up[2] = max(cur[2], clear_z(cur))
        across = np.array(target, dtype=np.float64)
        across[2] = max(up[2], clear_z(across))
        up[2] = across[2] = max(up[2], across[2])
        for a, b in ((cur, up), (up, across), (across, np.asarray(target, dtype=np.float64))):
            dist = float(np.linalg.norm(b[:3] - a[:3]))
            ang = float(np.max(np.abs(b[3:] - a[3:])))
            n = max(1, int(math.ceil(max(dist / (speed * STEP_SECONDS), ang / (rot_speed * STEP_SECONDS)))))
            for j in range(1, n + 1):
                self.step_to(a + (b - a) * (j / n))

    def record(self, poses: np.ndarray, tracked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Follow ``poses`` (first = current pose); return tracked positions (T+1, N, 3) and all-cube final positions."""
        frames = [self.positions()]
        for p in poses[1:]:
            self.step_to(p)
            frames.append(self.positions())
        allpos = np.stack(frames)
        return allpos[:, tracked], allpos


# ----------------------------------------------------------------------------- sampling


@dataclass(frozen=True)
class MotionRanges:
    """The motions one generator version samples: scoops (curl = attack + ``curl_over_attack``, at most the
    family's 1.6 rad), pushes (curl 0) and dumps (from ``dump_height`` above the surface; pitches: the
    carry pitch the scoop ends with, then poured to up to 1.6 rad)."""

    scoop: dict[str, tuple[float, float]]  # depth, attack, drag_length, drag_dz, lift
    curl_over_attack: tuple[float, float]
    push: dict[str, tuple[float, float]]
    dump_height: tuple[float, float]
    # the smallest --max-steps that works: about 5% of the pushes drawn fit in it (measured), so an episode's
    # 200 draws find one all but once in 10^4; at 8 steps 0.1% (generator 1) or 0.04% (2) fit and every bed fails
    fewest_max_steps: int

    def box(self) -> dict[str, dict[str, tuple[float, float]]]:
        """Per trajectory family, the box of parameter values the episodes span (scoops and pushes together
        for ``pds``): where a model trained on them is interpolating. Parameters not named (entry point,
        yaw, the dump's pitches) span their whole range. Training records it in the checkpoint
        (``LGBND.trained_motions``), where the planner reads it."""
        pds = {k: (min(self.scoop[k][0], self.push[k][0]), max(self.scoop[k][1], self.push[k][1])) for k in self.scoop}
        pds["curl"] = (0.0, min(CURL_MAX, self.scoop["attack"][1] + self.curl_over_attack[1]))
        return {"pds": pds, "dump": {"height": self.dump_height}}


CURL_MAX = 1.6  # rad, the pds family's largest curl
MOTIONS_OF_GENERATOR = {
    # gentle scoops and pushes: under 1% of the planners' parameter box (issue 31)
    1: MotionRanges(
        scoop={"depth": (0.02, 0.045), "attack": (0.1, 0.5), "drag_length": (0.04, 0.11), "drag_dz": (-0.01, 0.01),
               "lift": (0.02, 0.04)},
        curl_over_attack=(0.25, 0.6),
        push={"depth": (0.008, 0.03), "attack": (0.0, 0.3), "drag_length": (0.04, 0.20), "drag_dz": (-0.01, 0.01),
              "lift": (0.0, 0.03)},
        dump_height=(0.05, 0.12), fewest_max_steps=10),
    # the motions that dig: the planners' whole pds box but for drags under 4 cm (deep, long drags that
    # fill the scoop, full curls, lifts that clear the terrain) and dumps from up to 25 cm
    2: MotionRanges(
        scoop={"depth": (0.01, 0.08), "attack": (0.0, 0.8), "drag_length": (0.04, 0.30), "drag_dz": (-0.04, 0.04),
               "lift": (0.0, 0.15)},
        curl_over_attack=(0.2, 1.6),
        push={"depth": (0.005, 0.06), "attack": (0.0, 0.5), "drag_length": (0.04, 0.30), "drag_dz": (-0.04, 0.04),
              "lift": (0.0, 0.08)},
        dump_height=(0.03, 0.25), fewest_max_steps=14),
}
# what else differs from SimConfig()'s (generator 1's) settings: generator 2's motions take up to 9.5 s; half
# its scoops and pushes cut into the last one's ground (the states digging makes); more scoops than
# pushes; and a bed is woken 6 times after settling, so its first episode does not creep (3 beds: 20-33 far
# cubes moved > 5 mm in it without, 0-3 with)
GENERATOR_DEFAULTS = {
    1: {},
    2: {"max_steps": 100, "episodes_per_bed": 8, "p_revisit": 0.5, "p_scoop": 0.7, "settle_rounds": 4,
        "settle_max_seconds": 6.0, "settle_wakes": 6},
}


def generator_version(generator: int) -> str:
    return f"lgbnd-sim/{generator}"


def generator_motions(version: str | int) -> dict[str, dict[str, tuple[float, float]]] | None:
    """The motion box of a generator (its number or its name, ``lgbnd-sim/N``); None for an unknown one."""
    number = version if isinstance(version, int) else (
        int(version.rpartition("/")[2]) if version.startswith("lgbnd-sim/") and version.rpartition("/")[2].isdigit() else None)
    return MOTIONS_OF_GENERATOR[number].box() if number in MOTIONS_OF_GENERATOR else None


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


REVISIT_OFFSET = 0.04  # m, a revisiting entry point lies within this of the last cut's, per axis
REVISIT_YAW = 0.75  # rad, and its heading within this of that cut's
STEP_LIMIT = "more steps than --max-steps"  # the reason ``propose`` counts for a draw too long for the episode


def propose(mode: str, rng: np.random.Generator, bed: Bed, pos: np.ndarray, carry_pitch: float = 0.0,
            avoid_xy: np.ndarray | None = None, near: tuple[float, float, float] | None = None,
            tries: int = 200, rejected: dict[str, int] | None = None) -> tuple[TrajectoryParams, np.ndarray, float] | None:
    """Sample parameters for ``mode`` (scoop / push / dump) whose whole motion stays in the bed.

    ``near`` (x, y, yaw of an earlier scoop or push's entry) keeps a scoop or push's entry point and heading
    close to it. Returns (params, poses, surface_z) or None when no valid sample was found. ``rejected``, if
    given, counts the draws refused by reason, so a failure can name its cause; counting draws
    no random number.
    """
    rejected = {} if rejected is None else rejected

    def refuse(reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    cfg = bed.cfg
    ranges = MOTIONS_OF_GENERATOR[cfg.generator]
    lim = cfg.bed_side / 2 - cfg.wall_margin
    for _ in range(tries):
        x, y = 0.0, 0.0  # placed below, once the footprint of the motion is known
        if near is not None:
            yaw = float(np.angle(np.exp(1j * (near[2] + _uniform(rng, -REVISIT_YAW, REVISIT_YAW)))))  # in (-pi, pi]
        else:
            yaw = _uniform(rng, -math.pi, math.pi)
        if mode == "dump":
            pre = float(np.clip(carry_pitch, -1.6, 0.0))
            post_hi = min(1.6, pre + (cfg.max_steps - 6) * 0.04)
            values = dict(x=x, y=y, height=_uniform(rng, *ranges.dump_height), yaw=yaw, pre_pitch=pre,
                          post_pitch=_uniform(rng, min(0.6, post_hi), post_hi))
            params = TrajectoryParams.from_dict("dump", values)
        else:
            if mode == "scoop":
                r = ranges.scoop
                attack = _uniform(rng, *r["attack"])
                lo, hi = (min(CURL_MAX, attack + c) for c in ranges.curl_over_attack)
                values = dict(x=x, y=y, yaw=yaw, depth=_uniform(rng, *r["depth"]), attack=attack,
                              drag_length=_uniform(rng, *r["drag_length"]), drag_dz=_uniform(rng, *r["drag_dz"]),
                              curl=_uniform(rng, lo, hi), lift=_uniform(rng, *r["lift"]))
            else:  # push
                r = ranges.push
                values = dict(x=x, y=y, yaw=yaw, depth=_uniform(rng, *r["depth"]), attack=_uniform(rng, *r["attack"]),
                              drag_length=_uniform(rng, *r["drag_length"]), drag_dz=_uniform(rng, *r["drag_dz"]),
                              curl=0.0, lift=_uniform(rng, *r["lift"]))
            params = TrajectoryParams.from_dict("pds", values)
        # footprint of the whole motion relative to the entry point, then an entry point that keeps it in the bed
        relative = trajectory_poses(params, 0.0)
        foot = bed.tool_extremes(relative)[:, :2]
        # a draw refused for several reasons counts once, for its steps first (they depend on nothing else);
        # the draw goes on to its entry point either way, so the random numbers drawn stay as they were
        too_long = len(relative) - 1 > cfg.max_steps
        lo, hi = -lim - foot.min(axis=0), lim - foot.max(axis=0)
        if np.any(lo > hi):
            refuse(STEP_LIMIT if too_long else "wider than the bed")
            continue
        if near is not None:
            x, y = (float(near[i] + rng.uniform(-REVISIT_OFFSET, REVISIT_OFFSET)) for i in range(2))
            if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
                refuse(STEP_LIMIT if too_long else "off the bed next to the last cut")
                continue
        else:
            x, y = (float(v) for v in rng.uniform(lo, hi))
        if mode == "dump" and avoid_xy is not None and math.hypot(x - avoid_xy[0], y - avoid_xy[1]) < 0.10:
            refuse(STEP_LIMIT if too_long else "where the load came from")
            continue
        values["x"], values["y"] = x, y
        params = TrajectoryParams.from_dict(params.family, values)
        sz = bed.surface_z(pos, x, y)
        poses = trajectory_poses(params, sz)
        if bed.trajectory_ok(poses):
            return params, poses, sz
        refuse(STEP_LIMIT if too_long else "into the walls or the floor")
    return None


def no_motion_message(seed: int, mode: str, rejected: dict[str, int], cfg: SimConfig) -> str:
    """Why a bed found no ``mode`` motion, from ``propose``'s counts: the step limit, or a bed too small or
    too thin for the scoop."""
    total = sum(rejected.values())
    counts = ", ".join(f"{n} {reason}" for reason, n in sorted(rejected.items(), key=lambda kv: -kv[1]))
    if rejected.get(STEP_LIMIT, 0) * 2 > total:
        advice = (f"the step limit is the cause: --max-steps {cfg.max_steps} is too few for generator "
                  f"{cfg.generator}'s motions; raise it")
    else:
        advice = "the bed is too small or too thin for the scoop: raise --bed-side or --cubes"
    return f"bed {seed}: no valid {mode} trajectory found in {total} draws ({counts}); {advice}"


# ----------------------------------------------------------------------------- one bed


def _episode_quality(frames_all: np.ndarray, cfg: SimConfig, swept: np.ndarray | None = None) -> dict:
    vel = np.diff(frames_all.astype(np.float64), axis=0) / STEP_SECONDS
    speed = np.linalg.norm(vel, axis=2)
    up = vel[..., 2]
    last = frames_all[-1]
    half = cfg.bed_side / 2 + cfg.material.cube_size
    lost = (np.abs(last[:, 0]) > half) | (np.abs(last[:, 1]) > half) | (last[:, 2] < -cfg.material.cube_size)
    lost |= ~np.isfinite(last).all(axis=1)
    n_flung = int(np.sum(((speed > cfg.flung_speed) | (up > cfg.flung_up_speed)).any(axis=0)))
    disp = np.linalg.norm(frames_all[-1].astype(np.float64) - frames_all[0], axis=1)
    far_moved, n_far = 0, 0
    if swept is not None:
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(swept[:, :2]).query(frames_all[0][:, :2].astype(np.float64))
        far = dist > FAR_FROM_TOOL
        n_far = int(far.sum())
        far_moved = int(np.sum(disp[far] > 0.005))
    return {
        "n_far_from_tool": n_far,
        "n_far_moved_5mm": far_moved,
        "max_speed": float(speed.max()) if speed.size else 0.0,
        "max_up_speed": float(up.max()) if up.size else 0.0,
        "n_flung": n_flung,
        "n_lost": int(lost.sum()),
        "n_moved_1cm": int(np.sum(disp > 0.01)),
    }


def describe_bed(bed: Bed, rest: dict) -> dict:
    """A settled bed's record in its shard's sidecar: seed, terrain, walls, how it settled, the simulator."""
    return {
        "seed": bed.seed,
        "terrain": bed.terrain.to_dict(),
        "mean_depth_target_m": bed.mean_depth,
        "walls": bed.walls,
        "rest": rest,
        "n_cubes": bed.cfg.n_cubes,
        "simulator": {"sapien": import_sapien().__version__, "generator": bed.cfg.version, "physx_system": "cpu"},
    }


def record_episode(bed: Bed, rest: dict, index: int, mode: str, params: TrajectoryParams | None, poses: np.ndarray,
                   surface_z: float, **stats) -> dict:
    """Follow ``poses`` (the first is the tool's pose now) and return the episode as a shard holds it: the
    tracked cubes' positions per frame, the tool poses, per-frame heightmaps, the quality filters' verdict.
    ``params`` None (a path that no family parameters describe) records NaN parameters."""
    cfg = bed.cfg
    start_all = bed.positions()
    tracked = farthest_point_indices(start_all.astype(np.float64), min(cfg.n_tracked, cfg.n_cubes))
    traj_pos, frames_all = bed.record(poses, tracked)
    swept = np.concatenate([bed.tool_extremes(poses), tool_particles(cfg.scoop.surface_points(), poses).reshape(-1, 3)])
    q = _episode_quality(frames_all, cfg, swept)
    hm = None
    if cfg.heightmap_resolution > 0:
        res = cfg.heightmap_resolution
        nx = int(round(cfg.bed_side / res))
        o = (-cfg.bed_side / 2, -cfg.bed_side / 2)
        hm = np.stack([particles_to_heightmap(f, res, o, (nx, nx)).data for f in frames_all])
    reasons = []
    if q["n_flung"]:
        reasons.append("flung")
    if q["n_lost"]:
        reasons.append("lost")
    if rest["creep"] or q["n_far_moved_5mm"] > max(2, 0.01 * q["n_far_from_tool"]):
        reasons.append("creep")
    held = int(inside_scoop(frames_all[-1].astype(np.float64), poses[-1], cfg.scoop).sum())
    family = params.family if params is not None else ("dump" if mode == "dump" else "pds")
    return {
        "index": index,
        "mode": mode,
        "family": family,
        "params": params.as_dict() if params is not None else None,
        "params_values": (np.array(params.values, dtype=np.float64) if params is not None
                          else np.full(len(FAMILIES[family]), np.nan)),
        "surface_z": surface_z,
        "positions": traj_pos.astype(np.float32),
        "tool_poses": poses.astype(np.float64),
        "tracked_idx": tracked.astype(np.int32),
        "heightmaps": hm,
        "stats": {**q, "held_after": held, **stats, "n_frames": int(len(poses)), "ok": not reasons, "reasons": reasons},
    }


def run_bed(seed: int, cfg: SimConfig) -> tuple[dict, list[dict]]:
    """Simulate one bed. Returns (bed_info, episodes); each episode dict holds arrays and stats."""
    cfg.validate()
    t_start = time.perf_counter()
    bed = Bed(seed, cfg)
    rest = bed.settle()
    t_settled = time.perf_counter()
    bed_info = {**describe_bed(bed, rest), "settle_wall_s": round(t_settled - t_start, 3)}
    rng = bed.rng_episodes
    episodes: list[dict] = []
    held = 0
    carry_pitch = 0.0
    last_xy = None
    last_cut = None  # (x, y, yaw) of the last scoop or push's entry
    for k in range(cfg.episodes_per_bed):
        t0 = time.perf_counter()
        pos = bed.positions()
        if held >= cfg.min_held:
            mode = "dump"
        else:
            mode = "scoop" if rng.uniform() < cfg.p_scoop else "push"
        near = None
        if mode != "dump" and cfg.p_revisit > 0 and last_cut is not None and rng.uniform() < cfg.p_revisit:
            near = last_cut
        rejected: dict[str, int] = {}  # why the last search refused its draws, to name the cause if all fail
        prop = propose(mode, rng, bed, pos, carry_pitch=carry_pitch, avoid_xy=last_xy, near=near, rejected=rejected)
        if prop is None and near is not None:  # no valid motion next to that cut: anywhere
            near, rejected = None, {}
            prop = propose(mode, rng, bed, pos, carry_pitch=carry_pitch, avoid_xy=last_xy, rejected=rejected)
        if prop is None and mode != "push":  # e.g. a shallow spot: fall back to a push
            mode, rejected = "push", {}
            prop = propose(mode, rng, bed, pos, rejected=rejected)
        if prop is None:
            raise RuntimeError(no_motion_message(seed, mode, rejected, cfg))
        params, poses, sz = prop
        bed.transit(poses[0], pos)
        bed.hold(3)  # let carried or disturbed material come to rest before recording
        episode = record_episode(bed, rest, k, mode, params, poses, sz, revisit=near is not None)
        episode["stats"]["wall_s"] = round(time.perf_counter() - t0, 3)
        episodes.append(episode)
        held = episode["stats"]["held_after"]
        carry_pitch = float(poses[-1][4])
        last_xy = poses[-1][:2].copy()
        if mode != "dump":
            last_cut = (params["x"], params["y"], params["yaw"])
    bed_info["wall_s"] = round(time.perf_counter() - t_start, 3)
    bed_info["sim_seconds"] = round(bed.sim_seconds, 3)
    return bed_info, episodes
