"""Shared terrain types, conversions, the tool and the trajectory families."""

import math

import numpy as np
import pytest

from lgbnd.model.tool import ScoopGeometry, controls, tool_particles
from lgbnd.model.trajectory import STEP_SECONDS, TRANSLATION_SPEED, sample_params, trajectory_poses
from lgbnd_types import (
    DUMP_PARAMS,
    PDS_PARAMS,
    Heightmap,
    ParticleCloud,
    TerrainError,
    TrajectoryError,
    TrajectoryParams,
    heightmap_to_particles,
    particles_to_heightmap,
)


def test_heightmap_particles_round_trip_keeps_surface_and_nan():
    rng = np.random.default_rng(3)
    data = (0.05 + 0.02 * rng.random((12, 10))).astype(np.float32)
    data[2, 3] = data[7, 0] = np.nan
    hm = Heightmap(data, 0.025, (1.0, -2.0))
    density = 5e5
    cloud = heightmap_to_particles(hm, depth=0.05, density=density, seed=0)
    back = particles_to_heightmap(cloud.positions, hm.resolution, hm.origin, hm.shape)
    assert np.array_equal(np.isnan(back.data), np.isnan(data))
    known = np.isfinite(data)
    err = data[known] - back.data[known]
    layer = 4 / (density * 0.025**2)  # n*n / (density * res^2) with n = 2 columns per axis
    assert err.min() >= -1e-6  # never above the surface
    assert err.max() <= layer
    # density is exact: particles per filled volume
    vol = known.sum() * 0.025**2 * 0.05
    assert abs(len(cloud) / vol / density - 1) < 0.25


@pytest.mark.parametrize("resolution", [0.0125, 0.025, 0.04])
def test_fill_is_isotropic_at_any_resolution_and_fine_grids_render_without_holes(resolution):
    """A heightmap reaches the model packed as the simulator's cubes are: columns and layers about the
    spacing apart (1.6 cm at the shipped models' 2.5e5 / m^3), the density exact, whether its cells are
    finer or coarser than that. The cells a fine grid leaves without a column render from their
    neighbours (``TerrainStore.render_radius``), within about one layer of the surface."""
    from lgbnd.model.terrain import TerrainStore
    from lgbnd.plan import current_heightmap

    density, depth, side = 2.5e5, 0.05, 0.4
    n = int(round(side / resolution))
    xs = (np.arange(n) + 0.5) * resolution
    data = (0.05 + 0.01 * np.sin(6 * xs)[None, :] * np.cos(5 * xs)[:, None]).astype(np.float32)
    hm = Heightmap(data, resolution, (500_000.0, 4_000_000.0))
    pos = heightmap_to_particles(hm, depth, density, seed=0, jitter=0.0).positions
    spacing = density ** (-1 / 3)
    x_steps = np.diff(np.unique(np.round(pos[:, 0] - 500_000.0, 6)))
    assert np.allclose(x_steps, x_steps[0]) and abs(x_steps[0] / spacing - 1) < 0.05
    column = np.all(pos[:, :2] == pos[0, :2], axis=1)
    dz = -np.diff(np.sort(pos[column, 2])[::-1])
    assert column.sum() >= 3 and np.allclose(dz, dz[0]) and abs(dz[0] / spacing - 1) < 0.1
    assert abs(len(pos) / (side * side * depth) / density - 1) < 0.35  # the last layer reaches below ``depth``
    store = TerrainStore(heightmap_to_particles(hm, depth, density, seed=0).positions)
    rendered = current_heightmap(store, hm.grid)
    binned = particles_to_heightmap(store.positions, resolution, hm.origin, hm.shape).data
    assert not np.isnan(rendered).any()
    assert np.isnan(binned).any() == (resolution < spacing)
    err = data - rendered  # above the surface only where jitter carries a column over a lower cell's edge
    assert err.min() >= -0.25 * spacing and np.quantile(err, 0.99) <= spacing


def test_fill_is_deterministic_per_seed():
    hm = Heightmap(np.zeros((4, 4), np.float32), 0.05)
    a = heightmap_to_particles(hm, 0.05, 2e5, seed=7).positions
    b = heightmap_to_particles(hm, 0.05, 2e5, seed=7).positions
    c = heightmap_to_particles(hm, 0.05, 2e5, seed=8).positions
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(data=np.zeros((0, 3)), resolution=0.1), "heightmap.data"),
        (dict(data=np.full((2, 2), np.inf), resolution=0.1), "inf"),
        (dict(data=np.zeros((2, 2)), resolution=-1.0), "resolution"),
        (dict(data=np.zeros((2, 2)), resolution=0.1, origin=(0.0, np.nan)), "origin"),
    ],
)
def test_heightmap_validation_names_the_field(kwargs, field):
    with pytest.raises(TerrainError, match=field):
        Heightmap(**kwargs)


