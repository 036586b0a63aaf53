"""MPPI planner, heuristic baseline, task loop and the `lgbnd plan` CLI (fast)."""

import dataclasses
import re
import time

import numpy as np
import pytest
import torch

from conftest import random_model
from lgbnd.cli import main
from lgbnd.plan.heuristic import YAWS, heuristic_candidates, plan_heuristic
from lgbnd.io import save_heightmap
from lgbnd.plan import (
    BatchPrediction,
    Candidate,
    ExcessPrior,
    ModelDynamics,
    ModelExecutor,
    Observation,
    ParamSpace,
    PlanningError,
    Scorer,
    StepCost,
    Workspace,
    affordable_batch,
    beats_doing_nothing,
    current_heightmap,
    describe,
    heightmap_l1,
    mppi_update,
    plan_mppi,
    receding_horizon,
    run_task,
    scored_cells,
    tool_path,
)
from lgbnd.model.rollout import rollout
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry, held_mask, tool_particles
from lgbnd.model.trajectory import trajectory_poses
from lgbnd_types import FAMILIES, Grid, Heightmap, TrajectoryParams

torch.set_num_threads(1)
RES = 0.025
N = 20
MOUND = (slice(8, 11), slice(4, 9))  # rows y 0.200..0.275 m, columns x 0.100..0.225 m


def toy_terrain(mound: float = 0.02) -> Heightmap:
    data = np.full((N, N), 0.05, np.float32)
    data[MOUND] += mound
    return Heightmap(data, RES)


def flat_target() -> Heightmap:
    return Heightmap(np.full((N, N), 0.05, np.float32), RES)


def toy_store(hm: Heightmap) -> TerrainStore:
    return TerrainStore.from_heightmap(hm, depth=0.03, density=2e5, seed=1, jitter=0.0)


def sweep(heights: np.ndarray, grid: Grid, path: np.ndarray, width: float = 0.08) -> np.ndarray:
    """The toy truth: the scoop's front edge cuts every cell it passes below, down to the tip."""
    ny, nx = grid.shape
    cx = grid.origin[0] + (np.arange(nx) + 0.5) * grid.resolution
    cy = grid.origin[1] + (np.arange(ny) + 0.5) * grid.resolution
    X, Y = np.meshgrid(cx, cy)
    dx = X[None] - path[:, 0, None, None]
    dy = Y[None] - path[:, 1, None, None]
    c, s = np.cos(path[:, 3])[:, None, None], np.sin(path[:, 3])[:, None, None]
    fwd, side = dx * c + dy * s, -dx * s + dy * c
    hit = (np.abs(fwd) <= grid.resolution / 2) & (np.abs(side) <= width / 2)
    cut = np.where(hit, path[:, 2, None, None], np.inf).min(0)
    return np.minimum(heights, cut)


class SweepDynamics:
    """Scripted dynamics, an exact stand-in for the toy truth; records what it was asked."""

    def __init__(self):
        self.scoop = ScoopGeometry()
        self.calls = []

    def predict(self, store, paths, grid, *, carried=None, deadline=None):
        self.calls.append((list(paths), carried))
        now = current_heightmap(store, grid, carried)
        maps = np.stack([sweep(now, grid, p) for p in paths]).astype(np.float32)
        removed = np.nansum(np.maximum(now[None] - maps, 0), axis=(1, 2)) > 0
        return BatchPrediction(maps, removed, np.ones(len(paths), bool))


class SweepExecutor:
    """The toy world: a heightmap changed by the toy truth (dumps change nothing)."""

    def __init__(self, hm: Heightmap):
        self.hm, self.holding = hm, False

    def observe(self):
        return Observation(toy_store(self.hm), self.holding, None)

    def execute(self, poses, family, params=None):
        if family == "pds":
            after = sweep(self.hm.data, Grid.of(self.hm), poses)
            self.holding = bool((self.hm.data - after).sum() > 0)
            self.hm = Heightmap(after.astype(np.float32), self.hm.resolution, self.hm.origin)
        else:
            self.holding = False
        return self.observe()


# -- sampling space and scores ---------------------------------------------------------------
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_sampled_params_always_in_range(family):
    ws = Workspace(0.1, 0.4, -0.2, 0.3)
    space = ParamSpace(family, ws)
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.uniform(0, 1, (2000, space.dim)), rng.normal(0.5, 3.0, (2000, space.dim)),
                        np.zeros((1, space.dim)), np.ones((1, space.dim))])
    for ui in u:
        p = space.to_params(ui)  # TrajectoryParams validates every range
        assert ws.x_min <= p.values[0] <= ws.x_max and ws.y_min <= p.values[1] <= ws.y_max
    costs = rng.uniform(0, 1, len(u))
    mean, std = mppi_update(space.clamp(u), costs, 0.1, space.periodic, 0.02, 0.5)
    assert np.all((mean >= 0) & (mean <= 1)) and np.all((std >= 0.02) & (std <= 0.5))


def test_proposals_wait_for_a_batch_and_a_collapsed_search_restarts():
    """Proposals that do not fit the first batch are rolled out in the next ones (each once); the result says
    when the first improving trajectory was found; a distribution that collapsed without improving is
    widened again (``restarts``), unless told not to."""
    store = toy_store(toy_terrain())
    proposals = [TrajectoryParams.from_dict("pds", dict(x=0.12 + 0.02 * k, y=0.2, yaw=0.0, depth=0.02, attack=0.3,
                                                        drag_length=0.08, drag_dz=0.0, curl=0.8, lift=0.03))
                 for k in range(3)]
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, flat_target(), budget=None, iterations=4, batch_size=2, seed=0, proposals=proposals)
    paths = [p for batch, _ in dyn.calls for p in batch]
    entries = [tuple(np.round(p[0, :2], 6)) for p in paths]
    for prop in proposals:  # p0 r0 | p1 r1 | p2 r2 | r r
        assert entries.count((round(prop["x"], 6), 0.2)) == 1
    assert [len(b) for b, _ in dyn.calls] == [2, 2, 2, 2]
    assert res.verdict == "improves" and 0 < res.first_improving_s <= res.elapsed
    nothing = plan_mppi(SweepDynamics(), store, toy_terrain(), budget=None, iterations=2, batch_size=2, seed=0)
    assert nothing.verdict == "no_improvement" and nothing.first_improving_s is None
    # std pinned at min_std: collapsed from the start; nothing moves, so no batch after the first finds
    # anything better, and each such batch restarts it
    class NothingMoves(SweepDynamics):
        def predict(self, store, paths, grid, *, carried=None, deadline=None):
            now = current_heightmap(store, grid, carried).astype(np.float32)
            return BatchPrediction(np.stack([now] * len(paths)), np.zeros(len(paths), bool), np.ones(len(paths), bool))

    kw = dict(budget=None, iterations=5, batch_size=3, seed=1, init_std=0.02, min_std=0.02, max_std=0.02)
    assert plan_mppi(NothingMoves(), store, flat_target(), **kw).restarts == 4
    assert plan_mppi(NothingMoves(), store, flat_target(), restart_collapsed=False, **kw).restarts == 0


