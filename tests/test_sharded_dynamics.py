"""MPPI batches split over processes (lgbnd.plan.sharded): same predictions, same plans."""

import time

import numpy as np
import pytest
import torch

from conftest import random_model
from lgbnd.cli import main
from lgbnd.plan import ModelDynamics, ShardedDynamics, plan_mppi
from lgbnd.plan.sharded import split_by_work
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.trajectory import trajectory_poses
from lgbnd_types import Grid, Heightmap, TrajectoryParams

torch.set_num_threads(1)
RES = 0.025


@pytest.mark.parametrize("steps,shards", [([5, 5, 5, 5], 2), ([40, 1, 1, 1, 1], 2), ([3, 9, 2, 7, 7, 1, 4], 3),
                                          ([2], 4), ([0, 0, 0], 2), ([10, 10], 1)])
def test_split_by_work_is_contiguous_non_empty_and_balanced(steps, shards):
    parts = split_by_work(steps, shards)
    assert len(parts) == min(shards, len(steps))
    assert parts[0].start == 0 and parts[-1].stop == len(steps)
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:])) and all(p.stop > p.start for p in parts)
    work = [sum(steps[p]) for p in parts]
    # no cut could be moved by one path and make the largest shard smaller than that path allows
    assert max(work) <= sum(steps) / len(parts) + max(steps)


@pytest.fixture(scope="module")
def scene():
    data = np.full((12, 12), 0.05, np.float32) + np.eye(12, dtype=np.float32) * 0.01
    store = TerrainStore.from_heightmap(Heightmap(data, RES), depth=0.02, density=2e5, seed=1)
    target = Heightmap(np.full((12, 12), 0.05, np.float32), RES)
    paths = []
    for i, (x, y) in enumerate([(0.08, 0.1), (0.15, 0.2), (0.2, 0.12), (0.1, 0.22), (0.18, 0.08)]):
        params = TrajectoryParams.from_dict("pds", dict(x=x, y=y, yaw=0.5 * i, depth=0.02, attack=0.3,
                                                        drag_length=0.04 + 0.01 * i, drag_dz=0.0, curl=0.8, lift=0.03))
        paths.append(trajectory_poses(params, 0.06))
    paths.append(paths[0] + np.array([0, 0, 0.5, 0, 0, 0]))  # in the air: skipped
    return store, target, paths


@pytest.fixture(scope="module")
def model():
    return random_model()


@pytest.fixture(scope="module")
def sharded(model):
    with ShardedDynamics(model, shards=2) as dyn:
        yield dyn


def test_sharded_predictions_equal_one_process_in_the_batch_order(model, sharded, scene):
    store, target, paths = scene
    grid = Grid.of(target)
    one = ModelDynamics(model).predict(store, paths, grid)
    two = sharded.predict(store, paths, grid)
    assert two.skipped.tolist() == one.skipped.tolist() == [False] * 5 + [True]
    assert two.done.all() and two.holding.tolist() == one.holding.tolist()
    assert two.sample_steps == one.sample_steps == sum(len(p) - 1 for p in paths[:5])
    np.testing.assert_allclose(two.heightmaps, one.heightmaps, atol=1e-6, equal_nan=True)
    assert sharded.step_cost.seconds(carrying=False) > 0 and sharded.step_cost.seconds(carrying=True) is None


def test_a_passed_deadline_stops_every_shard(sharded, scene):
    store, target, paths = scene
    pred = sharded.predict(store, paths, Grid.of(target), deadline=time.perf_counter() - 1)
    assert pred.done.tolist() == [False] * 5 + [True]  # the worker read the same clock


def test_a_sharded_plan_is_the_one_process_plan(model, sharded, scene):
    store, target, _ = scene
    kw = dict(budget=None, iterations=2, batch_size=6, seed=4)
    a = plan_mppi(ModelDynamics(model), store, target, **kw)
    b = plan_mppi(sharded, store, target, **kw)
    assert (a.params, a.verdict, a.rollouts, a.batch_sizes) == (b.params, b.verdict, b.rollouts, b.batch_sizes)
    assert abs(a.score - b.score) < 1e-6


def test_closed_dynamics_runs_in_one_process(model, scene):
    store, target, paths = scene
    dyn = ShardedDynamics(model, shards=2)
    dyn.close()
    pred = dyn.predict(store, paths[:2], Grid.of(target))
    assert pred.done.all()
    with pytest.raises(ValueError, match="shards"):
        ShardedDynamics(model, shards=0)


def test_cli_plan_rejects_zero_shards(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["plan", "--terrain", "x.npz", "--target", "y.npz", "--budget", "1", "--shards", "0"])
    assert exit_.value.code == 2 and "--shards: must be >= 1, got 0" in capsys.readouterr().err
