"""Invariances and locality of the localized step, batching, and rollouts."""

import numpy as np
import pytest
import torch

from conftest import random_model, scoop_path
from lgbnd.model.dynamics import PackedState
from lgbnd.model.rollout import execute, rollout
from lgbnd.model.terrain import TerrainStore


def _shifted_store(store: TerrainStore, shift: np.ndarray) -> TerrainStore:
    return TerrainStore(store.positions + shift, history=store.history_length)


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return points @ rot.T


@pytest.mark.parametrize("kind, carry_prior", [("learned", False), ("geo", False), ("full", False), ("learned", True)])
@pytest.mark.parametrize("shift", [(0.0, 0.0, 100.0), (0.0, 0.0, -100.0), (3.7, -12.25, 0.4), (500.0, 300.0, 0.0)])
def test_translation_invariance(store, kind, carry_prior, shift):
    # Two steps: the invariance is a property of each step; over long rollouts an untrained
    # model is chaotic and float64 rounding of the shift (1e-14 m) can flip a k-NN near-tie.
    from lgbnd.model.tool import PlateCollision

    model = random_model(kind, carry_prior=carry_prior)
    if carry_prior:  # as shipped: the carried-load prior and solid plates
        model.plate_collision = PlateCollision()
    shift = np.array(shift)
    path = scoop_path(steps=2)
    base = rollout(model, store, [path])
    moved = rollout(model, _shifted_store(store, shift), [path + np.r_[shift, 0, 0, 0]])
    assert base.active_counts.min() > 0
    np.testing.assert_array_equal(base.active_counts, moved.active_counts)
    np.testing.assert_array_equal(base.ids[0], moved.ids[0])
    np.testing.assert_allclose(moved.positions[0] - shift, base.positions[0], atol=2e-6)
    # the prediction actually moved particles: the test is not vacuous
    assert np.abs(base.positions[0] - store.positions[base.ids[0]]).max() > 1e-4


@pytest.mark.parametrize("kind, angle", [("learned", 0.9), ("learned", np.pi / 2), ("full", np.pi / 2), ("geo", -np.pi)])
def test_yaw_rotation_invariance(store, kind, angle):
    # Two steps and quarter turns for the large full graph: local float32 coordinates of the
    # rotated scene equal the originals up to rounding, and a rare k-NN near-tie could flip.
    model = random_model(kind)
    path = scoop_path(steps=2)
    rotated_path = path.copy()
    rotated_path[:, :3] = _rotate(path[:, :3], angle)
    rotated_path[:, 3] += angle
    base = rollout(model, store, [path])
    rot = rollout(model, TerrainStore(_rotate(store.positions, angle)), [rotated_path])
    np.testing.assert_array_equal(base.active_counts, rot.active_counts)
    b = dict(zip(base.ids[0].tolist(), _rotate(base.positions[0], angle)))
    r = dict(zip(rot.ids[0].tolist(), rot.positions[0]))
    common = sorted(set(b) & set(r))
    # ids are the same particles (same order in both stores); crops differ only at the box edge
    assert len(common) > 0.9 * len(b)
    np.testing.assert_allclose(np.array([r[i] for i in common]), np.array([b[i] for i in common]), atol=2e-6)


def test_z_feature_ablation_is_not_translation_invariant(store):
    model = random_model("learned", node_features="z")
    path = scoop_path()
    base = rollout(model, store, [path])
    shift = np.array([0.0, 0.0, 100.0])
    moved = rollout(model, _shifted_store(store, shift), [path + np.r_[shift, 0, 0, 0]])
    assert np.abs((moved.positions[0] - shift) - base.positions[0]).max() > 1e-4


def test_particles_outside_roi_are_bit_identical(store):
    model = random_model("learned")
    before = store.positions.copy()
    counts = execute(model, store, scoop_path(steps=4))
    changed = np.flatnonzero((store.positions != before).any(axis=1))
    assert 0 < changed.size <= sum(counts)
    assert changed.size < 0.5 * len(store)
    # every particle that changed was within the proposer's reach of a tip position
    tips = scoop_path(steps=4)[:, :2]
    dist = np.linalg.norm(before[changed, None, :2] - tips[None], axis=-1).min(axis=1)
    assert dist.max() <= model.proposer.reach


@pytest.mark.parametrize("kind", ["learned", "geo", "full"])
def test_batched_equals_one_by_one(store, kind):
    model = random_model(kind, diameter=0.12)
    paths = [scoop_path(0.15, 0.2, 0.1, steps=3), scoop_path(0.25, 0.15, 2.0, steps=6), scoop_path(0.2, 0.25, -1.0, 5)]
    batched = rollout(model, store, paths)
    sizes = set()
    for b, path in enumerate(paths):
        single = rollout(model, store, [path])
        np.testing.assert_array_equal(single.ids[0], batched.ids[b])
        n = len(path) - 1
        np.testing.assert_array_equal(single.active_counts[0, :n], batched.active_counts[b, :n])
        np.testing.assert_allclose(single.positions[0], batched.positions[b], atol=1e-6)
        sizes.add(int(batched.active_counts[b, 0]))
        assert (batched.active_counts[b, n:] == -1).all()
    if kind != "full":
        assert len(sizes) > 1  # different RoI sizes were packed together


