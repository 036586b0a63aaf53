"""ROS 2 recordings as training data: `lgbnd data import` on MCAP files written here by the MCAP project's own
ROS 2 writer (mcap_ros2.writer), and fine-tuning on what it imports (fast: a 6 s recording, a 2-step run)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")
from mcap_ros2.writer import Writer  # noqa: E402

from lgbnd.cli import main  # noqa: E402
from lgbnd.learn.observed import ObservedReader  # noqa: E402
from lgbnd.learn.recordings import (  # noqa: E402
    POINTCLOUD2_MSGDEF,
    TFMESSAGE_MSGDEF,
    matrix_pose,
    pose_matrix,
    quaternion_matrices,
)
from lgbnd.model.tool import ScoopGeometry, tool_particles  # noqa: E402

BASE = Path(__file__).parent / "fixtures" / "lgbnd-sapien-v0"
T0 = 1_700_000_000.0  # s, an absolute ROS time like a robot's clock
STEP = 0.1

# the sensor looks straight down from 1 m: its z axis points down (a half turn about x)
CAMERA = pose_matrix([0.05, -0.02, 1.0, 0.0, 0.0, math.pi])
BASE_LINK = pose_matrix([0.6, 0.1, 0.0, 0.4, 0.0, 0.0])  # world <- base, on /tf_static
DIPS = ((1.0, 2.0), (4.0, 5.0))  # s, the scoop is below the surface (2 cm) inside these


def tip_pose(t: float, dip: bool = True) -> np.ndarray:
    """The scoop tip in the world: sweeping +x at 5 cm/s, 3 cm above the bed, 2 cm into it during the dips."""
    z = 0.03
    for a, b in DIPS if dip else ():
        if a - 0.3 <= t <= b + 0.3:
            f = min(1.0, (t - (a - 0.3)) / 0.3, ((b + 0.3) - t) / 0.3)
            z = 0.03 - 0.05 * f
    return np.array([-0.15 + 0.05 * t, 0.01, z, 0.3, 0.15, 0.0])


def arm(t: float) -> np.ndarray:
    """base <- arm: a link that moves on its own, so the tool's chain is base -> arm -> scoop, both on /tf."""
    return pose_matrix([-0.5 + 0.02 * t, -0.1, 0.4, 0.1 * math.sin(t), 0.05, 0.0])


def _quaternion(m: np.ndarray) -> dict:
    """A rotation matrix -> geometry_msgs/Quaternion (x, y, z, w), written independently of the reader."""
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return {"x": x, "y": y, "z": z, "w": w}


def _header(t: float, frame: str) -> dict:
    sec = int(math.floor(t))
    return {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}, "frame_id": frame}