def test_cloud_validation():
    with pytest.raises(TerrainError, match="empty"):
        ParticleCloud(np.zeros((0, 3)))
    with pytest.raises(TerrainError, match="shape"):
        ParticleCloud(np.zeros((5, 2)))
    with pytest.raises(TerrainError, match="NaN"):
        ParticleCloud(np.array([[0.0, np.nan, 0.0]]))


@pytest.mark.parametrize("family, specs", [("pds", PDS_PARAMS), ("dump", DUMP_PARAMS)])
def test_out_of_range_parameters_are_rejected_by_name(family, specs):
    rng = np.random.default_rng(0)
    good = sample_params(family, rng, (0, 0), (1, 1))
    for i, spec in enumerate(specs):
        if spec.name in ("x", "y"):
            bad_value = 1e9
        else:
            bad_value = spec.high + 0.5 * (spec.high - spec.low) + 0.01
        values = list(good.values)
        values[i] = bad_value
        with pytest.raises(TrajectoryError, match=f"'{spec.name}'"):
            TrajectoryParams(family, values)
        values[i] = float("nan")
        with pytest.raises(TrajectoryError, match=f"'{spec.name}'.*finite"):
            TrajectoryParams(family, values)
    with pytest.raises(TrajectoryError, match="takes"):
        TrajectoryParams(family, good.values[:-1])
    with pytest.raises(TrajectoryError, match="unknown trajectory family"):
        TrajectoryParams("shovel", good.values)
    with pytest.raises(TrajectoryError, match="missing"):
        TrajectoryParams.from_dict(family, {"x": 0.0})


def test_pds_trajectory_shape_and_speeds():
    p = TrajectoryParams.from_dict(
        "pds",
        dict(x=0.1, y=0.2, yaw=0.5, depth=0.03, attack=0.3, drag_length=0.2, drag_dz=0.01, curl=1.0, lift=0.05),
    )
    poses = trajectory_poses(p, surface_z=10.0)
    assert poses[0, 2] == pytest.approx(10.01)
    assert poses[:, 2].min() == pytest.approx(10.0 - 0.03 - 0.01, abs=1e-9)
    assert poses[-1, 4] == pytest.approx(0.3 - 1.0)
    assert np.all(poses[:, 5] == 0)  # zero roll
    step = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)
    assert step.max() <= TRANSLATION_SPEED * STEP_SECONDS * 1.5 + 1e-9
    # drag follows the heading
    heading = poses[-1, :2] - poses[0, :2]
    assert math.atan2(heading[1], heading[0]) == pytest.approx(0.5, abs=1e-6)


def test_dump_trajectory_rotates_from_pre_to_post_pitch():
    p = TrajectoryParams.from_dict("dump", dict(x=0, y=0, height=0.1, yaw=0, pre_pitch=-1.0, post_pitch=1.0))
    poses = trajectory_poses(p, surface_z=0.0)
    assert poses[0, 4] == -1.0 and poses[-1, 4] == 1.0
    assert np.allclose(poses[:, :3], [0, 0, 0.1])


def test_scoop_geometry_and_controls():
    geo = ScoopGeometry(width=0.1, length=0.08, wall_height=0.04, spacing=0.01)
    pts = geo.surface_points()
    assert pts[:, 0].min() == pytest.approx(-0.08) and pts[:, 0].max() == pytest.approx(0.0)
    assert pts[:, 1].min() == pytest.approx(-0.05) and pts[:, 2].max() == pytest.approx(0.04)
    assert len(np.unique(pts.round(9), axis=0)) == len(pts)
    poses = np.array([[0, 0, 0, 0, 0, 0], [0.01, 0, 0, 0, 0, 0]], dtype=float)
    u = controls(pts, poses)
    assert np.allclose(u, [0.01, 0, 0])
    # pitch turns the tip side downward: a point ahead of the origin goes down
    world = tool_particles(np.array([[0.1, 0, 0]]), np.array([[0, 0, 0, 0, 0.5, 0]]))
    assert world[0, 0, 2] < 0
    with pytest.raises(ValueError, match="width"):
        ScoopGeometry(width=0)


def test_heightmap_files_round_trip_and_bad_files_are_named(tmp_path):
    from lgbnd.io import load_heightmap, save_heightmap

    hm = Heightmap(np.array([[0.1, np.nan], [0.2, 0.3]], np.float32), 0.05, (1.0, 2.0), "site")
    save_heightmap(hm, tmp_path / "hm.npz")
    back = load_heightmap(tmp_path / "hm.npz")
    assert np.array_equal(back.data, hm.data, equal_nan=True) and back.origin == hm.origin and back.frame_id == "site"
    np.save(tmp_path / "a.npy", np.zeros((2, 2)))
    with pytest.raises(TerrainError, match="not a heightmap"):
        load_heightmap(tmp_path / "a.npy")
    np.savez(tmp_path / "b.npz", x=np.zeros(2))
    with pytest.raises(TerrainError, match="needs data"):
        load_heightmap(tmp_path / "b.npz")
    with pytest.raises(TerrainError, match="no such"):
        load_heightmap(tmp_path / "missing.npz")