def test_store_history_follows_steps(store):
    model = random_model("geo", diameter=0.08)
    path = scoop_path(steps=3)
    execute(model, store, path)
    assert 0 < store.tracked_count < len(store)
    # after H more steps without motion nothing carries history any more
    for _ in range(model.history):
        store.apply(np.empty(0, np.int64), np.empty((0, 3)))
    assert store.tracked_count == 0


def test_rollout_rejects_bad_paths(store):
    model = random_model("geo")
    with pytest.raises(ValueError, match="paths\\[0\\]"):
        rollout(model, store, [np.zeros((1, 6))])
    with pytest.raises(ValueError, match="at least one"):
        rollout(model, store, [])


def test_rollout_heightmap_shows_the_change(store):
    model = random_model("learned")
    result = rollout(model, store, [scoop_path(steps=6)])
    before = store.heightmap(0.025, (0.0, 0.0), (16, 16))
    after = result.heightmap(store, 0, 0.025, (0.0, 0.0), (16, 16))
    diff = np.nan_to_num(after.data - before.data)
    assert np.abs(diff).max() > 1e-4
    assert (np.isnan(after.data) == np.isnan(before.data)).mean() > 0.9


def test_step_on_cuda_matches_cpu(store):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    model = random_model("learned")
    cpu = rollout(model, store, [scoop_path()])
    gpu = rollout(model.to("cuda"), store, [scoop_path()])
    np.testing.assert_allclose(cpu.positions[0], gpu.positions[0], atol=1e-5)


def test_rollout_records_steps_only_when_asked(store):
    model = random_model("geo", diameter=0.1)
    paths = [scoop_path(steps=3), scoop_path(0.25, 0.2, 1.0, steps=5)]
    res = rollout(model, store, paths, record=[False, True])
    assert res.steps[0] == [] and len(res.steps[1]) == 5
    np.testing.assert_array_equal(res.steps[1][-1], res.positions[1])
    plain = rollout(model, store, paths)
    assert plain.steps is None
    np.testing.assert_array_equal(plain.positions[1], res.positions[1])


def test_rollout_carries_held_particles_and_stops_at_the_deadline(store):
    import time

    model = random_model("geo", diameter=0.1)
    path = scoop_path(steps=4)
    held = store.crop(np.array([0.1, 0.1]), np.array([0.12, 0.12]))[:5]
    res = rollout(model, store, [path], carried=(held, np.r_[0.11, 0.11, 0.2, 0, 0, 0]))
    assert np.array_equal(res.ids[0][-5:], held)
    # carried particles start at the path's first pose, not where they were
    assert np.linalg.norm(res.positions[0][-5:, :2] - path[0, :2], axis=1).max() < 0.2
    late = rollout(model, store, [path], deadline=time.perf_counter() - 1)
    assert not late.done[0] and (late.active_counts == -1).all()


@pytest.mark.parametrize("kind", ["learned", "geo"])
def test_a_tool_out_of_reach_moves_nothing_and_calls_no_network(store, kind, monkeypatch):
    model = random_model(kind)
    far = scoop_path(x=50.0, y=50.0, steps=2)  # 70 m from the bed
    calls = []
    monkeypatch.setattr(model.proposer, "forward", lambda view: calls.append("proposer"))
    monkeypatch.setattr(model.gnn, "forward", lambda *a: calls.append("gnn"))
    pos = torch.from_numpy(store.positions)
    hist = torch.rand(len(pos), model.history, 3)
    state = PackedState(pos, hist, torch.zeros(len(pos), dtype=torch.long), 1)
    out = model.step(state, torch.from_numpy(np.stack([far[0]] * model.history + list(far[:2])))[None])
    assert calls == [] and out.active.numel() == 0 and out.active_per_sample.tolist() == [0]
    assert torch.equal(out.state.pos, pos)
    assert torch.equal(out.state.hist[:, :-1], hist[:, 1:]) and (out.state.hist[:, -1] == 0).all()


def _in_the_air(path: np.ndarray, dz: float = 0.5) -> np.ndarray:
    return path + np.array([0, 0, dz, 0, 0, 0])