def test_param_ranges_narrow_the_search_and_proposals_are_judged_as_given():
    from lgbnd.sim.episode import generator_motions

    motions = generator_motions(1)
    ws = Workspace(0.1, 0.4, -0.2, 0.3)
    space = ParamSpace("pds", ws, motions["pds"])
    rng = np.random.default_rng(0)
    for ui in rng.uniform(0, 1, (500, space.dim)):
        p = space.to_params(ui)
        for name, (lo, hi) in motions["pds"].items():
            assert lo - 1e-12 <= p[name] <= hi + 1e-12, name
    assert space.to_params(np.ones(space.dim))["depth"] == pytest.approx(0.045)
    # a proposal from outside (the heuristic's 1.2 rad curl, 5 cm lift) is clipped onto the box
    outside = TrajectoryParams.from_dict("pds", dict(x=0.2, y=0.0, yaw=0.0, depth=0.03, attack=0.2, drag_length=0.08,
                                                     drag_dz=0.0, curl=1.2, lift=0.05))
    assert space.to_u(outside) is None
    clipped = space.to_params(space.to_u(outside, project=True))
    assert clipped["curl"] == pytest.approx(1.1) and clipped["lift"] == pytest.approx(0.04)
    assert clipped["depth"] == pytest.approx(0.03) and clipped["yaw"] == pytest.approx(0.0)
    with pytest.raises(PlanningError, match="no parameter 'height'"):
        ParamSpace("pds", ws, {"height": (0.0, 1.0)})
    with pytest.raises(PlanningError, match="outside"):
        ParamSpace("pds", ws, {"depth": (0.5, 0.6)})
    # MPPI's own samples stay inside the ranges; a proposal from outside is rolled out as it is (its 1.2 rad
    # curl), not moved onto them, and pulls the distribution from its clipped point
    store = toy_store(toy_terrain())
    dyn = SweepDynamics()
    plan_mppi(dyn, store, flat_target(), budget=None, iterations=2, batch_size=6, seed=0, proposals=[outside],
              param_ranges=motions)
    paths = [p for batch, _ in dyn.calls for p in batch]
    proposal, samples = paths[0], paths[1:]
    lowest = min(float(p[:, 2].min()) for p in samples)  # the toy surface lies at 0.05 m or above
    assert len(paths) == 12 and lowest >= 0.05 - 0.045 - 0.01 - 1e-9  # trained depth + drag_dz (all: 12 cm)
    assert np.ptp(proposal[:, 4]) == pytest.approx(1.2) and all(np.ptp(p[:, 4]) <= 1.1 + 1e-9 for p in samples)


def test_mppi_update_weights_favour_low_cost():
    u = np.array([[0.1], [0.9]])
    mean, _ = mppi_update(u, np.array([0.0, 1.0]), 0.01, np.array([False]), 0.01, 1.0)
    assert mean[0] == pytest.approx(0.1, abs=1e-6)
    mean, _ = mppi_update(np.array([[0.02], [0.98]]), np.array([0.0, 0.0]), 1.0, np.array([True]), 0.01, 1.0)
    assert min(mean[0], 1 - mean[0]) < 0.01  # circular mean of yaw across the seam


def test_score_nan_and_mask():
    target = flat_target()
    pred = np.full((N, N), 0.06, np.float32)
    pred[0, 0] = np.nan  # no material: counts as the floor
    cells = scored_cells(target)
    l1 = heightmap_l1(pred, target.data, cells, empty_height=0.0)
    assert l1 == pytest.approx((0.01 * (N * N - 1) + 0.05) / (N * N), rel=1e-5)
    mask = np.zeros((N, N), bool)
    mask[0, 0] = True
    assert heightmap_l1(pred, target.data, scored_cells(target, mask), 0.0) == pytest.approx(0.05)
    tgt = target.data.copy()
    tgt[0, 0] = np.nan  # target NaN: not scored
    assert heightmap_l1(pred, tgt, scored_cells(Heightmap(tgt, RES)), 0.0) == pytest.approx(0.01, rel=1e-5)
    with pytest.raises(ValueError, match="no scored cells"):
        scored_cells(Heightmap(tgt, RES), mask)


# -- MPPI with the scripted truth --------------------------------------------------------------
def test_mppi_finds_the_dig_where_the_excess_is():
    store = toy_store(toy_terrain())
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, flat_target(), budget=None, iterations=12, batch_size=96, seed=0)
    assert res.family == "pds" and res.rollouts == 12 * 96 and res.stopped_by == "iterations"
    assert res.current_score == pytest.approx(15 * 0.02 / (N * N), rel=1e-3)
    assert res.score < 0.35 * res.current_score
    removed = toy_terrain().data - res.predicted.data
    assert removed[MOUND].sum() > 0.6 * 15 * 0.02  # most of the mound goes
    assert removed[~np.isin(np.arange(N * N).reshape(N, N), np.arange(N * N).reshape(N, N)[MOUND])].max() < 0.006
    assert np.all(np.diff(np.minimum.accumulate(res.history)) <= 0) and len(res.history) == 12
    assert res.state_after == "holding"
    # the plan's prediction is the truth: executing it gives the same terrain
    truth = sweep(toy_terrain().data, Grid.of(flat_target()), res.poses)
    np.testing.assert_allclose(truth, res.predicted.data, atol=1e-6)


def test_excess_prior_centres_the_first_scoops_on_the_excess():
    store, target = toy_store(toy_terrain()), flat_target()
    scorer = Scorer.of(target, None, store)
    now, _ = scorer.now(store)
    prior = ExcessPrior.of(scorer, now, share=1.0)
    xs, ys = target.cell_centers()
    mound = {(round(x, 4), round(y, 4)) for x in xs[MOUND[1]] for y in ys[MOUND[0]]}
    assert {(round(x, 4), round(y, 4)) for x, y in prior.centres} == mound  # only the cells above the target
    assert ExcessPrior.of(scorer, now, share=0.0) is None
    assert ExcessPrior.of(scorer, target.data.copy(), share=1.0) is None  # nothing to dig
    space = ParamSpace("pds", Workspace.of(target))
    rng = np.random.default_rng(0)
    u = prior.place(rng, rng.uniform(0, 1, (500, space.dim)), space)
    v = np.array([space.to_values(row) for row in u])
    mid = v[:, :2] + 0.5 * v[:, 5:6] * np.stack([np.cos(v[:, 2]), np.sin(v[:, 2])], 1)
    inside = ((mid[:, 0] >= xs[4] - RES) & (mid[:, 0] <= xs[8] + RES) & (mid[:, 1] >= ys[8] - RES)
              & (mid[:, 1] <= ys[10] + RES))
    assert inside.mean() > 0.9  # the rest had their entry clipped onto the workspace
    # a one-batch plan finds an improving scoop far more often with the prior
    found = {share: sum(plan_mppi(SweepDynamics(), store, target, budget=None, iterations=1, batch_size=4, seed=s,
                                  excess_share=share).improves for s in range(12)) for share in (0.0, 1.0)}
    assert found[1.0] >= 8 and found[1.0] >= found[0.0] + 5, found  # measured: 9 vs 2


def test_mppi_deterministic_for_seed_and_iterations():
    store = toy_store(toy_terrain())
    a = plan_mppi(SweepDynamics(), store, flat_target(), budget=None, iterations=3, batch_size=16, seed=7)
    b = plan_mppi(SweepDynamics(), store, flat_target(), budget=100.0, iterations=3, batch_size=16, seed=7)
    c = plan_mppi(SweepDynamics(), store, flat_target(), budget=None, iterations=3, batch_size=16, seed=8)
    assert a.params == b.params and a.history == b.history
    np.testing.assert_array_equal(a.poses, b.poses)
    assert c.params != a.params


