"""A second material, end to end: SAPIEN beds of another material, filmed by a simulated depth camera
into ROS 2 MCAP recordings, imported with ``lgbnd data import``, and the default model fine-tuned on
them (Chamfer + EMD, no correspondences) against a GNN trained from scratch on the same recordings.

One command; every step is skipped when its output exists, so rerunning it resumes:

1. ``lgbnd simulate --generator 1`` of the second material (``--friction``, ``--cube-size``; by default
   friction 0.3 against the default 0.9 and 1.5 cm cubes against 1.25 cm, with ``--cubes`` scaled so
   the beds are as deep as the default's), training and held-out beds in separate folders;
2. each kept episode rendered as a ROS 2 MCAP file written by the MCAP project's ROS 2 writer
   (``mcap_ros2.writer``): a depth camera fixed on the robot's base looking down at the bed at an angle
   sees the cubes (spheres of half the cube edge) and the scoop's plates through a z-buffer on its
   pixel grid, so hidden surfaces are absent; each return is kept with probability ``--keep`` and
   jittered along its ray by ``--depth-noise``; organised ``sensor_msgs/PointCloud2`` in the camera's
   optical frame (NaN where no return) at ``--cloud-hz``; ``/tf_static`` world -> base_link ->
   camera, ``/tf`` base_link -> scoop_link at ``--tf-hz`` (scoop_link sits on the back plate, so the
   import needs ``--tool-offset``, as with a real URDF);
3. ``lgbnd data import`` of each recording (a refused one, e.g. a dump that never touches the bed, is
   noted with the importer's line and left out); the training folder takes recordings until
   ``--finetune-episodes`` (40) imported episodes;
4. ``lgbnd train finetune`` of ``models/DEFAULT``'s checkpoint on the imported training episodes, and the
   same command, data and steps from that checkpoint with its GNN re-initialised (``--seed``; the
   proposer, normalisers and particle density stay the base's, since finetune trains the GNN only);
5. ``lgbnd eval --episodes`` of base, fine-tuned and scratch on the held-out simulated episodes (whole
   episodes from their first frame: heightmap L1 against the simulator, next to no motion and rigid
   carry), and the held-out recordings' Chamfer / EMD that ``lgbnd train finetune --eval-data`` prints
   (with "nothing moves"); ``results.json``, ``RESULTS.md`` and ``finetune.png`` in ``--out``.

The demonstration (the defaults):

    python bench/material_finetune.py --out runs/material

CPU time of the defaults, one core, from a run at full bed size (1 bed, 6 steps) on a shared AMD EPYC:
simulation about 13 s per episode of 1,850 cubes with settling (90 episodes, about 20 min; low friction
makes some beds creep, which the simulator's filter drops, hence 60 training episodes for 40); rendering
about 1 s and 3.7 MB per episode; importing a few seconds per recording (about 5 min); fine-tuning and
scratch 2 x 2,000 steps of batch 4 at 0.3-0.5 s a step (about 30 min); evaluation a few minutes: about
1 h in all (``--workers 2`` halves the simulation only). Measured in full: 55 min (docs/your-robot-data.md).

A smoke run (a minute or two):

    python bench/material_finetune.py --out /tmp/material-smoke --train-episodes 4 --heldout-episodes 2 \\
        --episodes-per-bed 2 --cubes 400 --bed-side 0.26 --max-steps 12 --steps 2 --max-windows 4
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

PROG = "material_finetune"
ROOT = Path(__file__).resolve().parent.parent
STEP = 0.1  # s, the simulator's frame and the model's step
T0 = 1_700_000_000.0  # s, recordings stamped on an absolute clock, as a robot's are
TRAIN_SEED_OFFSET = 500_000  # beds apart from the default material's (training seeds from 0)
HELDOUT_SEED_OFFSET = 1_500_000  # held out, and apart from the default material's held-out seeds (1,000,000)

CLOUD_TOPIC = "/camera/depth/points"
CAMERA_FRAME = "camera_depth_optical_frame"
TOOL_FRAME = "scoop_link"
WORLD_FRAME = "world"

class DemoError(Exception):
    """A problem the run cannot go past; the message is one line."""


# -- the depth camera ----------------------------------------------------------------------------
@dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera at ``eye`` looking at ``target`` (world frame, z up), ROS optical axes:
    x right, y down, z forward."""

    eye: tuple[float, float, float] = (-0.50, -0.20, 0.55)
    target: tuple[float, float, float] = (0.0, 0.0, 0.05)
    width: int = 240
    height: int = 180
    focal_px: float = 230.0

    def world_from_camera(self) -> np.ndarray:
        """4 x 4: points in the optical frame -> world."""
        eye, target = np.asarray(self.eye, float), np.asarray(self.target, float)
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        if np.linalg.norm(right) < 1e-6:
            raise DemoError("the camera looks straight up or down; give it a tilt (--camera-eye)")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        out = np.eye(4)
        out[:3, :3] = np.stack([right, down, forward], 1)
        out[:3, 3] = eye
        return out

    def rays(self) -> np.ndarray:
        """(height, width, 3) each pixel centre's ray in the optical frame, scaled to z = 1."""
        u = (np.arange(self.width) + 0.5 - self.width / 2) / self.focal_px
        v = (np.arange(self.height) + 0.5 - self.height / 2) / self.focal_px
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], -1)