def _lgbnd(capsys, *argv: str) -> tuple[int, str, str]:
    """``lgbnd ARGV`` in this process: (exit status, stdout, stderr)."""
    from test_cli import run  # the CLI tests' runner: one way to call the command in-process

    return run(capsys, *argv)


def test_terrain_writes_the_file_it_names_and_refuses_options_it_would_ignore(capsys, tmp_path):
    """`lgbnd terrain`: --out x.txt wrote x.txt.npz saying "wrote x.txt"; --resolution 1 gave 2x2 cells of
    20 cm; the bumpy options were ignored for the other kinds. Each is now one line naming the option."""
    from lgbnd.io import load_heightmap, save_heightmap

    def refused(*argv: str, mentions: str) -> None:
        rc, out, err = _lgbnd(capsys, "terrain", *argv)
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and mentions in lines[0] and "Traceback" not in err, (argv, rc, err)

    refused("bumpy", "--out", str(tmp_path / "x.txt"), mentions="--out")
    refused("bumpy", "--out", str(tmp_path / "r.npz"), "--resolution", "1", mentions="--resolution")
    refused("default", "--out", str(tmp_path / "d.npz"), "--seed", "3", "--amplitude", "0.02", mentions="--seed, --amplitude")
    refused("hole", "--out", str(tmp_path / "h.npz"), "--side", "0.3", mentions="--side")
    refused("bumpy", "--out", str(tmp_path / "b.npz"), "--depth", "0.02", mentions="--depth")
    assert not list(tmp_path.iterdir())  # nothing written by a refused command
    rc, out, err = _lgbnd(capsys, "terrain", "bumpy", "--out", str(tmp_path / "coarse.NPZ"), "--resolution", "0.1")
    assert rc == 0 and out.startswith(f"wrote {tmp_path / 'coarse.NPZ'}: bumpy 4x4 cells of 10 cm"), err
    assert [p.name for p in tmp_path.iterdir()] == ["coarse.NPZ"]  # exactly the name it says
    assert load_heightmap(tmp_path / "coarse.NPZ").shape == (4, 4)
    save_heightmap(load_heightmap(tmp_path / "coarse.NPZ"), tmp_path / "plain")  # the library writes its name too
    assert (tmp_path / "plain").is_file() and not (tmp_path / "plain.npz").exists()


def test_terrain_files_that_are_not_what_they_claim_are_one_line_naming_the_file(tmp_path, capfd):
    """A text file given as a heightmap answered with numpy's allow_pickle advice; an empty .ply leaked
    open3d's warnings and an error without the file's name; suffixes were case-sensitive."""
    from lgbnd.io import load_cloud, load_heightmap, save_heightmap

    def error_of(load, path) -> str:
        with pytest.raises(TerrainError) as caught:
            load(path)
        message = str(caught.value)
        assert message.startswith(f"{path}: ") and "\n" not in message and "allow_pickle" not in message, message
        return message

    text = tmp_path / "hostname"
    text.write_text("build-host\n")
    assert "not a numpy file" in error_of(load_heightmap, text)
    pickled = tmp_path / "objects.npy"
    np.save(pickled, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    assert "Python objects" in error_of(load_cloud, pickled)
    upper = tmp_path / "cloud.NPY"
    with open(upper, "wb") as f:
        np.save(f, np.random.default_rng(0).random((50, 3)))
    assert len(load_cloud(upper)) == 50  # a cloud whatever the case of its suffix
    assert "a point cloud" in error_of(load_heightmap, upper)
    hm = Heightmap(np.full((3, 3), 0.05, np.float32), 0.1)
    save_heightmap(hm, tmp_path / "bed.NPZ")
    assert load_heightmap(tmp_path / "bed.NPZ").shape == (3, 3)
    pytest.importorskip("open3d")
    capfd.readouterr()
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    assert "empty" in error_of(load_cloud, empty)
    no_vertices = tmp_path / "none.PLY"
    no_vertices.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                           "property float z\nend_header\n")
    assert "no points" in error_of(load_cloud, no_vertices)
    garbled = tmp_path / "garbled.ply"
    garbled.write_text("ply\nnot a header\n")
    assert "no points" in error_of(load_cloud, garbled)
    leaked = capfd.readouterr()
    assert leaked.out == "" and leaked.err == "", leaked  # open3d's own complaints do not reach the terminal