def test_scoop_state_rules():
    store = toy_store(toy_terrain())
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, flat_target(), state="empty", budget=None, iterations=2, batch_size=8, seed=1)
    assert res.family == "pds" and res.params.family == "pds"
    for paths, _ in dyn.calls:
        assert len(paths) == 8
        for p in paths:  # pds: penetrates (tip goes down) at the attack pitch, zero roll
            assert p[1, 2] < p[0, 2] and 0 <= p[0, 4] <= 0.8 and np.all(p[:, 5] == 0)
    dyn = SweepDynamics()
    pose = np.array([0.15, 0.24, 0.09, 0.0, -0.6, 0.0])
    res = plan_mppi(dyn, store, flat_target(), state="holding", budget=None, iterations=2, batch_size=8, seed=1,
                    tool_pose=pose)
    assert res.family == "dump" and res.params.family == "dump"
    for paths, carried in dyn.calls:
        assert carried is not None and np.array_equal(carried.pose, pose)
        for p in paths:  # dump: stays at its x-y location and pitches from pre to post
            assert np.ptp(p[:, :2], axis=0).max() == 0 and p[0, 4] <= 0 <= p[-1, 4]
    with pytest.raises(ValueError, match="scoop state"):
        plan_mppi(dyn, store, flat_target(), state="full", iterations=1)


def test_tool_box_keeps_every_sampled_scoop_inside():
    store = toy_store(toy_terrain())
    box = (0.05, 0.45, 0.05, 0.45)
    ws = Workspace(0.1, 0.4, 0.1, 0.4, tool_box=box)
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, flat_target(), budget=None, iterations=3, batch_size=16, seed=2, workspace=ws)
    paths = [p for batch, _ in dyn.calls for p in batch]
    assert len(paths) == 3 * 16  # rejected samples are redrawn: full batches
    corners = np.concatenate([tool_particles(dyn.scoop.corner_points(), p).reshape(-1, 3) for p in paths])
    assert corners[:, 0].min() >= box[0] and corners[:, 0].max() <= box[1]
    assert corners[:, 1].min() >= box[2] and corners[:, 1].max() <= box[3]
    # without the box, the same sampling lets scoops reach past it
    free = SweepDynamics()
    plan_mppi(free, store, flat_target(), budget=None, iterations=3, batch_size=16, seed=2,
              workspace=Workspace(0.1, 0.4, 0.1, 0.4))
    assert not all(ws.admits(p, free.scoop) for batch, _ in free.calls for p in batch)
    assert res.improves == (res.score < res.current_score)
    with pytest.raises(ValueError, match="tool box"):  # a box the scoop cannot fit in
        plan_mppi(dyn, store, flat_target(), budget=None, iterations=1, batch_size=4, seed=0,
                  workspace=Workspace(0.2, 0.21, 0.2, 0.21, tool_box=(0.19, 0.22, 0.19, 0.22)))
    with pytest.raises(ValueError, match="tool_box"):
        Workspace(0, 1, 0, 1, tool_box=(1.0, 0.0, 0.0, 1.0))


def test_a_plan_worse_than_doing_nothing_returns_doing_nothing():
    store = toy_store(flat_target())  # already at the target: every dig makes it worse
    res = plan_mppi(SweepDynamics(), store, flat_target(), budget=None, iterations=1, batch_size=8, seed=0)
    assert res.verdict == "no_improvement" and res.evaluated and not res.improves
    assert res.params is None and res.poses.shape == (0, 6) and res.state_after == "empty"
    assert res.score == res.current_score and res.gain == 0.0
    np.testing.assert_array_equal(res.predicted.data, current_heightmap(store, Grid.of(flat_target())))
    assert res.candidate is not None and res.candidate.score > res.current_score  # what was rejected, and why
    assert res.rollouts == 8 and res.batch_sizes == [8]
    text = describe(res)
    assert text[0].startswith("verdict: no improving plan found") and "rejected candidate" in text[1]
    # the heuristic reaches the same verdict on the same input, with the same L1 now
    h = plan_heuristic(store, flat_target())
    assert h.verdict == "no_improvement" and h.params is None and h.current_score == res.current_score


def test_a_plan_with_no_finished_rollout_is_not_evaluated(model, small):
    store, target = small
    res = plan_mppi(ModelDynamics(model), store, target, budget=0.0, batch_size=4, seed=0)
    assert res.verdict == "not_evaluated" and res.rollouts == 0 and not res.evaluated
    assert res.params is None and res.poses.shape == (0, 6) and res.candidate is None
    assert res.score == res.current_score and res.stopped_by == "budget"
    assert describe(res)[0].startswith("verdict: not evaluated")


def test_a_plan_too_short_for_one_rollout_says_what_budget_would_do(model, small):
    """When the budget ends the only rollout, the plan says how long one takes here (the dynamics' measured
    step cost times the shortest drawn trajectory's steps), so the caller knows what budget to give."""
    store, target = small
    dynamics = ModelDynamics(model)
    dynamics.step_cost = StepCost(seconds=0.5)  # as measured by a slow machine's earlier plans
    res = plan_mppi(dynamics, store, target, budget=0.05, batch_size=4, seed=0)
    assert res.verdict == "not_evaluated" and res.rollouts == 0 and res.batch_sizes == [1]
    per_step = dynamics.step_cost.seconds(False)
    assert res.rollout_s is not None and res.rollout_s > res.elapsed and res.rollout_s >= 10 * per_step
    assert f"give a budget above {res.rollout_s:.1f} s" in describe(res)[0]
    # with no time for a single step, nothing was measured: the plan says only that the budget was too short
    nothing = plan_mppi(ModelDynamics(model), store, target, budget=0.0, batch_size=4, seed=0)
    assert nothing.rollout_s is None and describe(nothing)[0].endswith("give a larger budget")


def test_mppi_and_heuristic_report_the_same_l1_now():
    store = toy_store(toy_terrain())
    mask = np.zeros((N, N), bool)
    mask[4:14, 2:12] = True
    m = plan_mppi(SweepDynamics(), store, flat_target(), mask=mask, budget=None, iterations=1, batch_size=4, seed=0)
    h = plan_heuristic(store, flat_target(), mask=mask)
    assert m.current_score == h.current_score > 0


def _inside(poses, scoop, ws):
    tips = poses[:, :2]
    assert (tips[:, 0] >= ws.x_min - 1e-9).all() and (tips[:, 0] <= ws.x_max + 1e-9).all()
    assert (tips[:, 1] >= ws.y_min - 1e-9).all() and (tips[:, 1] <= ws.y_max + 1e-9).all()
    pts = tool_particles(scoop.corner_points(), poses).reshape(-1, 3)
    x0, x1, y0, y1 = ws.tool_box
    assert pts[:, 0].min() >= x0 - 1e-9 and pts[:, 0].max() <= x1 + 1e-9
    assert pts[:, 1].min() >= y0 - 1e-9 and pts[:, 1].max() <= y1 + 1e-9


