"""The SAPIEN data generator: terrain, a tiny episode, determinism, the dataset format, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from lgbnd.sim.terrain_gen import TerrainGenError, TerrainParams, diamond_square, sample_surface

pytest.importorskip("sapien")

from lgbnd.cli import simulate as cli_simulate  # noqa: E402
from lgbnd.sim.dataset import WindowReader, build_manifest, dataset_plate_collision, write_shard  # noqa: E402
from lgbnd.sim.episode import REVISIT_OFFSET, REVISIT_YAW, SimConfig, SimConfigError, run_bed, scoop_boxes  # noqa: E402
from lgbnd.model.tool import ScoopGeometry, rotation_matrices  # noqa: E402
from lgbnd_types import euler_to_quaternion  # noqa: E402

TINY = dict(n_cubes=500, bed_side=0.26, episodes_per_bed=2, max_steps=10, n_tracked=400, p_scoop=0.0)


def test_diamond_square_deterministic_and_scaled():
    a = diamond_square(5, 0.5, 0.02, seed=3)
    assert a.shape == (33, 33)
    assert np.array_equal(a, diamond_square(5, 0.5, 0.02, seed=3))
    assert not np.array_equal(a, diamond_square(5, 0.5, 0.02, seed=4))
    assert abs(a.mean()) < 1e-12 and np.isclose(a.max() - a.min(), 0.04)
    # rougher surfaces have more high-frequency content (mean neighbour difference relative to range)
    smooth = np.mean([np.abs(np.diff(diamond_square(6, 0.3, 1.0, s), axis=0)).mean() for s in range(5)])
    rough = np.mean([np.abs(np.diff(diamond_square(6, 0.9, 1.0, s), axis=0)).mean() for s in range(5)])
    assert rough > 2 * smooth
    assert np.all(diamond_square(4, 0.5, 0.0, 1) == 0)
    s = sample_surface(TerrainParams(seed=3, amplitude=0.02), 0.4, 16)
    assert s.shape == (16, 16) and np.abs(s).max() <= 0.02 + 1e-9


@pytest.mark.parametrize("kw", [dict(roughness=0.0), dict(roughness=1.5), dict(amplitude=-0.1),
                                dict(seed=-1), dict(size_exp=0)])
def test_terrain_validation(kw):
    args = dict(size_exp=5, roughness=0.5, amplitude=0.02, seed=0) | kw
    with pytest.raises(TerrainGenError):
        diamond_square(**args)


@pytest.mark.parametrize("kw,word", [(dict(n_cubes=5), "cubes"), (dict(bed_side=0.1), "bed-side"),
                                     (dict(dt=0.03), "dt"), (dict(amplitude_range=(0.02, 0.01)), "amplitude")])
def test_config_validation(kw, word):
    with pytest.raises(SimConfigError, match=word):
        SimConfig(**kw).validate()


def test_scoop_boxes_match_geometry_and_quaternion():
    g = ScoopGeometry()
    pts = g.surface_points()
    boxes = scoop_boxes(g, 0.004)
    # every surface point lies on the surface of some box (within the plate thickness), none inside the bucket
    lo = np.array([c - h for c, h in boxes])
    hi = np.array([c + h for c, h in boxes])
    on = ((pts[:, None] >= lo[None] - 1e-9) & (pts[:, None] <= hi[None] + 1e-9)).all(-1).any(-1)
    assert on.all()
    import sapien

    for ypr in [(0.3, 0.5, 0.1), (-2.0, 1.2, 0.0), (3.0, -0.7, -0.4)]:
        m = sapien.Pose([0, 0, 0], list(euler_to_quaternion(*ypr))).to_transformation_matrix()[:3, :3]
        assert np.allclose(m, rotation_matrices(*map(np.array, ypr)), atol=1e-6)


@pytest.fixture(scope="module")
def tiny_bed():
    cfg = SimConfig(**TINY)
    return cfg, run_bed(11, cfg)


def test_tiny_episode_moves_material_and_loses_nothing(tiny_bed):
    cfg, (info, eps) = tiny_bed
    assert info["simulator"]["sapien"] == "3.0.3" and info["rest"]["asleep"]
    assert len(eps) == 2
    moved_any = False
    for e in eps:
        pos, poses = e["positions"], e["tool_poses"]
        assert pos.dtype == np.float32 and pos.shape == (len(poses), 400, 3)
        assert poses.shape[1] == 6 and len(poses) <= cfg.max_steps + 1
        assert e["stats"]["n_lost"] == 0 and e["stats"]["n_flung"] == 0
        disp = np.linalg.norm(pos[-1] - pos[0], axis=1)
        # distance of each tracked cube (start) from the tool tip path in x-y
        d = np.linalg.norm(pos[0][:, None, :2] - poses[None, :, :2], axis=-1).min(1)
        far = d > 0.15
        assert far.sum() > 20 and np.mean(disp[far] < 0.003) > 0.95  # far from the tool: (almost) nothing moves
        if e["family"] == "pds":
            assert (disp > 0.01).sum() >= 5  # the scoop moves material
            moved_any = True
        # everything inside the walls, above the floor
        assert np.all(np.abs(pos[..., :2]) <= cfg.bed_side / 2 + 1e-3) and np.all(pos[..., 2] > 0)
    assert moved_any


def test_same_seed_is_bit_identical(tiny_bed):
    cfg, (info, eps) = tiny_bed
    info2, eps2 = run_bed(11, cfg)
    for a, b in zip(eps, eps2):
        assert np.array_equal(a["positions"], b["positions"])
        assert np.array_equal(a["tool_poses"], b["tool_poses"])
        assert a["params"] == b["params"]
    assert info["terrain"] == info2["terrain"]


def test_manifest_and_reader_agree(tiny_bed, tmp_path):
    cfg, (info, eps) = tiny_bed
    write_shard(tmp_path, "train", info, eps)
    m = build_manifest(tmp_path)
    assert m["totals"]["episodes"] == 2 and m["totals"]["beds"] == 1
    assert [e["n_frames"] for e in m["shards"][0]["episodes"]] == [len(e["tool_poses"]) for e in eps]
    r = WindowReader(tmp_path, history=2, future=3, include_flagged=True)
    wins = list(r)
    assert len(wins) == len(r) == sum(len(e["tool_poses"]) - 4 for e in eps)
    w = wins[1]
    e0 = eps[0]
    assert w["positions"].shape == (5, 400, 3) and w["tool_poses"].shape == (5, 6)
    assert np.array_equal(w["positions"], e0["positions"][1:6])
    assert np.array_equal(w["tool_poses"], e0["tool_poses"][1:6])
    assert w["episode"] == "train-0000011-0"


def test_revisits_cut_into_the_last_cut_and_draw_nothing_when_off():
    # TINY's thin bed and 10-step cap leave few pushes that fit (clear of the floor), and a bed fails when
    # 200 draws find none (seen with one CPU's physics in bed 11's third episode): these runs get a
    # thicker bed and 16 steps, where every draw measured fits at once
    roomy = TINY | dict(max_steps=16, n_cubes=800)
    _, eps_off = run_bed(11, SimConfig(**(roomy | dict(episodes_per_bed=3))))
    assert not any(e["stats"]["revisit"] for e in eps_off)
    _, eps_on = run_bed(11, SimConfig(**(roomy | dict(episodes_per_bed=4, p_revisit=1.0))))
    # the first cut has nothing to revisit, and the option draws no random number before it
    assert np.array_equal(eps_on[0]["positions"], eps_off[0]["positions"])
    revisits, last_cut = 0, None
    for e in eps_on:
        p = e["params"]
        if e["stats"]["revisit"]:
            revisits += 1
            assert abs(p["x"] - last_cut["x"]) <= REVISIT_OFFSET and abs(p["y"] - last_cut["y"]) <= REVISIT_OFFSET
            assert abs(math.remainder(p["yaw"] - last_cut["yaw"], 2 * math.pi)) <= REVISIT_YAW + 1e-9
        if e["mode"] != "dump":
            last_cut = p
    assert revisits >= 1 and not eps_on[0]["stats"]["revisit"]


def test_reader_joins_dataset_folders(tiny_bed, tmp_path):
    cfg, (info, eps) = tiny_bed
    a, b = tmp_path / "a", tmp_path / "b"
    for folder in (a, b):
        write_shard(folder, "train", info, eps)
        build_manifest(folder)
        (folder / "dataset.json").write_text(json.dumps({"config": SimConfig(**TINY).to_dict()}))
    one, both = WindowReader(a, history=2), WindowReader(f"{a}:{b}", history=2)
    assert len(both) == 2 * len(one) == 2 * len(list(one))
    assert dataset_plate_collision(f"{a}:{b}") == dataset_plate_collision(a)
    (b / "dataset.json").write_text(json.dumps({"config": SimConfig(**TINY, plate_thickness=0.003).to_dict()}))
    with pytest.raises(ValueError, match="different scoop plates"):
        dataset_plate_collision(f"{a}:{b}")
    with pytest.raises(FileNotFoundError, match="manifest"):
        WindowReader(f"{a}:{tmp_path / 'none'}")


def test_cli_runs_resumes_and_rejects_bad_options(tmp_path, capsys):
    out = tmp_path / "ds"
    common = ["--out", str(out), "--generator", "1", "--cubes", "350", "--bed-side", "0.26", "--episodes-per-bed", "1",
              "--max-steps", "10", "--tracked", "200", "--no-progress", "--no-heightmaps"]
    assert cli_simulate.main(["--episodes", "1"] + common) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["totals"]["episodes"] == 1 and m["seed_offset"] == 0
    capsys.readouterr()
    assert cli_simulate.main(["--episodes", "1"] + common) == 0  # resume: nothing left to do
    assert "1 already done, 0 to run" in capsys.readouterr().err
    # data made before a SimConfig field existed resume as if made with its default
    ds = json.loads((out / "dataset.json").read_text())
    del ds["config"]["p_revisit"]
    (out / "dataset.json").write_text(json.dumps(ds))
    assert cli_simulate.main(["--episodes", "1"] + common) == 0
    assert cli_simulate.main(["--episodes", "1", "--revisit", "0.5"] + common) == 2
    assert "p_revisit" in capsys.readouterr().err
    assert cli_simulate.main(["--episodes", "1", "--revisit", "1.5", "--out", str(tmp_path / "y")] + common[2:]) == 2
    assert "--revisit must be in [0, 1]" in capsys.readouterr().err
    assert cli_simulate.main(["--episodes", "0"] + common) == 2
    assert cli_simulate.main(["--episodes", "1"] + common + ["--cubes", "351"]) == 2
    assert "different settings" in capsys.readouterr().err
    assert cli_simulate.main(["--episodes", "1", "--split", "heldout", "--seed-offset", "5"] + common) == 2
    assert cli_simulate.main(["--episodes", "1", "--shard-index", "3", "--num-shards", "2"] + common) == 2
    err = capsys.readouterr().err
    assert "held-out" in err and "--shard-index" in err and "Traceback" not in err
    # the module entry point parses its own options and fails cleanly
    p = subprocess.run([sys.executable, "-m", "lgbnd.cli.simulate", "--bed-side", "0.1", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "bed-side" in p.stderr and "Traceback" not in p.stderr


def test_generator_2_draws_the_motions_that_dig_and_generator_1_is_unchanged(tmp_path):
    """Generator 2's scoops and pushes span the planners' range (inside its recorded box, nearly all outside
    generator 1's, full curls, high lifts, long drags) within its longer episodes; ``SimConfig()`` stays
    generator 1, as does data that records no generator; the data's generator names the box training keeps."""
    from lgbnd.sim.dataset import dataset_motions
    from lgbnd.sim.episode import Bed, generator_motions, propose

    assert SimConfig() == SimConfig.for_generator(1) and SimConfig().version == "lgbnd-sim/1"
    old = SimConfig().to_dict()
    del old["generator"]
    assert SimConfig.from_dict(old).generator == 1
    with pytest.raises(SimConfigError, match="--generator"):
        SimConfig.for_generator(3)
    cfg = SimConfig.for_generator(2)
    assert cfg.version == "lgbnd-sim/2" and cfg.max_steps >= 90 and cfg.p_revisit >= 0.5
    bed = Bed(5, cfg)
    rng = np.random.default_rng(0)
    box1, box2 = generator_motions(1)["pds"], generator_motions(2)["pds"]
    drawn = [propose(mode, rng, bed, bed.positions()) for mode in ["scoop"] * 40 + ["push"] * 10]
    values = [p.as_dict() for p, poses, _ in drawn]
    assert all(len(poses) - 1 <= cfg.max_steps for _, poses, _ in drawn)
    for v in values:
        assert all(box2[k][0] - 1e-12 <= v[k] <= box2[k][1] + 1e-12 for k in box2), v
    outside = [any(not box1[k][0] <= v[k] <= box1[k][1] for k in box1) for v in values]
    assert sum(outside) >= 0.9 * len(values)
    assert max(v["curl"] for v in values) > 1.3 and max(v["lift"] for v in values) > 0.08
    assert max(v["drag_length"] for v in values) > 0.2 and max(v["depth"] for v in values) > 0.05
    # a dataset's box is its generator's (the tiny fixture was made by generator 1)
    from pathlib import Path

    assert dataset_motions(Path(__file__).parent / "fixtures" / "tiny_sim") == generator_motions(1)


def test_a_killed_simulate_stops_its_workers(tmp_path):
    """SIGTERM to `lgbnd simulate` ends the worker processes too (a worker left behind would go on writing
    beds into the folder, with the settings of a command that no longer runs)."""
    import os
    import signal
    import time

    cmd = [sys.executable, "-m", "lgbnd.cli.simulate", "--out", str(tmp_path / "ds"), "--generator", "1", "--cubes",
           "350", "--bed-side", "0.26", "--episodes-per-bed", "1", "--max-steps", "10", "--tracked", "200",
           "--episodes", "40", "--workers", "2", "--no-progress", "--no-heightmaps"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def children() -> list[int]:
        out = []
        for entry in os.listdir("/proc"):
            try:
                if entry.isdigit() and int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1]) == proc.pid:
                    out.append(int(entry))
            except OSError:
                pass
        return out

    deadline = time.time() + 60
    while len(children()) < 3 and time.time() < deadline:  # the resource tracker and two workers
        time.sleep(0.2)
    workers = children()
    assert len(workers) >= 2, workers
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err, err
    time.sleep(0.5)
    alive = [w for w in workers if os.path.exists(f"/proc/{w}") and "Z" not in open(f"/proc/{w}/stat").read().rsplit(")", 1)[1].split()[:1]]
    assert not alive, alive


