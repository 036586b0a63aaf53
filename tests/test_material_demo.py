"""bench/material_finetune.py's recording step: a simulated-like episode filmed by the fixed depth camera,
written with the MCAP project's ROS 2 writer, imports with ``lgbnd data import`` as one episode per
recording, with the tool's pose on the simulator's frames and a cloud of what the camera can see only."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")

from lgbnd.cli import main  # noqa: E402
from lgbnd.learn.observed import ObservedReader  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CUBE = 0.015
ROOF_Z = 0.07  # m, a slab of cubes on pillars: the floor right under it is hidden from every viewpoint above
ROOF = (-0.10, 0.10)  # m, its x and y extent


@pytest.fixture(scope="module")
def demo():
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import material_finetune

        yield material_finetune
    finally:
        sys.path.remove(str(ROOT / "bench"))


def bed() -> np.ndarray:
    """Cube centres: a floor layer over the whole bed and a roof held up over its middle."""
    g = np.arange(-0.19, 0.19 + 1e-9, CUBE)
    floor = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    # the roof's cubes overlap (0.9 cm apart), so no line of sight passes between them
    r = np.linspace(ROOF[0], ROOF[1], 23)
    roof = np.stack(np.meshgrid(r, r), -1).reshape(-1, 2)
    return np.concatenate([np.column_stack([floor, np.full(len(floor), CUBE / 2)]),
                           np.column_stack([roof, np.full(len(roof), ROOF_Z)])])


def episode(y: float) -> tuple[np.ndarray, np.ndarray]:
    """A 2 s push along +x at ``y``, clear of the roof: down into the floor layer from 4 cm up and out."""
    t = np.arange(21) * 0.1
    z = np.interp(t, [0, 0.5, 1.5, 2.0], [0.04, 0.0, 0.0, 0.04])
    poses = np.column_stack([-0.16 + 0.05 * t, np.full_like(t, y), z, np.zeros((len(t), 3))])
    positions = np.repeat(bed()[None], len(t), 0).astype(np.float32)
    return positions, poses


def test_a_filmed_episode_imports_as_one_episode_of_visible_points(demo, tmp_path):
    camera, settings = demo.DepthCamera(), demo.RecordingSettings()
    parent = tmp_path / "observed"
    for k, y in enumerate((-0.15, 0.15)):
        positions, poses = episode(y)
        path = tmp_path / f"ep{k}.mcap"
        counts = demo.write_episode_recording(path, positions, poses, CUBE, camera, settings, seed=k)
        assert counts["clouds"] == 31 and counts["transforms"] == 101  # 15 Hz and 50 Hz over 2 s
        assert main(demo.import_command(path, parent / path.stem)[3:]) == 0
    manifest = [json.loads((parent / f"ep{k}" / "manifest.json").read_text()) for k in range(2)]
    assert [m["totals"]["episodes"] for m in manifest] == [1, 1]
    episodes = list(ObservedReader(parent).episodes())
    assert len(episodes) == 2
    for (meta, arrays), y in zip(episodes, (-0.15, 0.15)):
        # frames on the simulator's 0.1 s grid, the tip's pose through scoop_link and --tool-offset
        frames = np.round(arrays["times"] / 0.1).astype(int)
        np.testing.assert_allclose(arrays["times"], frames * 0.1, atol=1e-6)
        np.testing.assert_allclose(arrays["tool_poses"], episode(y)[1][frames], atol=1e-6)
        eye = np.asarray(camera.eye)
        for cloud in arrays["clouds"]:
            p = cloud.astype(np.float64)
            # where each point's line of sight to the camera crosses the roof's underside
            f = (ROOF_Z - CUBE / 2 - p[:, 2]) / (eye[2] - p[:, 2])
            crossing = p[:, :2] + f[:, None] * (eye[:2] - p[:, :2])
            behind_roof = (p[:, 2] < ROOF_Z - CUBE) & (np.abs(crossing) < ROOF[1] - CUBE).all(1)
            assert not behind_roof.any(), p[behind_roof][:5]
            # what the camera does see: the roof's top and the open floor
            under_roof = (np.abs(p[:, :2]) < 0.06).all(1)
            assert (under_roof & (np.abs(p[:, 2] - (ROOF_Z + CUBE / 2)) < 0.006)).sum() > 30
            open_floor = (np.abs(p[:, :2]) > 0.13).any(1)
            assert (open_floor & (p[:, 2] < 0.02)).sum() > 30
        # each cloud a fresh random subset of the returns, though nothing moves
        assert len({len(c) for c in arrays["clouds"]}) > 1


def test_the_depth_image_hides_what_lies_behind_a_nearer_sphere(demo):
    camera = demo.DepthCamera(width=64, height=48, focal_px=60.0)
    near, far = np.array([[0.0, 0.0, 0.5]]), np.array([[0.0, 0.0, 0.8]])
    both = demo.depth_image(camera, np.concatenate([near, far]), np.array([0.05, 0.05]))
    alone = demo.depth_image(camera, far, np.array([0.05]))
    centre = both[24, 32]
    assert centre == pytest.approx(0.45, abs=2e-3) and alone[24, 32] == pytest.approx(0.75, abs=2e-3)
    assert np.isinf(both[0, 0])  # nothing out there
    cloud = demo.sensor_cloud(camera, both, np.random.default_rng(0), keep=0.5, noise=0.0)
    seen = np.isfinite(cloud[..., 2])
    assert 0.3 < seen.sum() / np.isfinite(both).sum() < 0.7
    np.testing.assert_allclose(cloud[seen][:, 2], both[seen], atol=1e-6)