@pytest.mark.parametrize("turn", range(4))
def test_every_pose_of_both_planners_stays_in_the_workspace_and_tool_box(turn):
    # the mound hugs one edge: the best unconstrained drag would run off the bed
    data = np.full((N, N), 0.05, np.float32)
    data[8:11, 15:20] += 0.02
    terrain = Heightmap(np.rot90(data, turn).copy(), RES)
    store = toy_store(terrain)
    ws = Workspace(0.0, 0.5, 0.0, 0.5, tool_box=(0.0, 0.5, 0.0, 0.5))
    h = plan_heuristic(store, flat_target(), workspace=ws)
    assert h.improves
    _inside(h.poses, ScoopGeometry(), ws)
    for params in heuristic_candidates(store, flat_target(), workspace=ws, limit=20):
        _inside(trajectory_poses(params, 0.05), ScoopGeometry(), ws)
    dyn = SweepDynamics()
    m = plan_mppi(dyn, store, flat_target(), budget=None, iterations=3, batch_size=32, seed=turn, workspace=ws)
    for batch, _ in dyn.calls:
        for p in batch:
            _inside(p, dyn.scoop, ws)
    assert m.improves
    _inside(m.poses, dyn.scoop, ws)


def test_the_tip_stays_in_the_workspace_without_a_tool_box():
    ws = Workspace(0.1, 0.4, 0.1, 0.4)
    dyn = SweepDynamics()
    plan_mppi(dyn, toy_store(toy_terrain()), flat_target(), budget=None, iterations=2, batch_size=16, seed=0, workspace=ws)
    tips = np.concatenate([p[:, :2] for batch, _ in dyn.calls for p in batch])
    assert tips.min() >= 0.1 - 1e-9 and tips.max() <= 0.4 + 1e-9
    h = plan_heuristic(toy_store(toy_terrain()), flat_target(), workspace=ws)
    assert h.poses[:, :2].min() >= 0.1 - 1e-9 and h.poses[:, :2].max() <= 0.4 + 1e-9


def test_affordable_batch_fits_the_time_left():
    def chosen(*args, **kw):
        return affordable_batch(*args, **kw).tolist()

    assert chosen([40, 40, 40], 10.0, None) == [0, 1]  # no estimate yet: a probe
    assert chosen([40, 40, 40], 10.0, None, shards=3) == [0, 1, 2]  # at least one per shard
    assert chosen([40, 40, 40, 40], 1.0, 0.005) == [0, 1, 2, 3]  # 4 * 40 * 5 ms * 1.25 = 1 s
    assert chosen([40, 40, 40, 40], 0.5, 0.005) == [0, 1]
    # a path too long for the time left is passed over, not started and dropped at the deadline
    assert chosen([100, 20, 20], 0.5, 0.005) == [1, 2]
    # two shards: each takes half of the steps, but one path cannot be split
    assert chosen([40, 40, 40, 40], 0.5, 0.005, shards=2) == [0, 1, 2, 3]
    assert chosen([100, 10, 30], 0.5, 0.005, shards=2) == [1, 2]
    assert chosen([50, 30, 40], 0.16, 0.005) == [1]  # none fits with the margin: the shortest, which fits without it
    assert chosen([50, 30, 40], 0.01, 0.005) == []  # nothing fits
    assert chosen([50, 30, 40], 0.01, 0.005, at_least_one=True) == [1]  # nothing evaluated yet: the shortest anyway


class TimedSweep(SweepDynamics):
    """The scripted truth, with a cost estimate the planner sizes its batches by."""

    def __init__(self, sample_step_seconds):
        super().__init__()
        self.step_cost = StepCost(sample_step_seconds)


def test_batches_are_sized_to_the_budget():
    store = toy_store(toy_terrain())
    dyn = TimedSweep(0.002)  # 2 ms per sample-step: about 8 pds paths per second
    res = plan_mppi(dyn, store, flat_target(), budget=0.5, iterations=2, batch_size=64, seed=0)
    first = dyn.calls[0][0]
    assert len(first) == res.batch_sizes[0] < 64
    assert sum(len(p) - 1 for p in first) * 0.002 * 1.25 <= 0.5
    assert res.rollouts == sum(res.batch_sizes) and res.iterations == len(res.batch_sizes) == 2
    fresh = TimedSweep(None)  # no estimate yet: the first batch is a probe
    plan_mppi(fresh, store, flat_target(), budget=5.0, iterations=1, batch_size=64, seed=0)
    assert len(fresh.calls[0][0]) == 2
    fixed = TimedSweep(0.002)  # no budget: the batch size asked for
    assert plan_mppi(fixed, store, flat_target(), budget=None, iterations=1, batch_size=64, seed=0).batch_sizes == [64]


class SlowSweep(TimedSweep):
    """The scripted truth, taking 80% of the time its (pessimistic) estimate says, per path step."""

    def predict(self, store, paths, grid, *, carried=None, deadline=None):
        time.sleep(0.8 * self.step_cost.seconds(False) * sum(len(p) - 1 for p in paths))
        return super().predict(store, paths, grid, carried=carried, deadline=deadline)


def test_a_plan_returns_when_nothing_more_fits_in_its_budget():
    """Once something is evaluated, a plan stops when not even the shortest of its draws fits in the time
    left, rather than start one the deadline would drop; every path it started finished."""
    store = toy_store(toy_terrain())
    dyn = SlowSweep(0.004)  # pds paths of 40-80 steps: 0.16-0.32 s each
    res = plan_mppi(dyn, store, flat_target(), budget=1.0, batch_size=8, seed=0)
    assert res.rollouts == sum(res.batch_sizes) > 0 and not res.truncated_batch
    assert res.stopped_by == "budget" and res.elapsed < 1.0


def test_proposals_are_rolled_out_first_and_can_win():
    store = toy_store(toy_terrain())
    best = plan_heuristic(store, flat_target()).params
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, flat_target(), budget=None, iterations=1, batch_size=4, seed=0, proposals=[best])
    first_path = dyn.calls[0][0][0]
    assert first_path[0, 0] == pytest.approx(best["x"]) and first_path[0, 1] == pytest.approx(best["y"])
    assert res.improves and res.params == best  # 3 random samples do not beat the heuristic's scoop
    assert len(dyn.calls[0][0]) == 4
    proposals = heuristic_candidates(store, flat_target(), limit=3)
    dyn = SweepDynamics()
    plan_mppi(dyn, store, flat_target(), budget=None, iterations=1, batch_size=4, seed=0, heuristic_proposals=3)
    entries = [tuple(p[0, :2]) for p in dyn.calls[0][0]]
    assert entries[0] == pytest.approx((proposals[0]["x"], proposals[0]["y"]))  # taking turns with random samples
    assert entries[2] == pytest.approx((proposals[1]["x"], proposals[1]["y"]))
    other = TrajectoryParams.from_dict("dump", dict(x=0.2, y=0.2, height=0.05, yaw=0.0, pre_pitch=-0.3, post_pitch=0.3))
    dyn = SweepDynamics()
    plan_mppi(dyn, store, flat_target(), budget=None, iterations=1, batch_size=4, seed=0, proposals=[other])
    assert len(dyn.calls[0][0]) == 4  # a proposal of another family is ignored