def test_too_few_max_steps_are_refused_per_generator_and_a_failed_search_names_the_step_limit(tmp_path, capsys):
    """8 steps fit almost none of either generator's pushes (every bed failed with "bed too small for the
    scoop?"): each generator's lower bound is what works, and a search that still fails names its cause."""
    from lgbnd.sim.episode import MOTIONS_OF_GENERATOR, STEP_LIMIT, Bed, no_motion_message, propose

    for generator, fewest in ((1, 10), (2, 14)):
        assert MOTIONS_OF_GENERATOR[generator].fewest_max_steps == fewest
        SimConfig.for_generator(generator, max_steps=fewest).validate()
        with pytest.raises(SimConfigError, match=rf"--max-steps must be in \[{fewest}, 200\] for generator {generator}"):
            SimConfig.for_generator(generator, max_steps=fewest - 1).validate()
    for generator in ("1", "2"):
        code = cli_simulate.main(["--out", str(tmp_path / generator), "--generator", generator, "--max-steps", "8",
                                  "--episodes", "1", "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2 and "--max-steps must be in" in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / generator).exists()
    # below the bound (propose does not validate), every draw is refused for its steps, and the message says so
    cfg = SimConfig(**(TINY | dict(max_steps=5)))
    bed = Bed(3, cfg)
    rejected: dict[str, int] = {}
    assert propose("push", np.random.default_rng(0), bed, bed.positions(), rejected=rejected, tries=50) is None
    assert sum(rejected.values()) == 50 and rejected[STEP_LIMIT] > 25
    message = no_motion_message(3, "push", rejected, cfg)
    assert "--max-steps 5 is too few for generator 1" in message and "too small" not in message