def test_the_contact_gate_keeps_a_scoop_in_the_air_from_moving_anything(store, monkeypatch):
    """Above the bed (but within the proposer's x-y reach) the scoop moves nothing and costs no network call."""
    from pathlib import Path

    from lgbnd.model.checkpoint import load_checkpoint

    model = load_checkpoint(Path(__file__).parents[1] / "models" / "lgbnd-sapien-v1").eval()  # the shipped proposer
    path = _in_the_air(scoop_path(steps=4))
    model.contact_gate = False
    ungated = rollout(model, store, [path])
    assert (ungated.active_counts[0] > 0).all()  # the proposer alone hands the GNN particles to move
    model.contact_gate = True
    calls = []
    monkeypatch.setattr(model.gnn, "forward", lambda *a: calls.append("gnn"))
    gated = rollout(model, store, [path])
    assert calls == [] and (gated.active_counts[0] == 0).all()
    np.testing.assert_array_equal(gated.positions[0], store.positions[gated.ids[0]])


def test_the_contact_gate_changes_nothing_in_contact_and_gates_samples_one_by_one(store):
    model = random_model("learned")
    dig = scoop_path(steps=4)
    model.contact_gate = False
    alone = rollout(model, store, [dig])
    model.contact_gate = True
    mixed = rollout(model, store, [dig, _in_the_air(dig)])
    assert np.array_equal(mixed.ids[0], alone.ids[0])
    np.testing.assert_allclose(mixed.positions[0], alone.positions[0], rtol=0, atol=1e-7)
    assert (mixed.active_counts[0] == alone.active_counts[0]).all() and (mixed.active_counts[1] == 0).all()
    np.testing.assert_array_equal(mixed.positions[1], store.positions[mixed.ids[1]])


def test_particles_in_motion_keep_a_step_live_with_the_scoop_away(store):
    model = random_model("learned")
    path = _in_the_air(scoop_path(steps=2))
    pos = torch.from_numpy(store.positions)
    still = torch.zeros(len(pos), model.history, 3)
    falling = still.clone()
    falling[:5, -1, 2] = -0.01  # five particles fell 1 cm in the last step
    poses = torch.from_numpy(np.stack([path[0]] * model.history + list(path[:2])))[None]
    for hist, live in ((still, False), (falling, True)):
        state = PackedState(pos, hist, torch.zeros(len(pos), dtype=torch.long), 1)
        assert model.live_samples(model.view(state, poses), state, poses).tolist() == [live]


def test_points_end_a_step_outside_the_plates_on_the_side_they_came_from():
    from lgbnd.model.tool import PlateCollision, ScoopGeometry, push_out_of_plates

    g, c = ScoopGeometry(), PlateCollision(plate_thickness=0.004, clearance=0.006)
    before = np.array([
        [-0.04, 0.0, -0.02],  # below the bottom plate ...
        [-0.04, 0.0, 0.02],  # ... and inside the bucket, both ending 1 mm from the plate
        [-0.04, 0.0, -0.02],  # swept past by the plate: below before, inside after
        [-0.04, 0.06, 0.02],  # outside the left wall
        [-0.12, 0.0, 0.02],  # behind the back wall
        [0.05, 0.0, 0.02],  # in front of the opening: untouched
    ])
    after = np.array([
        [-0.04, 0.0, -0.001],
        [-0.04, 0.0, 0.001],
        [-0.04, 0.0, 0.003],
        [-0.04, 0.043, 0.02],
        [-0.083, 0.0, 0.02],
        [0.02, 0.0, 0.02],
    ])
    out = push_out_of_plates(after, before, g, c)
    np.testing.assert_allclose(out[:, 2][:3], [-0.010, 0.006, -0.010], atol=2e-6)
    assert out[3, 1] == pytest.approx(0.05, abs=2e-6) and out[4, 0] == pytest.approx(-0.09, abs=2e-6)
    np.testing.assert_array_equal(out[5], after[5])
    np.testing.assert_array_equal(np.delete(out, [0, 1, 2], 0)[:, 2], np.delete(after, [0, 1, 2], 0)[:, 2])
    torch_out = push_out_of_plates(torch.from_numpy(after), torch.from_numpy(before), g, c)
    np.testing.assert_array_equal(torch_out.numpy(), out)


def test_a_step_never_leaves_a_particle_inside_a_plate(store):
    """With the plates solid, no particle near the scoop ends a step inside one; without, some do."""
    from lgbnd.model.tool import PlateCollision, to_tool_frame

    model = random_model("full")
    path = scoop_path(steps=4)
    collision = PlateCollision()

    def inside(positions, pose):
        local = to_tool_frame(positions, pose)
        for axis, lo, hi, extent in collision.plates(model.scoop):
            m = (local[:, axis] > lo + 1e-9) & (local[:, axis] < hi - 1e-9)
            for a, elo, ehi in extent:
                m &= (local[:, a] > elo + 1e-9) & (local[:, a] < ehi - 1e-9)
            if m.any():
                return True
        return False

    free = rollout(model, store, [path], record=[True])
    model.plate_collision = collision
    solid = rollout(model, store, [path], record=[True])
    assert len(solid.steps[0]) == len(path) - 1
    assert any(inside(p, pose) for p, pose in zip(free.steps[0], path[1:]))
    assert not any(inside(p, pose) for p, pose in zip(solid.steps[0], path[1:]))