def test_run_task_does_not_execute_doing_nothing():
    target = flat_target()
    ex = SweepExecutor(flat_target())  # already at the target
    calls = []

    def execute(poses, family, params=None):
        calls.append(family)
        return SweepExecutor.execute(ex, poses, family)

    ex.execute = execute
    task = run_task(ex, target, lambda s, st, pose: plan_heuristic(s, target, state=st), max_trajectories=2,
                    depth=0.03, density=2e5)
    assert [p.verdict for p in task.plans] == ["no_improvement"] * 2 and calls == []
    assert task.l1 == [task.l1[0]] * 3 and task.states == ["empty"] * 3


def test_run_task_executes_only_a_plan_predicted_to_beat_doing_nothing():
    """A plan that carries a trajectory but not the verdict "improves" is recorded, never executed."""
    target = flat_target()
    ex = SweepExecutor(toy_terrain())
    calls = []
    ex.execute = lambda poses, family: calls.append(family) or ex.observe()
    scoop = plan_heuristic(ex.observe().terrain, target)
    assert scoop.verdict == "improves"
    rejected = dataclasses.replace(scoop, verdict="no_improvement")  # params kept: a planner's bug must not move the arm
    task = run_task(ex, target, lambda *_: rejected, max_trajectories=2, depth=0.03, density=2e5)
    assert calls == [] and task.l1 == [task.l1[0]] * 3


def test_a_neutral_dump_is_executed_for_the_scoop_it_frees_and_says_so():
    """The heuristic's dump onto unscored cells leaves the L1 as it is: executed (it frees the scoop), and its
    verdict line says the L1 does not change; a dump predicted to raise the L1 or to keep the load is not."""
    hm = flat_target()
    mask = np.ones(hm.shape, bool)
    mask[:, 14:] = False  # x >= 0.35 m: a spoil strip
    dump = plan_heuristic(toy_store(hm), flat_target(), mask=mask, state="holding")
    assert dump.improves and dump.gain == 0.0 and dump.state_after == "empty"
    assert "empties the scoop without changing the L1" in describe(dump)[0]
    assert not beats_doing_nothing("dump", np.array([0.01]), np.array([False]), 0.009)[0]  # raises the L1
    assert not beats_doing_nothing("dump", np.array([0.009]), np.array([True]), 0.009)[0]  # keeps the load
    assert not beats_doing_nothing("pds", np.array([0.009]), np.array([True]), 0.009)[0]  # a scoop must lower it


def test_receding_horizon_warm_starts_from_the_last_plan_and_the_heuristic():
    target = flat_target()
    ex = SweepExecutor(toy_terrain())
    dyn = SweepDynamics()
    plan = receding_horizon(dyn, target, heuristic_proposals=2, budget=None, iterations=2, batch_size=24)
    task = run_task(ex, target, plan, max_trajectories=3, depth=0.03, density=2e5)
    assert [p.family for p in task.plans] == ["pds", "dump", "pds"]
    assert task.l1[1] < 0.5 * task.l1[0]
    pds_calls = [paths for paths, carried in dyn.calls if carried is None and paths[0][1, 2] < paths[0][0, 2]]
    third = pds_calls[2][0]  # the first batch of the second scoop starts with the first scoop
    first_plan = task.plans[0].params
    assert third[0][0] == pytest.approx(first_plan["x"]) and third[0][1] == pytest.approx(first_plan["y"])


def test_a_scoop_must_beat_doing_nothing_by_the_margin():
    store, target = toy_store(toy_terrain()), flat_target()
    free = plan_mppi(SweepDynamics(), store, target, budget=None, iterations=2, batch_size=16, seed=3)
    assert free.improves and free.gain > 0
    # the same search (min_gain changes no sample) with a margin just above the best gain found: do nothing
    held = plan_mppi(SweepDynamics(), store, target, budget=None, iterations=2, batch_size=16, seed=3,
                     min_gain=free.gain + 1e-6)
    assert held.verdict == "no_improvement" and held.params is None
    assert held.candidate.score == pytest.approx(free.score)
    assert "a gain too small to trust" in describe(held)[0]
    assert plan_mppi(SweepDynamics(), store, target, budget=None, iterations=2, batch_size=16, seed=3,
                     min_gain=free.gain - 1e-6).params == free.params
    assert beats_doing_nothing("dump", np.array([0.009]), np.array([False]), 0.009, min_gain=1.0)[0]  # dumps: as before
    with pytest.raises(PlanningError, match="min_gain"):
        plan_mppi(SweepDynamics(), store, target, budget=None, iterations=1, min_gain=-1e-3)


# -- MPPI with the real (random-init) L-GBND model -----------------------------------------------
@pytest.fixture(scope="module")
def model():
    return random_model()


@pytest.fixture(scope="module")
def small():
    hm = Heightmap(np.full((8, 8), 0.05, np.float32) + np.eye(8, dtype=np.float32) * 0.01, RES)
    return TerrainStore.from_heightmap(hm, depth=0.02, density=2e5, seed=1), Heightmap(np.full((8, 8), 0.05, np.float32), RES)


def test_a_plan_in_a_map_frame_is_the_plan_at_the_origin_shifted(model):
    """Heightmaps at (+500 km, +4,000 km) plan exactly as at the origin, moved: both planners work next to the
    target's grid (whole-metre shifts are exact) and move the plan, its poses and prediction back."""
    off = np.array([500_000.0, 4_000_000.0])
    terrain, target = toy_terrain(), flat_target()

    def far(hm):
        return Heightmap(hm.data, hm.resolution, (hm.origin[0] + off[0], hm.origin[1] + off[1]))

    ws = Workspace(0.1, 0.3, 0.1, 0.3)
    far_ws = Workspace(0.1 + off[0], 0.3 + off[0], 0.1 + off[1], 0.3 + off[1])
    kw = dict(budget=None, iterations=2, batch_size=3, seed=5, depth=0.03, density=2e5)
    for plan, options in ((plan_mppi, kw), (plan_heuristic, dict(depth=0.03, density=2e5))):
        args = (ModelDynamics(model),) if plan is plan_mppi else ()
        here = plan(*args, terrain, target, workspace=ws, **options)
        there = plan(*args, far(terrain), far(target), workspace=far_ws, **options)
        a = here.params if here.params is not None else here.candidate.params
        b = there.params if there.params is not None else there.candidate.params
        assert there.verdict == here.verdict and there.score == pytest.approx(here.score, abs=1e-9)
        assert abs(b["x"] - off[0] - a["x"]) < 1e-6 and abs(b["y"] - off[1] - a["y"]) < 1e-6
        shown = there.poses if there.params is not None else there.candidate.poses
        assert np.allclose(shown[:, :2] - off, (here.poses if here.params is not None else here.candidate.poses)[:, :2],
                           atol=1e-6)
        assert there.predicted.origin == (off[0], off[1])


