"""The dynamics training recipe (training region, push-forward, carried-load prior, loss
weighting, normaliser floors) and the baselines every model is judged against."""

from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import random_model, scoop_path
from lgbnd.model.dynamics import PackedState
from lgbnd.learn.evaluation import RigidCarryDynamics, StaticDynamics, evaluate, evaluate_trajectories, load_episodes, load_windows
from lgbnd.model.features import Normalizer
from lgbnd.model.tool import ScoopGeometry, carry, held_mask, rigid_carry, tool_particles
from lgbnd.learn.training import (TrainConfig, dilate, moving_mask, pushforward_batch, step_loss, train_dynamics,
                            training_region, window_batch)

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_sim"


def _scoop_with_load(n_free: int = 200, seed: int = 0):
    """A pose, points inside the scoop at that pose (held) and points well away from it."""
    rng = np.random.default_rng(seed)
    geo = ScoopGeometry()
    pose = np.array([0.1, -0.2, 0.05, 0.7, 0.3, 0.05])
    local = rng.uniform([-geo.length, -geo.width / 2, 0.0], [0.0, geo.width / 2, geo.wall_height], (50, 3))
    inside = tool_particles(local, pose)
    far = rng.uniform(-1, 1, (n_free, 3)) + [3.0, 3.0, 0.0]
    return geo, pose, np.concatenate([inside, far])


def test_rigid_carry_moves_exactly_what_the_scoop_holds():
    geo, pose, pts = _scoop_with_load()
    nxt = pose + [0.01, -0.005, 0.008, 0.02, -0.04, 0.0]
    held, disp = rigid_carry(pts, pose, nxt, geo)
    assert held[:50].all() and not held[50:].any()
    np.testing.assert_array_equal(held, held_mask(pts, pose, geo))  # one rule for what is held
    np.testing.assert_allclose(pts[:50] + disp[:50], carry(pts[:50], pose, nxt), atol=1e-15)
    assert (disp[50:] == 0).all()
    # torch and numpy agree, per-point poses broadcast
    t_held, t_disp = rigid_carry(torch.from_numpy(pts), torch.from_numpy(pose).expand(len(pts), 6),
                                 torch.from_numpy(nxt).expand(len(pts), 6), geo)
    np.testing.assert_array_equal(t_held.numpy(), held)
    np.testing.assert_allclose(t_disp.numpy(), disp, atol=1e-15)


def test_rigid_carry_baseline_leaves_everything_else_bit_identical():
    geo, pose, pts = _scoop_with_load()
    h = 3
    poses = torch.from_numpy(np.stack([pose] * (h + 1) + [pose + [0.01, 0, 0.01, 0, 0, 0]]))[None]
    state = PackedState(torch.from_numpy(pts), torch.zeros(len(pts), h, 3), torch.zeros(len(pts), dtype=torch.long), 1)
    out = RigidCarryDynamics(h, geo).step(state, poses)
    assert torch.equal(out.state.pos[50:], state.pos[50:])
    np.testing.assert_allclose((out.state.pos[:50] - state.pos[:50]).numpy(), [[0.01, 0, 0.01]] * 50, atol=1e-12)
    assert out.active_per_sample.tolist() == [50]
    assert torch.equal(out.state.hist[:50, -1], torch.tensor([[0.01, 0, 0.01]]).expand(50, 3).float())


def test_carry_prior_is_the_prediction_of_a_network_that_outputs_zero(store):
    model = random_model("full", carry_prior=True)
    with torch.no_grad():  # residual 0: the model's displacement is the rigid-carry prior
        model.gnn.decoder[-1].weight.zero_()
        model.gnn.decoder[-1].bias.zero_()
    path = scoop_path(steps=2)
    poses = torch.from_numpy(np.stack([path[0]] * 3 + list(path[:2])))[None]  # the scoop in the bed, moving
    pos = torch.from_numpy(store.positions)
    state = PackedState(pos, torch.zeros(len(pos), 3, 3), torch.zeros(len(pos), dtype=torch.long), 1)
    out = model.step(state, poses)
    held, disp = rigid_carry(pos, poses[0, 3], poses[0, 4], model.scoop)
    assert held.sum() > 5
    np.testing.assert_allclose((out.state.pos - pos).numpy(), disp.numpy(), atol=1e-6)
    assert model.gnn_config.node_in == random_model("full").gnn_config.node_in + 3


def test_dilation_is_every_particle_within_the_margin_of_a_masked_one_in_its_sample():
    rng = np.random.default_rng(1)
    pos = torch.from_numpy(rng.uniform(0, 0.2, (600, 3)))
    sample = torch.from_numpy(np.repeat([0, 1], 300))
    state = PackedState(pos, torch.zeros(600, 3, 3), sample, 2)
    mask = torch.zeros(600, dtype=torch.bool)
    mask[[3, 40, 310]] = True
    got = dilate(state, mask, 0.03)
    d = torch.cdist(pos, pos[mask])
    same = sample[:, None] == sample[mask][None]
    expect = ((d <= 0.03) & same).any(dim=1)
    assert torch.equal(got, expect) and 5 < int(got.sum()) < 300


def test_window_weighting_counts_each_window_once():
    class Fixed:
        def predict_normalized(self, g):
            return g.pred

        def normalized_target(self, g, target):
            return target

    g = type("G", (), {})()
    g.active = torch.arange(101)
    g.pred = torch.zeros(101, 3)
    target = torch.cat([torch.full((1, 3), 2.0), torch.zeros(100, 3)])  # one bad particle alone in window 0
    state = PackedState(torch.zeros(101, 3), torch.zeros(101, 3, 3), torch.tensor([0] + [1] * 100), 2)
    assert step_loss(Fixed(), g, target, state, "window").item() == pytest.approx(2.0)  # (4 + 0) / 2
    assert step_loss(Fixed(), g, target, state, "particle").item() == pytest.approx(4.0 / 101)