def depth_image(camera: DepthCamera, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(height, width) depth (m along the optical axis, inf where nothing) of the nearest of the spheres
    ``centres`` (n, 3, optical frame) of ``radii`` (n,) hit by each pixel's ray: a z-buffer, so whatever
    lies behind a nearer sphere on a ray is hidden."""
    depth = np.full(camera.height * camera.width, np.inf)
    front = centres[:, 2] > radii + 0.01
    c, r = centres[front], radii[front]
    if not len(c):
        return depth.reshape(camera.height, camera.width)
    f = camera.focal_px
    u = f * c[:, 0] / c[:, 2] + camera.width / 2
    v = f * c[:, 1] / c[:, 2] + camera.height / 2
    reach = np.ceil(f * r / (c[:, 2] - r)).astype(int) + 1  # pixels a sphere can cover around its centre
    span = int(reach.max())
    du, dv = np.meshgrid(np.arange(-span, span + 1), np.arange(-span, span + 1))
    du, dv = du.ravel(), dv.ravel()
    pu = np.floor(u).astype(int)[:, None] + du[None]
    pv = np.floor(v).astype(int)[:, None] + dv[None]
    ok = ((np.abs(du)[None] <= reach[:, None]) & (np.abs(dv)[None] <= reach[:, None])
          & (pu >= 0) & (pu < camera.width) & (pv >= 0) & (pv < camera.height))
    which = np.broadcast_to(np.arange(len(c))[:, None], ok.shape)[ok]
    pu, pv = pu[ok], pv[ok]
    ray = np.stack([(pu + 0.5 - camera.width / 2) / f, (pv + 0.5 - camera.height / 2) / f, np.ones(len(pu))], 1)
    cc = c[which]
    # the ray t * ray meets the sphere |p - c| = r at a t^2 - 2 b t + k = 0; the nearer root is the surface seen
    a = (ray * ray).sum(1)
    b = (ray * cc).sum(1)
    k = (cc * cc).sum(1) - r[which] ** 2
    disc = b * b - a * k
    hit = disc >= 0
    t = (b[hit] - np.sqrt(disc[hit])) / a[hit]
    np.minimum.at(depth, pv[hit] * camera.width + pu[hit], t)
    return depth.reshape(camera.height, camera.width)


def sensor_cloud(camera: DepthCamera, depth: np.ndarray, rng: np.random.Generator, keep: float,
                 noise: float) -> np.ndarray:
    """(height, width, 3) float32 organised cloud in the optical frame: each pixel with a return kept with
    probability ``keep`` and moved along its ray by Gaussian ``noise`` (m); NaN elsewhere."""
    seen = np.isfinite(depth) & (rng.random(depth.shape) < keep)
    z = np.where(seen, depth + rng.normal(0.0, noise, depth.shape), np.nan)
    return (camera.rays() * z[..., None]).astype(np.float32)


# -- an episode as a recording -------------------------------------------------------------------
@dataclass(frozen=True)
class RecordingSettings:
    cloud_hz: float = 15.0
    tf_hz: float = 50.0
    keep: float = 0.7  # share of the camera's returns in each cloud
    depth_noise: float = 0.002  # m, along the ray
    stamp_jitter: float = 0.002  # s, clouds are stamped up to this far off their nominal time, as a driver's are
    base_link: tuple[float, ...] = (-0.45, 0.0, 0.0, 0.0, 0.0, 0.0)  # world <- base_link, [x, y, z, yaw, pitch, roll]


def _interpolate(frames: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Values of per-frame arrays (T+1, ...) at ``times`` (s), linearly between the 0.1 s frames."""
    f = np.clip(np.asarray(times) / STEP, 0.0, len(frames) - 1)
    i = np.minimum(np.floor(f).astype(int), len(frames) - 2) if len(frames) > 1 else np.zeros(len(f), int)
    j = np.minimum(i + 1, len(frames) - 1)
    w = (f - i).reshape((-1,) + (1,) * (frames.ndim - 1))
    return frames[i] * (1 - w) + frames[j] * w


def _transform(stamp: float, parent: str, child: str, matrix: np.ndarray) -> dict:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    return {"header": _header(stamp, parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", matrix[:3, 3].tolist())),
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}}


def _header(stamp: float, frame: str) -> dict:
    sec = int(math.floor(stamp))
    return {"stamp": {"sec": sec, "nanosec": min(999_999_999, int(round((stamp - sec) * 1e9)))}, "frame_id": frame}


def write_episode_recording(path: Path, positions: np.ndarray, tool_poses: np.ndarray, cube_size: float,
                            camera: DepthCamera, settings: RecordingSettings, seed: int) -> dict:
    """Film one simulated episode (``positions`` (T+1, N, 3) cube centres, ``tool_poses`` (T+1, 6) of the
    scoop tip, both every 0.1 s) with ``camera`` and write it as a ROS 2 MCAP file; returns counts."""
    from mcap_ros2.writer import Writer

    from lgbnd.learn.recordings import POINTCLOUD2_MSGDEF, TFMESSAGE_MSGDEF, invert, pose_matrix
    from lgbnd.model.tool import ScoopGeometry, tool_particles

    rng = np.random.default_rng(seed)
    poses = np.array(tool_poses, np.float64)
    poses[:, 3:] = np.unwrap(poses[:, 3:], axis=0)
    scoop = ScoopGeometry()
    # the plates as the camera sees them: spheres close enough to close the surface, inside the 5 mm the
    # import removes around a plate
    plate_points = replace(scoop, spacing=0.004).surface_points()
    tip_in_link = pose_matrix([scoop.length, 0.0, 0.0, 0.0, 0.0, 0.0])  # scoop_link sits on the back plate
    world_base = pose_matrix(settings.base_link)
    world_camera = camera.world_from_camera()
    camera_world = invert(world_camera)
    duration = STEP * (len(poses) - 1)
    tf_times = np.arange(int(math.floor(duration * settings.tf_hz + 1e-9)) + 1) / settings.tf_hz
    nominal = np.arange(int(math.floor(duration * settings.cloud_hz + 1e-9)) + 1) / settings.cloud_hz
    jitter = rng.uniform(-settings.stamp_jitter, settings.stamp_jitter, len(nominal))
    jitter[0] = 0.0  # the first cloud opens the recording, on a frame of the simulator
    cloud_times = np.clip(nominal + jitter, 0.0, duration)
    events = sorted([(t, 1, i) for i, t in enumerate(tf_times)] + [(t, 2, i) for i, t in enumerate(cloud_times)])
    points_seen = []
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    ns = lambda t: int(round((T0 + t) * 1e9))  # noqa: E731
    with open(partial, "wb") as f:
        writer = Writer(f)
        cloud_schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        tf_schema = writer.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        static = [_transform(T0, WORLD_FRAME, "base_link", world_base),
                  _transform(T0, "base_link", CAMERA_FRAME, invert(world_base) @ world_camera)]
        writer.write_message("/tf_static", tf_schema, {"transforms": static}, log_time=ns(0.0), publish_time=ns(0.0))
        link_poses = pose_matrix(_interpolate(poses, tf_times)) @ invert(tip_in_link)
        for t, kind, i in events:
            if kind == 1:
                msg = {"transforms": [_transform(T0 + t, "base_link", TOOL_FRAME, invert(world_base) @ link_poses[i])]}
                writer.write_message("/tf", tf_schema, msg, log_time=ns(t), publish_time=ns(t))
                continue
            cubes = _interpolate(positions.astype(np.float64), [t])[0]
            plates = tool_particles(plate_points, _interpolate(poses, [t])[0])
            world = np.concatenate([cubes, plates])
            radii = np.concatenate([np.full(len(cubes), cube_size / 2), np.full(len(plates), 0.003)])
            local = world @ camera_world[:3, :3].T + camera_world[:3, 3]
            cloud = sensor_cloud(camera, depth_image(camera, local, radii), rng, settings.keep, settings.depth_noise)
            points_seen.append(int(np.isfinite(cloud[..., 2]).sum()))
            msg = {"header": _header(T0 + t, CAMERA_FRAME), "height": camera.height, "width": camera.width,
                   "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
                   "is_bigendian": False, "point_step": 12, "row_step": 12 * camera.width,
                   "data": cloud.astype("<f4").tobytes(), "is_dense": False}
            writer.write_message(CLOUD_TOPIC, cloud_schema, msg, log_time=ns(t), publish_time=ns(t))
        writer.finish()
    os.replace(partial, path)  # a file that exists is whole, so a resumed run skips it
    return {"clouds": len(cloud_times), "transforms": len(tf_times), "median_points": float(np.median(points_seen))}


def import_command(recording: Path, out: Path) -> list[str]:
    """The ``lgbnd data import`` of a recording this script writes."""
    from lgbnd.model.tool import ScoopGeometry

    return [sys.executable, "-m", "lgbnd.cli", "data", "import", str(recording), "--cloud-topic", CLOUD_TOPIC,
            "--tool-frame", TOOL_FRAME, "--world-frame", WORLD_FRAME, "--tool-offset",
            f"{ScoopGeometry().length:g},0,0,0,0,0", "--out", str(out)]


# -- the steps -----------------------------------------------------------------------------------
def _say(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def _run(cmd: list[str], what: str) -> None:
    _say(f"{what}: {' '.join(cmd[2:] if cmd[:2] == [sys.executable, '-m'] else cmd)}")
    code = subprocess.run(cmd, env=_env()).returncode
    if code != 0:
        raise DemoError(f"{what} failed (exit {code}); fix what it printed and rerun this command to resume")


def _env() -> dict:
    # one thread each: on a shared machine processes parallelise and threads do not
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}


def _lgbnd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lgbnd.cli", *args]


def simulate(args, split: str) -> Path:
    out = args.out / "sim" / split
    episodes = args.train_episodes if split == "train" else args.heldout_episodes
    manifest = out / "manifest.json"
    if manifest.exists() and json.loads(manifest.read_text())["totals"]["episodes"] >= episodes:
        _say(f"simulate {split}: {out} is done")
        return out
    offset = TRAIN_SEED_OFFSET if split == "train" else HELDOUT_SEED_OFFSET
    _run(_lgbnd("simulate", "--generator", "1", "--split", split, "--seed-offset", str(offset), "--out", str(out),
                "--episodes", str(episodes), "--episodes-per-bed", str(args.episodes_per_bed),
                "--friction", f"{args.friction:g}", "--cube-size", f"{args.cube_size:g}", "--cubes", str(args.cubes),
                "--tracked", str(args.cubes), "--bed-side", f"{args.bed_side:g}", "--max-steps", str(args.max_steps),
                "--workers", str(args.workers), "--no-progress"), f"simulate {split}")
    return out


def render(args, split: str, sim: Path) -> list[Path]:
    """One recording per kept episode (the simulator's quality filters decide), in episode order."""
    from lgbnd.sim.dataset import WindowReader

    folder = args.out / "recordings" / split
    cube_size = json.loads((sim / "dataset.json").read_text())["config"]["material"]["cube_size"]
    made, written = [], 0
    for k, (meta, arrays) in enumerate(WindowReader(sim).episodes()):
        path = folder / f"{meta['id']}.mcap"
        if not path.exists():
            write_episode_recording(path, arrays["positions"], arrays["tool_poses"], cube_size, args.camera,
                                    args.recording, seed=hash_seed(meta["id"]))
            written += 1
        made.append(path)
    _say(f"render {split}: {len(made)} recordings in {folder} ({written} written now)")
    return made


def hash_seed(name: str) -> int:
    """A seed from an episode id that does not change between runs (Python's hash() does)."""
    import zlib

    return zlib.crc32(name.encode())


def import_recordings(args, split: str, recordings: list[Path], limit: int | None) -> Path:
    """``lgbnd data import`` of each recording into a folder of its own under one parent, until ``limit``
    imported episodes; a refused recording's line is kept next to it and not retried."""
    parent = args.out / "observed" / split
    total, refused = 0, 0
    for rec in recordings:
        out, note = parent / rec.stem, rec.with_suffix(".refused")
        if note.exists():
            refused += 1
            continue
        if not (out / "manifest.json").exists():
            if limit is not None and total >= limit:
                break
            result = subprocess.run(import_command(rec, out), env=_env(), capture_output=True, text=True)
            if result.returncode == 2:  # the importer's one line naming why (no contact: a dump in the air)
                note.write_text(result.stderr.strip() + "\n")
                refused += 1
                continue
            if result.returncode != 0:
                raise DemoError(f"lgbnd data import {rec} failed (exit {result.returncode}): "
                                f"{(result.stderr.strip().splitlines() or ['no output'])[-1]}")
        episodes = json.loads((out / "manifest.json").read_text())["totals"]["episodes"]
        if limit is not None and total + episodes > limit:
            import shutil

            shutil.rmtree(out)  # it would take the training set past the limit
            break
        total += episodes
    _say(f"import {split}: {total} episodes in {parent} ({refused} recordings refused by the import)")
    if total == 0:
        raise DemoError(f"no {split} recording imported (see the .refused notes under {args.out / 'recordings' / split})")
    return parent


def scratch_base(args, base: Path) -> Path:
    """``base`` with its GNN drawn afresh: what finetune trains from scratch."""
    out = args.out / "runs" / "scratch-init"
    if (out / "config.json").exists():
        return out
    import torch

    from lgbnd.model.checkpoint import load_checkpoint, save_checkpoint
    from lgbnd.model.gnn import ParticleGNN

    model = load_checkpoint(base)
    torch.manual_seed(args.seed)
    model.gnn = ParticleGNN(model.gnn_config)
    save_checkpoint(model, out, extra={"scratch": {"gnn_seed": args.seed, "proposer_normalisers_density_of": str(base)}})
    return out


def finetune_run(args, base: Path, train: Path, heldout: Path, name: str, lr: float) -> dict:
    out = args.out / "runs" / name
    config = out / "final" / "config.json"
    if not (config.exists() and "finetune_error" in json.loads(config.read_text())["extra"]):
        _run(_lgbnd("train", "finetune", "--base", str(base), "--data", str(train), "--eval-data", str(heldout),
                    "--out", str(out), "--steps", str(args.steps), "--batch", str(args.batch), "--lr", f"{lr:g}",
                    "--horizon", str(args.horizon), "--max-windows", str(args.max_windows), "--seed", str(args.seed),
                    "--threads", "1"), f"train {name}")
    return json.loads(config.read_text())["extra"]["finetune_error"]


def evaluate_episodes(args, heldout_sim: Path, checkpoints: list[Path]) -> dict:
    out = args.out / "eval" / "episodes.json"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = _lgbnd("eval", "--data", str(heldout_sim), "--horizon", "0", "--episodes", str(args.eval_episodes),
                     "--json", str(out.with_suffix(".partial")), "--threads", "1")
        for c in checkpoints:
            cmd += ["--checkpoint", str(c)]
        _run(cmd, "eval held-out episodes")
        os.replace(out.with_suffix(".partial"), out)
    return json.loads(out.read_text())


def summarise(args, base: Path, finetuned: dict, scratch: dict, episodes: dict, counts: dict) -> dict:
    from lgbnd.cli.train import _run_name

    # lgbnd eval names a checkpoint's row by its run folder and proposer ("finetuned L-GBND")
    rows = {r["name"].split(" ")[0] if r["name"] not in ("no motion", "rigid carry") else r["name"]: r
            for r in episodes["trajectories"]}
    names = {"nothing moves": "no motion", "rigid carry": "rigid carry", "base": _run_name(base),
             "fine-tuned": "finetuned", "scratch": "scratch"}
    missing = [v for v in names.values() if v not in rows]
    if missing:
        raise DemoError(f"{args.out / 'eval' / 'episodes.json'} has no row {missing[0]!r}; delete it and rerun")
    l1 = {k: rows[v]["heightmap_l1_mm"] for k, v in names.items()}
    observed = {"base": finetuned["before"], "fine-tuned": finetuned["after"], "scratch": scratch["after"],
                "scratch at its start": scratch["before"]}
    return {
        "material": {"friction": args.friction, "cube_size": args.cube_size, "cubes": args.cubes,
                     "default": {"friction": 0.9, "cube_size": 0.0125, "cubes": 3200}},
        "base": str(base), "counts": counts,
        "training": {"steps": args.steps, "batch": args.batch, "horizon": args.horizon, "lr_finetune": args.lr,
                     "lr_scratch": args.scratch_lr, "seed": args.seed},
        "heldout_episodes": {"episodes": rows["no motion"]["episodes"], "heightmap_l1_mm": l1,
                             "false_motion_mm": {k: rows[v]["false_motion_mm"] for k, v in names.items()}},
        "heldout_recordings": {"windows": finetuned["windows"], "horizon": finetuned["horizon"],
                               "nothing_moves": {"chamfer_mm": finetuned["before"]["no_motion_chamfer_mm"],
                                                 "emd_mm": finetuned["before"]["no_motion_emd_mm"]},
                               **{k: {"chamfer_mm": v["chamfer_mm"], "emd_mm": v["emd_mm"]} for k, v in observed.items()}},
        # the bar: at least 25% below the base and below scratch, on whole held-out episodes
        "finetuned_vs_base": 1.0 - l1["fine-tuned"] / l1["base"],
        "finetuned_beats_scratch": l1["fine-tuned"] < l1["scratch"],
    }


def markdown(result: dict) -> str:
    m, ep, rec = result["material"], result["heldout_episodes"], result["heldout_recordings"]
    c, tr = result["counts"], result["training"]
    lines = [
        f"# Fine-tuning to a second material (friction {m['friction']:g}, {m['cube_size'] * 100:g} cm cubes)",
        "",
        f"Base `{result['base']}`; {c['train_episodes']} imported training episodes from {c['train_recordings']} "
        f"recordings; {tr['steps']} steps of batch {tr['batch']}, horizon {tr['horizon']} (lr {tr['lr_finetune']:g} "
        f"fine-tuning, {tr['lr_scratch']:g} scratch).",
        "",
        f"| predictor | held-out episodes: heightmap L1 (mm) | false motion (mm) | held-out recordings: "
        f"{rec['horizon']}-step Chamfer (mm) | EMD (mm) |",
        "|---|---|---|---|---|",
    ]
    for name in ("nothing moves", "rigid carry", "base", "scratch", "fine-tuned"):
        obs = rec.get(name) or (rec["nothing_moves"] if name == "nothing moves" else None)
        cloud = f"{obs['chamfer_mm']:.2f} | {obs['emd_mm']:.2f}" if obs else "|"
        lines.append(f"| {name} | {ep['heightmap_l1_mm'][name]:.3f} | {ep['false_motion_mm'][name]:.3f} | {cloud} |")
    lines += ["", f"{ep['episodes']} held-out simulated episodes rolled out from their first frame; "
              f"{rec['windows']} windows of the held-out recordings. Episode L1 of the fine-tuned model "
              f"{-100 * result['finetuned_vs_base']:+.1f}% against the base's, "
              f"{'below' if result['finetuned_beats_scratch'] else 'not below'} scratch's.", ""]
    return "\n".join(lines)


def figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["nothing moves", "base", "scratch", "fine-tuned"]
    ep, rec = result["heldout_episodes"]["heightmap_l1_mm"], result["heldout_recordings"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    axes[0].bar(names, [ep[n] for n in names], color=["0.7", "C0", "C1", "C2"])
    axes[0].set_ylabel("held-out episode heightmap L1 (mm)")
    emd = [rec["nothing_moves"]["emd_mm"]] + [rec[n]["emd_mm"] for n in names[1:]]
    axes[1].bar(names, emd, color=["0.7", "C0", "C1", "C2"])
    axes[1].set_ylabel(f"held-out recordings: {rec['horizon']}-step EMD (mm)")
    m = result["material"]
    fig.suptitle(f"friction {m['friction']:g}, {m['cube_size'] * 100:g} cm cubes")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from lgbnd.model.models_dir import default_checkpoint

    base = Path(args.base) if args.base else (Path(p) if (p := default_checkpoint()) else None)
    if base is None or not (base / "config.json").exists():
        raise DemoError(f"no base checkpoint {str(base)!r} (models/DEFAULT names the default; or give --base)")
    args.out.mkdir(parents=True, exist_ok=True)
    sims = {split: simulate(args, split) for split in ("train", "heldout")}
    recordings = {split: render(args, split, sims[split]) for split in sims}
    train = import_recordings(args, "train", recordings["train"], args.finetune_episodes)
    heldout = import_recordings(args, "heldout", recordings["heldout"], None)
    from lgbnd.sim.dataset import data_dirs

    counts = {"train_recordings": len(data_dirs(train)), "heldout_recordings": len(data_dirs(heldout)),
              "train_episodes": sum(json.loads((d / "manifest.json").read_text())["totals"]["episodes"] for d in data_dirs(train)),
              "heldout_episodes": sum(json.loads((d / "manifest.json").read_text())["totals"]["episodes"] for d in data_dirs(heldout))}
    finetuned = finetune_run(args, base, train, heldout, "finetuned", args.lr)
    scratch = finetune_run(args, scratch_base(args, base), train, heldout, "scratch", args.scratch_lr)
    episodes = evaluate_episodes(args, sims["heldout"], [base, args.out / "runs" / "finetuned" / "final",
                                                         args.out / "runs" / "scratch" / "final"])
    result = summarise(args, base, finetuned, scratch, episodes, counts)
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    (args.out / "RESULTS.md").write_text(markdown(result))
    figure(result, args.out / "finetune.png")
    print(markdown(result))
    _say(f"wrote {args.out / 'results.json'}, {args.out / 'RESULTS.md'}, {args.out / 'finetune.png'}")
    return 0


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return value

    return parse


def _point(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}")
    return values


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder of the whole run (resumed when rerun)")
    p.add_argument("--base", help="checkpoint to fine-tune (default: models/DEFAULT's)")
    mat = p.add_argument_group("the second material (lgbnd simulate --generator 1)")
    mat.add_argument("--friction", type=float, default=0.3, help="static friction (default 0.3; the default material's 0.9)")
    mat.add_argument("--cube-size", type=_positive(float), default=0.015, help="m (default 0.015; the default's 0.0125)")
    mat.add_argument("--cubes", type=_positive(int), default=1850,
                     help="cubes per bed (default 1850: 3,200 x (1.25 / 1.5)^3, as deep a bed as the default's)")
    mat.add_argument("--bed-side", type=_positive(float), default=0.40, help="m (default 0.40)")
    mat.add_argument("--train-episodes", type=_positive(int), default=60,
                     help="simulated training episodes (default 60: some are flagged, --finetune-episodes are used)")
    mat.add_argument("--heldout-episodes", type=_positive(int), default=30, help="simulated held-out episodes (default 30)")
    mat.add_argument("--episodes-per-bed", type=_positive(int), default=6, help="(default 6, generator 1's)")
    mat.add_argument("--max-steps", type=_positive(int), default=32, help="0.1 s steps per episode at most (default 32)")
    mat.add_argument("--workers", type=_positive(int), default=1, help="simulator processes (default 1)")
    cam = p.add_argument_group("the depth camera and the recording")
    cam.add_argument("--camera-eye", type=_point, default=DepthCamera.eye, metavar="X,Y,Z",
                     help="m, world frame (default %s)" % ",".join(f"{v:g}" for v in DepthCamera.eye))
    cam.add_argument("--camera-target", type=_point, default=DepthCamera.target, metavar="X,Y,Z",
                     help="m, the point it looks at (default %s)" % ",".join(f"{v:g}" for v in DepthCamera.target))
    cam.add_argument("--pixels", default=f"{DepthCamera.width}x{DepthCamera.height}", metavar="WxH",
                     help=f"image size (default {DepthCamera.width}x{DepthCamera.height})")
    cam.add_argument("--focal-px", type=_positive(float), default=DepthCamera.focal_px,
                     help=f"focal length in pixels (default {DepthCamera.focal_px:g})")
    cam.add_argument("--keep", type=_positive(float), default=RecordingSettings.keep,
                     help=f"share of the returns kept per cloud, (0, 1] (default {RecordingSettings.keep:g})")
    cam.add_argument("--depth-noise", type=float, default=RecordingSettings.depth_noise,
                     help=f"m, Gaussian noise along each ray (default {RecordingSettings.depth_noise:g})")
    cam.add_argument("--cloud-hz", type=_positive(float), default=RecordingSettings.cloud_hz,
                     help=f"clouds per second, 10-30 (default {RecordingSettings.cloud_hz:g})")
    cam.add_argument("--tf-hz", type=_positive(float), default=RecordingSettings.tf_hz,
                     help=f"tool transforms per second (default {RecordingSettings.tf_hz:g})")
    fit = p.add_argument_group("fine-tuning and scratch (lgbnd train finetune)")
    fit.add_argument("--finetune-episodes", type=_positive(int), default=40,
                     help="imported training episodes at most (default 40)")
    fit.add_argument("--steps", type=_positive(int), default=2000, help="steps of each run (default 2000)")
    fit.add_argument("--batch", type=_positive(int), default=4, help="windows per step (default 4)")
    fit.add_argument("--horizon", type=_positive(int), default=3, help="rollout steps per window (default 3)")
    fit.add_argument("--lr", type=_positive(float), default=1e-4, help="fine-tuning learning rate (default 1e-4)")
    fit.add_argument("--scratch-lr", type=_positive(float), default=1e-3,
                     help="scratch learning rate (default 1e-3: a fresh GNN needs the larger steps)")
    fit.add_argument("--seed", type=int, default=0, help="training seed and the scratch GNN's (default 0)")
    ev = p.add_argument_group("evaluation")
    ev.add_argument("--max-windows", type=_positive(int), default=40, help="held-out recorded windows (default 40)")
    ev.add_argument("--eval-episodes", type=_positive(int), default=120,
                    help="held-out simulated episodes rolled out at most (default 120: all)")
    return p


def parse(argv=None) -> argparse.Namespace:
    p = parser()
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.pixels.lower().split("x"))
    except ValueError:
        p.error(f"--pixels must be WIDTHxHEIGHT, got {args.pixels!r}")
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        p.error(f"--pixels must be 16 to 4096 on each side, got {args.pixels}")
    if not 0 < args.keep <= 1:
        p.error(f"--keep must be in (0, 1], got {args.keep:g}")
    if not 10 <= args.cloud_hz <= 30:
        p.error(f"--cloud-hz must be in 10-30 (a depth camera's rate; the import needs a cloud every 0.12 s), "
                f"got {args.cloud_hz:g}")
    if args.tf_hz < args.cloud_hz:
        p.error(f"--tf-hz {args.tf_hz:g} must be at least --cloud-hz {args.cloud_hz:g}")
    if args.depth_noise < 0:
        p.error(f"--depth-noise must be >= 0, got {args.depth_noise:g}")
    args.camera = DepthCamera(eye=args.camera_eye, target=args.camera_target, width=width, height=height,
                              focal_px=args.focal_px)
    args.recording = RecordingSettings(cloud_hz=args.cloud_hz, tf_hz=args.tf_hz, keep=args.keep,
                                       depth_noise=args.depth_noise)
    args.out = args.out.expanduser()
    return args


def main(argv=None) -> int:
    args = parse(argv)
    try:
        args.camera.world_from_camera()
        return run(args)
    except DemoError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        print(f"{PROG}: error: {e.name} is not installed (pip install 'lgbnd[sim,recordings]')", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