def test_a_budgeted_plan_replays_exactly_from_its_schedule_and_seed(model, small):
    """A plan sized to its budget (what it evaluated depends on the clock) is re-run from its logged schedule
    and seed to the same trajectory, score and per-iteration scores, whatever the replay's own speed."""
    store, target = small
    dyn = ModelDynamics(model)
    plan_mppi(dyn, store, target, budget=None, iterations=1, batch_size=2, seed=0)  # the cost estimate exists
    res = plan_mppi(dyn, store, target, budget=1.5, batch_size=4, seed=11)
    assert res.schedule and len(res.schedule) == res.iterations and res.rollouts > 0
    assert [len(s["chosen"]) for s in res.schedule] == res.batch_sizes
    again = plan_mppi(ModelDynamics(model), store, target, budget=0.01, batch_size=4, seed=res.seed,
                      replay=res.schedule)  # a budget too small for one rollout is ignored: the schedule decides
    assert again.verdict == res.verdict and again.params == res.params and again.score == res.score
    assert again.rollouts == res.rollouts and np.array_equal(again.history, res.history, equal_nan=True)
    shown = (lambda p: p.params if p.params is not None else p.candidate.params)
    assert shown(again) == shown(res)


@pytest.mark.parametrize("resolution", [0.01, 0.0125, 0.025])
def test_a_terrain_scored_against_itself_is_zero_for_both_planners(model, resolution):
    """Like with like: the terrain given as a heightmap scores exactly as given (its particles' own rendering lies a
    particle radius lower), so an identical target is 0 and "now" is the heightmap's own L1, for both planners."""
    from lgbnd.sim.beds import bumpy_bed

    bed = bumpy_bed(3, side=0.2, resolution=resolution)
    raised = Heightmap(bed.data + 0.004, bed.resolution, bed.origin)
    for target, want in ((bed, 0.0), (raised, 0.004)):
        mppi = plan_mppi(ModelDynamics(model), bed, target, budget=None, iterations=1, batch_size=2, seed=0, depth=0.03,
                         density=2e5)
        heur = plan_heuristic(bed, target, depth=0.03, density=2e5)
        assert mppi.current_score == pytest.approx(want, abs=1e-7) and heur.current_score == pytest.approx(want, abs=1e-7)
    # without the heightmap (a store from elsewhere) the rendering's own offset shows: what the reference removes
    from lgbnd.plan import as_store

    store = as_store(bed, 0.03, 2e5)
    assert plan_heuristic(store, bed).current_score > 5e-4



@pytest.mark.parametrize("resolution", [0.01, 0.0125, 0.025])
def test_both_planners_score_the_same_now_on_the_same_input(model, resolution):
    """One fill and one scorer for both planners: the same heightmap at the same density, or the same store with the
    heightmap it was filled from (what /v1/plan hands the planner), gives the same L1 now in both, and it is the
    heightmap's own L1; the heuristic's proposals to MPPI are ranked on those same heights."""
    from lgbnd.sim.beds import bumpy_bed
    from lgbnd.plan import as_store, heightmap_l1

    bed = bumpy_bed(3, side=0.2, resolution=resolution)
    target = Heightmap(np.full(bed.shape, float(np.nanmean(bed.data)) - 0.005, np.float32), bed.resolution, bed.origin)
    want = float(heightmap_l1(bed.data, target.data, np.ones(bed.shape, bool), 0.0))
    fill = dict(depth=0.03, density=model.fill_density)
    store = as_store(bed, **fill)
    nows = []
    for terrain, reference in ((bed, None), (store, bed)):
        mppi = plan_mppi(ModelDynamics(model), terrain, target, budget=None, iterations=1, batch_size=2, seed=0,
                         reference=reference, **fill)
        heur = plan_heuristic(terrain, target, reference=reference, **fill)
        nows += [mppi.current_score, heur.current_score]
    assert nows == pytest.approx([want] * 4, abs=1e-7)
    assert (heuristic_candidates(store, target, reference=bed, **fill)
            == heuristic_candidates(bed, target, **fill))

def test_budget_is_respected_with_the_model(model, small):
    store, target = small
    t0 = time.perf_counter()
    res = plan_mppi(ModelDynamics(model), store, target, budget=0.1, batch_size=4, seed=0)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5 and res.elapsed < 0.5
    assert res.stopped_by == "budget" and res.family == "pds"
    assert res.iterations == len(res.batch_sizes) >= 1 and res.batch_sizes[0] <= 4
    assert (res.params is not None) == (res.verdict == "improves")


def test_model_dynamics_matches_rollout_and_is_deterministic(model, small):
    store, target = small
    kw = dict(budget=None, iterations=1, batch_size=2, seed=3)
    a = plan_mppi(ModelDynamics(model), store, target, **kw)
    b = plan_mppi(ModelDynamics(model), store, target, **kw)
    assert a.rollouts == 2 and a.params == b.params and a.score == b.score and a.verdict == b.verdict
    np.testing.assert_array_equal(a.predicted.data, b.predicted.data)
    best = Candidate(a.params, a.poses, a.predicted, a.score, a.state_after) if a.improves else a.candidate
    ref = rollout(model, store, [best.poses]).heightmap(store, 0, target.resolution, target.origin, target.shape)
    # the plan rolled it out in a batch of 2, this in a batch of 1: on AVX-512 CPUs the GEMMs block rows by batch
    # size, so the sums may round differently (7e-9 m seen on a Xeon with AMX); 0.1 um is far below any gain
    np.testing.assert_allclose(ref.data, best.predicted.data, rtol=0, atol=1e-7)


def test_rollouts_whose_tool_never_reaches_material_are_skipped(model, small):
    """A path in the air or off the terrain costs no model call; its predicted terrain is the current one."""
    store, target = small
    dyn = ModelDynamics(model)
    grid = Grid.of(target)
    params = TrajectoryParams.from_dict("pds", dict(x=0.06, y=0.1, yaw=0.0, depth=0.02, attack=0.3, drag_length=0.06,
                                                    drag_dz=0.0, curl=0.8, lift=0.03))
    digs = trajectory_poses(params, 0.06)
    in_the_air = digs + np.array([0, 0, 0.5, 0, 0, 0])
    off_the_bed = digs + np.array([3.0, 0, 0, 0, 0, 0])
    sizes = []
    step = model.step
    model.step = lambda state, poses, *a: sizes.append(state.num_samples) or step(state, poses, *a)
    try:
        pred = dyn.predict(store, [digs, in_the_air, off_the_bed], grid)
    finally:
        del model.step
    assert pred.skipped.tolist() == [False, True, True] and pred.done.all() and set(sizes) == {1}
    now = current_heightmap(store, grid)
    for b in (1, 2):
        np.testing.assert_array_equal(pred.heightmaps[b], now)
        assert not pred.holding[b]
    alone = ModelDynamics(model).predict(store, [digs], grid)
    np.testing.assert_array_equal(pred.heightmaps[0], alone.heightmaps[0])
    sizes.clear()
    model.step = lambda state, poses, *a: sizes.append(state.num_samples) or step(state, poses, *a)
    try:
        none = dyn.predict(store, [in_the_air], grid, deadline=time.perf_counter() - 1)  # past deadline: still done
    finally:
        del model.step
    assert sizes == [] and none.done.all() and none.skipped.all()


# -- heuristic ---------------------------------------------------------------------------------
@pytest.mark.parametrize("turn", range(4))
def test_heuristic_removes_the_excess(turn):
    data = np.rot90(toy_terrain().data, turn).copy()  # the mound along x or along y, four places
    terrain = Heightmap(data, RES)
    res = plan_heuristic(toy_store(terrain), flat_target())
    assert res.planner == "heuristic" and res.family == "pds" and res.state_after == "holding"
    assert any(np.isclose(res.params["yaw"], y) for y in YAWS)
    removed = data - res.predicted.data
    mound = data > 0.06
    assert removed[mound].sum() > 0.8 * 15 * 0.02 and removed.min() > -1e-6
    assert res.score < 0.3 * res.current_score
    # its trajectory does under the toy truth what it predicts
    truth = sweep(data, Grid.of(flat_target()), res.poses)
    assert heightmap_l1(truth, flat_target().data, scored_cells(flat_target()), 0.0) < 0.35 * res.current_score


