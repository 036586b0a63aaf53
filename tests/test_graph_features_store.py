"""Graph builders, normals, the terrain store and checkpoints."""

import json

import numpy as np
import pytest
import torch

from conftest import random_model, scoop_path
from lgbnd.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from lgbnd.model.features import estimate_normals
from lgbnd.model.graph import knn_graph
from lgbnd.model.rollout import rollout
from lgbnd.model.terrain import FALLBACK_DENSITY, TerrainStore, surface_density
from lgbnd_types import TerrainError


def _cloud(n, seed, scale=0.1):
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.random((n, 3)) * scale).float()


def test_torch_and_kdtree_graphs_agree_and_respect_rules():
    pos = torch.cat([_cloud(400, 0), _cloud(250, 1)])
    batch = torch.cat([torch.zeros(400), torch.ones(250)]).long()
    is_tool = torch.zeros(650, dtype=torch.bool)
    is_tool[380:400] = True
    is_tool[600:] = True
    s1, r1 = knn_graph(pos, batch, 0.02, 6, is_tool, method="torch")
    e1 = set(zip(s1.tolist(), r1.tolist()))
    assert len(e1) > 1000
    for method in ("kdtree", "dense"):
        s2, r2 = knn_graph(pos, batch, 0.02, 6, is_tool, method=method)
        assert set(zip(s2.tolist(), r2.tolist())) == e1, method
        assert torch.equal(r2, torch.sort(r2).values)  # grouped by receiver
    assert not (is_tool[s1] & is_tool[r1]).any()
    assert (batch[s1] == batch[r1]).all()
    assert ((pos[s1] - pos[r1]).norm(dim=1) <= 0.02 + 1e-7).all()
    assert torch.bincount(r1, minlength=650).max() <= 6
    assert (s1 != r1).all()
    # the kept neighbours are the nearest: brute force check for one receiver
    i = 17
    d = (pos[:400] - pos[i]).norm(dim=1)
    d[i] = np.inf
    nearest = set(torch.argsort(d)[:6].tolist()) if (d < 0.02).sum() >= 6 else set((d < 0.02).nonzero().flatten().tolist())
    assert set(s1[r1 == i].tolist()) == nearest


def _slab(nx=12, ny=12, nz=5, spacing=0.0125, seed=0):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    pts = g * spacing + rng.uniform(-0.1, 0.1, g.shape) * spacing
    return torch.from_numpy(pts).float(), g


def test_normals_of_a_flat_slab_point_out_of_its_faces():
    pos, g = _slab()
    normals = estimate_normals(pos, torch.zeros(len(pos), dtype=torch.long), k=12, radius=0.03)
    interior_xy = (g[:, 0] >= 2) & (g[:, 0] <= 9) & (g[:, 1] >= 2) & (g[:, 1] <= 9)
    top = interior_xy & (g[:, 2] == 4)
    bottom = interior_xy & (g[:, 2] == 0)
    assert (normals[top, 2] > 0.9).all()
    assert (normals[bottom, 2] < -0.9).all()
    assert torch.allclose(normals.norm(dim=1)[top], torch.ones(int(top.sum())), atol=1e-5)
    # translation of the whole slab changes nothing
    shifted = estimate_normals(pos + torch.tensor([5.0, -3.0, 100.0]), torch.zeros(len(pos), dtype=torch.long), 12, 0.03)
    assert torch.allclose(shifted[top], normals[top], atol=2e-2)


def test_store_crop_matches_brute_force_before_and_after_moves(store):
    rng = np.random.default_rng(0)
    for _ in range(5):
        lo = rng.uniform(-0.05, 0.3, 2)
        hi = lo + rng.uniform(0.0, 0.2, 2)
        p = store.positions
        truth = np.flatnonzero(np.all((p[:, :2] >= lo) & (p[:, :2] <= hi), axis=1))
        assert np.array_equal(store.crop(lo, hi), truth)
        ids = rng.choice(len(store), 200, replace=False)
        store.apply(ids, store.positions[ids] + rng.normal(0, 0.03, (200, 3)))
    assert store.tracked_count > 0