def _transform(t: float, parent: str, child: str, m: np.ndarray) -> dict:
    return {"header": _header(t, parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", m[:3, 3].tolist())), "rotation": _quaternion(m[:3, :3])}}


def terrain(rng, keep: float = 0.85) -> np.ndarray:
    """A flat bed at z = 0 seen by a sensor: a random share of a 1.5 cm lattice, 1 mm noise."""
    g = np.arange(-0.25, 0.40, 0.015)
    xy = np.stack(np.meshgrid(g, np.arange(-0.2, 0.2, 0.015)), -1).reshape(-1, 2)
    xy = xy[rng.random(len(xy)) < keep]
    return np.column_stack([xy, rng.normal(0, 0.001, len(xy))])


def write_recording(path: Path, *, duration: float = 6.0, cloud_hz: float = 15.0, tf_hz: float = 50.0,
                    dip: bool = True, cloud_gap: tuple[float, float] | None = None, tool_root: str = "base",
                    cloud_type: str = "sensor_msgs/msg/PointCloud2", seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    scoop = ScoopGeometry()
    with open(path, "wb") as f:
        w = Writer(f)
        cloud_schema = w.register_msgdef(cloud_type, POINTCLOUD2_MSGDEF)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        ns = lambda t: int(round(t * 1e9))  # noqa: E731
        static = [_transform(T0, "world", "base", BASE_LINK), _transform(T0, "world", "camera_link", CAMERA)]
        w.write_message("/tf_static", tf_schema, {"transforms": static}, log_time=ns(T0))
        for i in range(int(duration * tf_hz) + 1):
            t = i / tf_hz
            arm_t = arm(t)
            scoop_t = np.linalg.inv(BASE_LINK @ arm_t) @ pose_matrix(tip_pose(t, dip))
            msg = {"transforms": [_transform(T0 + t, tool_root, "arm", arm_t), _transform(T0 + t, "arm", "scoop", scoop_t)]}
            w.write_message("/tf", tf_schema, msg, log_time=ns(T0 + t))
        to_camera = np.linalg.inv(CAMERA)
        for i in range(int(duration * cloud_hz) + 1):
            t = i / cloud_hz + rng.uniform(-0.005, 0.005) * (i > 0)  # stamps off the 0.1 s grid, with jitter
            if cloud_gap and cloud_gap[0] < t < cloud_gap[1]:
                continue
            pts = terrain(rng)
            # the sensor sees the scoop too: its particles at this instant are in the cloud
            pts = np.concatenate([pts, tool_particles(scoop.surface_points(), tip_pose(t, dip))])
            local = pts @ to_camera[:3, :3].T + to_camera[:3, 3]
            data = local.astype("<f4").tobytes()
            msg = {"header": _header(T0 + t, "camera_link"), "height": 1, "width": len(local),
                   "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
                   "is_bigendian": False, "point_step": 12, "row_step": 12 * len(local), "data": data, "is_dense": True}
            w.write_message("/camera/points", cloud_schema, msg, log_time=ns(T0 + t))
        w.finish()
    return path


def _import(path: Path, out: Path, *extra: str) -> int:
    return main(["data", "import", str(path), "--cloud-topic", "/camera/points", "--tool-frame", "scoop",
                 "--world-frame", "world", "--out", str(out), *extra])


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    out = root / "dataset"
    assert _import(write_recording(root / "dig.mcap"), out) == 0
    return out


def test_import_splits_the_dips_into_episodes_on_the_model_step(imported, capsys):
    manifest = json.loads((imported / "manifest.json").read_text())
    assert manifest["format"] == "lgbnd-observed-dataset/1"
    assert manifest["totals"]["episodes"] == len(DIPS) == 2
    assert manifest["source"]["file"] == "dig.mcap" and len(manifest["source"]["sha256"]) == 64
    episodes = list(ObservedReader(imported).episodes())
    for (meta, arrays), (a, b) in zip(episodes, DIPS):
        times = arrays["times"]
        assert np.allclose(np.diff(times), STEP)
        assert len(arrays["clouds"]) == len(times) == len(arrays["tool_poses"]) == meta["n_frames"]
        contact = times[arrays["contact"]]
        # in contact while the tip is below the surface (it crosses z = 0 0.12 s into the ramp), padded by 0.5 s
        assert a - 0.3 < contact.min() < a and b < contact.max() < b + 0.3, contact
        assert times[0] == pytest.approx(contact.min() - 0.5, abs=1e-6)
        assert times[-1] == pytest.approx(contact.max() + 0.5, abs=1e-6)
        # the tip pose through the two-link chain on /tf, in the world frame, as the 6-vector of the dataset
        want = np.stack([tip_pose(t) for t in times])
        np.testing.assert_allclose(arrays["tool_poses"], want, atol=2e-3)
        # the clouds: the bed at z = 0 in the world frame (from the camera's frame), without the scoop's points
        counts = [len(c) for c in arrays["clouds"]]
        assert len(set(counts)) > 1 and min(counts) > 300
        for cloud, pose in zip(arrays["clouds"], arrays["tool_poses"]):
            assert np.abs(cloud[:, 2]).max() < 0.006
            assert cloud[:, 0].min() > -0.26 and cloud[:, 0].max() < 0.40
    print(capsys.readouterr().out)


def test_pose_matrices_round_trip_in_the_dataset_convention():
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.normal(size=(20, 3)), rng.uniform(-3, 3, 20), rng.uniform(-1.4, 1.4, 20),
                             rng.uniform(-3, 3, 20)])
    np.testing.assert_allclose(matrix_pose(pose_matrix(poses)), poses, atol=1e-9)
    m = pose_matrix(poses[0])
    np.testing.assert_allclose(quaternion_matrices(np.array(list(_quaternion(m[:3, :3]).values()))), m[:3, :3], atol=1e-9)


@pytest.mark.parametrize("recording, options, names", [
    ({}, ["--cloud-topic", "/lidar/points"], "no topic /lidar/points"),
    ({}, ["--cloud-topic", "/tf"], "topic /tf carries tf2_msgs/msg/TFMessage, not sensor_msgs/msg/PointCloud2"),
    ({"cloud_type": "sensor_msgs/msg/LaserScan"}, [], "carries sensor_msgs/msg/LaserScan, not sensor_msgs/msg/PointCloud2"),
    ({}, ["--tool-frame", "gripper"], "the tool frame 'gripper' appears in no transform"),
    ({"tool_root": "odom"}, [], "no transform from the tool frame 'scoop' to the world frame 'world'"),
    ({"cloud_gap": (2.05, 2.35)}, [], "a gap of 0.40"),
    ({"dip": False}, [], "no tool contact"),
])
def test_a_bad_recording_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, recording, options, names):
    path = write_recording(tmp_path / "bad.mcap", duration=3.0, **recording)
    out = tmp_path / "out"
    args = ["data", "import", str(path), "--cloud-topic", "/camera/points", "--tool-frame", "scoop",
            "--world-frame", "world", "--out", str(out)]
    for flag, value in zip(options[::2], options[1::2]):
        args[args.index(flag) + 1] = value
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lgbnd data: error: ") and names in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_not_an_mcap_file_or_one_cut_short_is_one_line(tmp_path, capsys):
    notes = tmp_path / "notes.mcap"
    notes.write_text("not a recording")
    whole = write_recording(tmp_path / "whole.mcap", duration=2.0)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])  # a recorder killed mid-write
    for path in (notes, cut):
        assert _import(path, tmp_path / "out") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not a readable MCAP file" in err[0] and "mcap recover" in err[0], err
    assert not (tmp_path / "out").exists()