def test_heuristic_dumps_off_the_scored_cells_when_nothing_is_missing():
    hm = flat_target()
    mask = np.ones(hm.shape, bool)
    mask[:, 14:] = False  # x >= 0.35 m: a spoil strip
    res = plan_heuristic(toy_store(hm), flat_target(), mask=mask, state="holding")
    assert res.family == "dump" and res.params["x"] >= 0.35


def test_heuristic_dumps_into_the_hole():
    hm = toy_terrain(mound=-0.02)  # a pit where the mound was
    res = plan_heuristic(toy_store(hm), flat_target(), state="holding")
    assert res.family == "dump" and res.state_after == "empty"
    assert 0.1 <= res.params["x"] <= 0.225 and 0.2 <= res.params["y"] <= 0.275
    assert res.score < res.current_score


# -- multi-step tasks ----------------------------------------------------------------------------
def test_run_task_replans_and_records_l1():
    target = flat_target()
    ex = SweepExecutor(toy_terrain())

    def planner(store, state, pose):
        return plan_mppi(SweepDynamics(), store, target, state=state, tool_pose=pose, budget=None, iterations=10,
                         batch_size=96, seed=0)

    task = run_task(ex, target, planner, max_trajectories=3, depth=0.03, density=2e5)
    assert [p.family for p in task.plans] == ["pds", "dump", "pds"]
    assert task.states[:3] == ["empty", "holding", "empty"]
    assert len(task.l1) == 4 and task.l1[1] < 0.5 * task.l1[0] and task.l1[3] <= task.l1[2] + 1e-9


def test_run_task_with_the_model_executor(model, small):
    store, target = small
    store = TerrainStore(store.positions.copy())
    task = run_task(ModelExecutor(model, store), target, lambda s, st, pose: plan_heuristic(s, target, state=st),
                    max_trajectories=1)
    assert len(task.plans) == 1 and len(task.l1) == 2 and all(np.isfinite(task.l1))
    assert task.final.tool_pose is not None