def test_normaliser_floor_keeps_a_constant_feature_from_being_amplified():
    x = torch.cat([torch.randn(100, 1), torch.zeros(100, 1)], dim=1)
    assert Normalizer.from_samples(x, 1e-3).std[1] == pytest.approx(1e-3)
    assert Normalizer.from_samples(x, 1e-3).normalize(torch.tensor([[0.0, 1e-4]]))[0, 1] == pytest.approx(0.1)


def _windows(future=2, n=4):
    return load_windows(FIXTURE, history=3, horizon=future, max_windows=n, stride=3)


def test_training_region_holds_the_proposal_and_the_moving_set():
    model = random_model("learned")
    cfg = TrainConfig(data=str(FIXTURE), out="unused", region="proposer")
    state, poses, nxt = window_batch(_windows(), 3, "cpu")
    moving = moving_mask(state, nxt, cfg.moving_threshold)
    region = training_region(model, state, poses, moving, cfg)
    proposed = model.proposer(model.view(state, poses))
    assert torch.equal(region, proposed | moving) and moving.any() and (proposed & ~moving).any()
    cfg.region = "moving"
    assert torch.equal(training_region(model, state, poses, moving, cfg), dilate(state, moving, cfg.margin))


def test_pushforward_state_is_the_model_step_and_the_truth_one_frame_later():
    model = random_model("learned")
    cfg = TrainConfig(data=str(FIXTURE), out="unused", region="proposer")
    windows = _windows()
    state, poses, nxt = window_batch(windows, 3, "cpu")
    pushed, poses1, nxt1 = pushforward_batch(model, windows, cfg, noise=0.0)
    region = training_region(model, state, poses, moving_mask(state, nxt, cfg.moving_threshold), cfg)
    expect = model.step(state, poses, active_mask=region).state
    assert torch.equal(pushed.pos, expect.pos) and torch.equal(pushed.hist, expect.hist)
    assert not torch.equal(pushed.pos, state.pos)  # the model moved something
    _, poses_b, nxt_b = window_batch(windows, 3, "cpu", offset=1)
    assert torch.equal(poses1, poses_b) and torch.equal(nxt1, nxt_b)
    assert torch.equal(poses1[:, :-1], poses[:, 1:])  # one frame later


def test_the_new_recipe_trains_and_its_checkpoint_reloads(tmp_path):
    cfg = TrainConfig(data=str(FIXTURE), out=str(tmp_path / "run"), steps=12, batch=2, stats_batches=2,
                      shuffle_buffer=8, checkpoint_every=6, region="proposer", pushforward=0.5, noise=1e-3,
                      loss_weighting="window", feature_floor=1e-3, gnn={"carry_prior": True})
    from lgbnd.model.checkpoint import load_checkpoint

    model = load_checkpoint(train_dynamics(cfg, progress=False))
    assert model.gnn_config.carry_prior
    assert float(model.normalizers["node"].std.min()) >= 1e-3 - 1e-9
    log = (tmp_path / "run" / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("step,loss") and [r.split(",")[0] for r in log[1:]] == ["10", "12"]
    with pytest.raises(ValueError, match="region"):
        train_dynamics(TrainConfig(data=str(FIXTURE), out=str(tmp_path / "bad"), region="future"), progress=False)


def test_baselines_on_windows_and_whole_trajectories():
    windows = _windows(future=4, n=6)
    still = evaluate(StaticDynamics(3), windows, "still")
    carried = evaluate(RigidCarryDynamics(3), windows, "carry")
    # nothing moves: on unchanged cells its error is the simulator's change there, at most 1 mm
    assert still.mean_roi == 0 and 0 < still.false_motion_mm <= 1.0
    assert carried.heightmap_l1_mm != still.heightmap_l1_mm
    episodes = load_episodes(FIXTURE, 3)
    t_still = evaluate_trajectories(StaticDynamics(3), episodes, "still")
    # nothing moves: the final error of moved particles is their whole displacement
    moved = [np.linalg.norm(e["positions"][-1] - e["positions"][0], axis=1) for e in episodes]
    assert t_still.final_moving_mm == pytest.approx(np.mean([m[m > 1e-3].mean() * 1000 for m in moved]), rel=1e-5)
    assert t_still.steps == sum(len(e["positions"]) - 1 for e in episodes)
    # a cut into the last cut is scored apart from the other cuts of its mode
    assert not any(e["revisit"] for e in episodes)
    marked = [dict(e, revisit=True) if i == 0 else e for i, e in enumerate(episodes)]
    t_marked = evaluate_trajectories(StaticDynamics(3), marked, "still")
    assert f"{episodes[0]['mode']} revisit" in t_marked.by_mode and t_marked.heightmap_l1_mm == t_still.heightmap_l1_mm


def test_the_dynamics_checkpoint_keeps_its_proposers_training_record(tmp_path):
    from lgbnd.model.checkpoint import read_config
    from lgbnd.learn.training import train_roi

    small = dict(data=str(FIXTURE), batch=2, stats_batches=2, shuffle_buffer=8, checkpoint_every=5)
    roi = train_roi(TrainConfig(out=str(tmp_path / "roi"), steps=3, **small), base=None, progress=False)
    dyn = train_dynamics(TrainConfig(out=str(tmp_path / "dyn"), steps=3, **small), base=str(roi), progress=False)
    extra = read_config(dyn)["extra"]
    assert extra["steps_roi"] == 3 and extra["train_roi"]["out"] == str(tmp_path / "roi") and extra["steps"] == 3