def test_observed_data_are_refused_for_dynamics_training(imported, tmp_path, capsys):
    assert main(["train", "dynamics", "--data", str(imported), "--out", str(tmp_path / "r"), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "observed point clouds" in err and "lgbnd train finetune" in err


def test_finetune_on_the_imported_recording_and_its_card(imported, tmp_path, capsys):
    out = tmp_path / "ft"
    code = main(["train", "finetune", "--base", str(BASE), "--data", str(imported), "--out", str(out),
                 "--steps", "2", "--batch", "2", "--horizon", "2", "--max-windows", "3", "--lr", "1e-3"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "recorded windows" in printed and "Chamfer" in printed
    extra = json.loads((out / "final" / "config.json").read_text())["extra"]
    result = extra["finetune_error"]
    assert result["observed"] and result["windows"] == 3 and result["horizon"] == 2
    for when in ("before", "after"):
        assert 0 < result[when]["chamfer_mm"] < 50 and 0 < result[when]["emd_mm"] < 100, result
    assert extra["finetune_data"][0]["recording"] == "dig.mcap" and extra["steps_finetune"] == 2
    # the weights moved: two steps of Adam at 1e-3 change the GNN
    from safetensors.numpy import load_file

    a, b = load_file(str(BASE / "model.safetensors")), load_file(str(out / "final" / "model.safetensors"))
    assert any(not np.array_equal(a[k], b[k]) for k in a if k.startswith("gnn."))
    assert main(["ship", "--checkpoint", str(out / "final"), "--name", "robot-ft", "--models-dir", str(tmp_path / "models"),
                 "--hardware", "test"]) == 0
    card = (tmp_path / "models" / "robot-ft" / "MODEL_CARD.md").read_text()
    section = card.split("## Fine-tuning")[1].split("\n## ")[0]
    assert str(BASE) in section and "dig.mcap" in section and "2 steps" in section
    assert f"{result['before']['chamfer_mm']:.2f}" in section and f"{result['after']['chamfer_mm']:.2f}" in section


def test_voxel_downsampling_keeps_each_voxels_mean_point():
    from lgbnd.learn.recordings import voxel_downsample

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.3, 0.3, (3000, 3))
    cells = np.floor(points / 0.05).astype(int)
    _, which = np.unique(cells, axis=0, return_inverse=True)
    which = which.ravel()
    want = np.array([points[which == i].mean(0) for i in range(which.max() + 1)])
    got = voxel_downsample(points, 0.05)
    assert len(got) == len(want)
    np.testing.assert_allclose(got[np.lexsort(got.T)], want[np.lexsort(want.T)], atol=1e-12)
    assert voxel_downsample(points, 0) is points