# -- CLI -----------------------------------------------------------------------------------------
def test_cli_plan_end_to_end(tmp_path, capsys):
    terrain, target = tmp_path / "terrain.npz", tmp_path / "target.npz"
    data = np.full((8, 8), 0.05, np.float32)
    data[3:5, 2:5] += 0.02
    save_heightmap(Heightmap(data, RES), terrain)
    save_heightmap(Heightmap(np.full((8, 8), 0.05, np.float32), RES), target)
    mask = tmp_path / "mask.npy"
    np.save(mask, np.ones((8, 8), bool))
    common = ["plan", "--terrain", str(terrain), "--target", str(target), "--density", "2e5", "--depth", "0.02"]
    out = tmp_path / "h.png"
    assert main(common + ["--planner", "heuristic", "--budget", "1", "--mask", str(mask), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "trajectory: pds" in text and "drag_length" in text and " m " in text and "predicted L1" in text
    out = tmp_path / "m.png"
    status = main(common + ["--budget", "60", "--iterations", "1", "--batch", "1", "--out", str(out)])
    text = capsys.readouterr().out
    screened = re.search(r"rollouts: 1, the best of (\d+) screened in 1 iteration", text)
    assert screened and int(screened.group(1)) > 1, text
    # the exit status is the verdict (whatever the checkpoint predicts); the picture is drawn either way
    assert status == (0 if "verdict: improves by" in text else 1)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if status == 1:
        assert "verdict: no improving plan found" in text and "rejected candidate" in text
    # nothing evaluated within the budget: exit 3, do nothing, no parameter table
    assert main(common + ["--budget", "0", "--out", str(tmp_path / "none.png")]) == 3
    text = capsys.readouterr().out
    assert "verdict: not evaluated" in text and "trajectory: none" in text and "drag_length" not in text
    assert "rollouts: 0 in 0 iteration(s)" in text and (tmp_path / "none.png").stat().st_size > 1000
    np.save(tmp_path / "bad.npy", np.ones((3, 3), bool))
    assert main(common + ["--budget", "1", "--mask", str(tmp_path / "bad.npy")]) == 2
    assert main(["plan", "--terrain", str(tmp_path / "nope.npz"), "--target", str(target), "--budget", "1"]) == 2
    err = capsys.readouterr().err
    assert "does not match" in err and "no such heightmap file" in err


def test_model_dynamics_carries_held_material_to_the_dump(model, small):
    from lgbnd.plan import carried_particles
    from lgbnd.model.tool import tool_particles
    from lgbnd.model.trajectory import trajectory_poses

    store, target = small
    pose = np.array([0.05, 0.05, 0.12, 0.0, -0.3, 0.0])
    g = np.meshgrid(np.linspace(-0.06, -0.02, 3), np.linspace(-0.02, 0.02, 3), [0.01], indexing="ij")
    held = tool_particles(np.stack([a.ravel() for a in g], 1), pose)
    store = TerrainStore(np.concatenate([store.positions, held]))
    carried = carried_particles(store, "holding", pose, model.scoop)
    assert carried.ids.size == 9
    grid = Grid.of(target)
    assert np.nanmax(current_heightmap(store, grid, carried)) < 0.07  # held material is not terrain
    dump = TrajectoryParams.from_dict("dump", dict(x=0.15, y=0.15, height=0.05, yaw=0.0, pre_pitch=-0.3, post_pitch=0.1))
    path = trajectory_poses(dump, 0.05)
    pred = ModelDynamics(model).predict(store, [path], grid, carried=carried)
    hm = Heightmap(pred.heightmaps[0], RES)
    assert pred.done.all()
    assert np.nanmax(hm.height_at(np.array([0.05]), np.array([0.05]))) < 0.07  # gone from where it was held
    # an untrained model barely pours: the load is still in the scoop, now above the dump point, and
    # the predicted terrain leaves it out as the current terrain does
    assert pred.holding[0] and np.nanmax(hm.data) < 0.07
    moved = rollout(model, store, [path], carried=(carried.ids, carried.pose))
    load = moved.positions[0][-carried.ids.size :]  # carried particles come last
    assert np.abs(load[:, :2].mean(0) - 0.15).max() < 0.06 and held_mask(load, path[-1], model.scoop).all()


def test_step_cost_keeps_dumps_and_scoops_apart():
    cost = StepCost()
    assert cost.seconds(carrying=False) is None and cost.seconds(carrying=True) is None
    cost.measure(True, 0.2, 40)  # a dump: a few held particles, 5 ms per step
    assert cost.seconds(carrying=True) == pytest.approx(0.005) and cost.seconds(carrying=False) is None
    cost.measure(False, 1.2, 40)  # a scoop: 30 ms per step
    cost.measure(False, 0.8, 40)
    assert cost.seconds(carrying=False) == pytest.approx(0.025)  # running mean of the scoops only
    assert cost.seconds(carrying=True) == pytest.approx(0.005)
    cost.measure(True, 1.0, 0)  # a batch that took no model step says nothing
    assert cost.seconds(carrying=True) == pytest.approx(0.005)
    assert StepCost(0.002).seconds(carrying=True) == StepCost(0.002).seconds(carrying=False) == 0.002


def test_model_dynamics_measures_dumps_and_scoops_apart(model, small):
    from lgbnd.plan import carried_particles

    store, target = small
    grid = Grid.of(target)
    dyn = ModelDynamics(model)
    scoop = TrajectoryParams.from_dict("pds", dict(x=0.1, y=0.15, yaw=0.0, depth=0.02, attack=0.3, drag_length=0.08,
                                                   drag_dz=0.0, curl=0.8, lift=0.03))
    dyn.predict(store, [trajectory_poses(scoop, 0.05)], grid)
    assert dyn.step_cost.seconds(carrying=False) > 0 and dyn.step_cost.seconds(carrying=True) is None
    pose = np.array([0.05, 0.05, 0.12, 0.0, -0.3, 0.0])
    held = tool_particles(np.array([[-0.04, 0.0, 0.01], [-0.03, 0.0, 0.01], [-0.05, 0.01, 0.01]]), pose)
    store = TerrainStore(np.concatenate([store.positions, held]))
    dump = TrajectoryParams.from_dict("dump", dict(x=0.15, y=0.15, height=0.05, yaw=0.0, pre_pitch=-0.3, post_pitch=0.1))
    scoop_seconds = dyn.step_cost.seconds(carrying=False)
    dyn.predict(store, [trajectory_poses(dump, 0.05)], grid, carried=carried_particles(store, "holding", pose, model.scoop))
    assert dyn.step_cost.seconds(carrying=True) > 0 and dyn.step_cost.seconds(carrying=False) == scoop_seconds


def test_a_gain_that_reads_as_zero_is_no_gain_for_either_planner(tmp_path, capsys):
    """A hole 0.5 mm deep in a bumpy bed: the heuristic's best cut lowered the L1 by 0.002 mm, said
    "improves by 0.00 mm" and exited 0. Both planners share one rule: a scoop counts when it lowers the
    L1 by at least GAIN_RESOLUTION (0.01 mm, what a verdict shows), never on a tie."""
    from lgbnd.plan.scene import GAIN_RESOLUTION
    from lgbnd.sim.beds import bumpy_bed, dig_target

    bed = bumpy_bed(0, resolution=0.025)
    shallow = dig_target(bed, "hole", depth=0.0005)
    plan = plan_heuristic(bed, shallow, density=3e5)
    assert plan.verdict == "no_improvement" and plan.params is None
    assert 0 < plan.current_score - plan.candidate.score < GAIN_RESOLUTION  # a gain, below what counts
    assert "a gain too small to trust" in describe(plan)[0]
    deeper = plan_heuristic(bed, dig_target(bed, "hole", depth=0.01), density=3e5)
    assert deeper.verdict == "improves" and deeper.gain >= GAIN_RESOLUTION
    now = 0.004
    for gain, counts in ((0.0, False), (0.5 * GAIN_RESOLUTION, False), (1.5 * GAIN_RESOLUTION, True), (1e-3, True)):
        assert beats_doing_nothing("pds", np.array([now - gain]), np.array([True]), now)[0] == counts, gain
    # the CLI: do nothing, exit 1, never "improves by 0.00 mm"
    save_heightmap(bed, tmp_path / "bed.npz")
    save_heightmap(shallow, tmp_path / "shallow.npz")
    status = main(["plan", "--terrain", str(tmp_path / "bed.npz"), "--target", str(tmp_path / "shallow.npz"),
                   "--planner", "heuristic", "--density", "3e5"])
    text = capsys.readouterr().out
    assert status == 1 and "improves by 0.00" not in text and "no improving plan" in text, text


def test_swept_volume_screen_cuts_the_swept_cells_and_at_most_a_scoop_full():
    """The screen's estimate: cells the scoop's surface passes below are cut down to it; what leaves is at
    most the scoop's volume, and cells it never reaches keep their height."""
    from lgbnd.plan.screen import SweptVolumeScreen

    store = toy_store(flat_target())
    scorer = Scorer.of(flat_target(), None, store, reference=flat_target())
    now, _ = scorer.now(store)
    screen = SweptVolumeScreen.of(scorer, now, ScoopGeometry())
    drag = dict(x=0.15, y=0.25, yaw=0.0, attack=0.0, drag_length=0.1, drag_dz=0.0, curl=0.0, lift=0.0)
    shallow = TrajectoryParams.from_dict("pds", {**drag, "depth": 0.01})
    deep = TrajectoryParams.from_dict("pds", {**drag, "depth": 0.06})
    est = screen.predict([tool_path(store, p, scorer.empty_height) for p in (shallow, deep)])
    cut = now[None] - est
    area = RES ** 2
    assert np.nanmax(cut[0]) == pytest.approx(0.01, abs=2e-3)  # down to the tip, 1 cm below the surface
    assert 0 < np.nansum(cut[0]) * area < screen.capacity
    assert np.nansum(cut[1]) * area == pytest.approx(screen.capacity, rel=1e-6)  # 6 cm x 10 cm would not fit
    far = np.s_[:, :2]  # x < 0.05 m: behind the scoop at the entry (its back 8 cm behind the tip at x = 0.15 m)
    assert np.allclose(cut[:, far[0], far[1]], 0.0)
    # ranking: the shallow cut keeps the flat target's L1 lower than the deep one
    s = screen.scores([tool_path(store, p, scorer.empty_height) for p in (shallow, deep)])
    assert s[0] < s[1]


def test_mppi_judges_the_screens_best_draws_only():
    """With a screen of k, each batch the model judges is the best 1/k of the draws by the swept-volume
    estimate; the result counts them, the schedule replays, and the plan is still the model's (here the
    scripted truth)."""
    from lgbnd.plan.screen import SweptVolumeScreen

    store = toy_store(toy_terrain())
    target = flat_target()
    dyn = SweepDynamics()
    res = plan_mppi(dyn, store, target, budget=None, iterations=2, batch_size=4, seed=3, screen=6)
    assert res.screened == 2 * 24 and res.batch_sizes == [4, 4]
    assert [(s["drawn"], s["pool"]) for s in res.schedule] == [(24, 4), (24, 4)]
    assert res.verdict == "improves" and res.score < res.current_score
    # the same seed unscreened with a batch of 24 draws the same 24 paths first: the screened plan judged their best 4
    unscreened = SweepDynamics()
    plain = plan_mppi(unscreened, store, target, budget=None, iterations=1, batch_size=24, seed=3, screen=1)
    assert plain.screened == 0
    drawn = unscreened.calls[0][0]
    scorer = Scorer.of(target, None, store)
    best4 = np.argsort(SweptVolumeScreen.of(scorer, scorer.now(store)[0], dyn.scoop).scores(drawn), kind="stable")[:4]
    assert all(np.array_equal(a, drawn[i]) for a, i in zip(dyn.calls[0][0], best4))
    # the logged schedule replays the screened search exactly
    again = plan_mppi(SweepDynamics(), store, target, budget=1.0, seed=3, replay=res.schedule)
    assert again.score == res.score and np.array_equal(again.poses, res.poses)