def test_store_rebuckets_after_large_moves():
    s = TerrainStore(np.random.default_rng(0).random((20_000, 3)))
    ids = np.arange(15_000)
    s.apply(ids, s.positions[ids] + [0.5, 0.5, 0.0])  # many leave their bucket -> rebuild
    lo, hi = np.array([0.6, 0.6]), np.array([1.2, 1.2])
    truth = np.flatnonzero(np.all((s.positions[:, :2] >= lo) & (s.positions[:, :2] <= hi), axis=1))
    assert np.array_equal(s.crop(lo, hi), truth)


def test_checkpoint_round_trip_gives_identical_predictions(store, tmp_path):
    model = random_model("learned")
    before = rollout(model, store, [scoop_path()])
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")
    after = rollout(loaded, store, [scoop_path()])
    assert np.array_equal(before.positions[0], after.positions[0])


def test_checkpoint_rejects_bad_files(tmp_path):
    model = random_model("geo")
    path = save_checkpoint(model, tmp_path / "ckpt")
    cfg = json.loads((path / "config.json").read_text())
    with pytest.raises(CheckpointError, match="missing config.json"):
        load_checkpoint(tmp_path / "nothing")
    cfg_v = dict(cfg, version=99)
    (path / "config.json").write_text(json.dumps(cfg_v))
    with pytest.raises(CheckpointError, match="version 99 is not supported"):
        load_checkpoint(path)
    cfg_s = json.loads(json.dumps(cfg))
    cfg_s["gnn"]["hidden"] = 32
    (path / "config.json").write_text(json.dumps(cfg_s))
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(path)
    cfg_b = json.loads(json.dumps(cfg))
    cfg_b["gnn"]["node_features"] = "colour"
    (path / "config.json").write_text(json.dumps(cfg_b))
    with pytest.raises(CheckpointError, match="node_features"):
        load_checkpoint(path)
    cfg_d = dict(cfg, terrain={"density": -1})
    (path / "config.json").write_text(json.dumps(cfg_d))
    with pytest.raises(CheckpointError, match="terrain.density"):
        load_checkpoint(path)


def test_checkpoint_records_the_training_density(tmp_path):
    model = random_model("geo")
    assert model.terrain_density is None and model.fill_density == FALLBACK_DENSITY
    model.terrain_density = 2.5e5
    loaded = load_checkpoint(save_checkpoint(model, tmp_path / "ckpt"))
    assert loaded.terrain_density == loaded.fill_density == 2.5e5
    from lgbnd.model.roi import RoIConfig

    assert loaded.with_proposer(RoIConfig(kind="full")).fill_density == 2.5e5


@pytest.mark.parametrize("density", [2.8e5, 1e6])
def test_surface_density_measures_a_random_packing(density):
    rng = np.random.default_rng(0)
    n = int(density * 0.4 * 0.4 * 0.06)
    points = rng.uniform([0, 0, 0], [0.4, 0.4, 0.06], (n, 3))
    assert surface_density(points) == pytest.approx(density, rel=0.2)
    with pytest.raises(TerrainError, match="deeper|more than"):
        surface_density(points * [1, 1, 0.1])  # a 6 mm film: no cell deep enough


def test_store_memory_follows_particles_not_extent():
    """An outlier 10 km away adds one bucket, not a 10 km grid; crops still match brute force."""
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([0, 0, 0], [0.3, 0.3, 0.05], (3000, 3)), [[1e4, 1e4, 0.0], [-50.0, 7.0, 0.0]]])
    store = TerrainStore(pts)
    assert store._cell_start.size <= len(pts) + 1 and store._nx * store._ny > 1e10
    boxes = [((0.05, 0.05), (0.12, 0.2)), ((-1e5, -1e5), (1e5, 1e5)), ((0.1, -1.0), (0.11, 2e4)), ((5.0, 5.0), (6.0, 6.0))]
    for lo, hi in boxes:  # small boxes walk rows; tall ones test the occupied cells instead
        lo, hi = np.array(lo), np.array(hi)
        expected = np.flatnonzero(np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1))
        assert np.array_equal(store.crop(lo, hi), expected)
