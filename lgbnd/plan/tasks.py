"""Multi-step tasks: plan, execute through an :class:`Executor`, observe, replan.

Executors: the model itself (:class:`ModelExecutor`), the SAPIEN simulator
(``lgbnd.sim.executor``) or a robot. :func:`run_task` records the L1 to the target after
each trajectory; :func:`receding_horizon` warm-starts each MPPI plan from the task's last
plan and the heuristic's candidates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from lgbnd.model.dynamics import LGBND
from lgbnd.plan.mppi import EXCESS_SHARE, HEURISTIC_PROPOSALS, Dynamics, plan_mppi
from lgbnd.plan.result import PlanDecision
from lgbnd.plan.scene import (
    DEFAULT_DEPTH,
    STATE_FAMILY,
    Scorer,
    Workspace,
    as_store,
    carried_particles,
    check_state,
)
from lgbnd.model.rollout import execute, held_ids, transport
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry
from lgbnd_types import Heightmap, TrajectoryParams

@dataclass
class Observation:
    """What an executor reports after a motion: the terrain, the scoop state, the tool pose."""

    terrain: TerrainStore | Heightmap
    holding: bool
    tool_pose: np.ndarray | None = None


class Executor(Protocol):
    """Runs a planned tool path on the world (model, simulator or robot) and observes the result.

    ``execute`` must carry what the scoop holds from the current tool pose to the
    path's first pose before running it (the transit between motions); ``params`` are the
    family parameters the path was made from, for executors that record what they ran.
    """

    def observe(self) -> Observation: ...

    def execute(self, poses: np.ndarray, family: str, params: TrajectoryParams | None = None) -> Observation: ...


class ModelExecutor:
    """Executes paths with the L-GBND model itself, in place on ``store`` (open-loop "world")."""

    def __init__(self, model: LGBND, store: TerrainStore, tool_pose: np.ndarray | None = None,
                 holding: bool = False, hold_threshold: int = 3):
        self.model = model
        self.store = store
        self.tool_pose = None if tool_pose is None else np.asarray(tool_pose, np.float64)
        self.holding = bool(holding)
        self.hold_threshold = int(hold_threshold)

    def observe(self) -> Observation:
        return Observation(self.store, self.holding, self.tool_pose)

    def execute(self, poses: np.ndarray, family: str, params: TrajectoryParams | None = None) -> Observation:
        poses = np.asarray(poses, np.float64)
        if self.tool_pose is not None:
            transport(self.store, self.tool_pose, poses[0], self.model.scoop)
        execute(self.model, self.store, poses)
        self.tool_pose = poses[-1].copy()
        self.holding = held_ids(self.store, self.tool_pose, self.model.scoop).size >= self.hold_threshold
        return self.observe()


Planner = Callable[[TerrainStore, str, "np.ndarray | None"], PlanDecision]


@dataclass
class TaskResult:
    plans: list[PlanDecision]
    l1: list[float]  # observed L1 to the target: before the first trajectory, then after each
    states: list[str]  # scoop state before the first trajectory, then after each
    final: Observation


def run_task(
    executor: Executor,
    target: Heightmap,
    planner: Planner,
    *,
    mask: np.ndarray | None = None,
    max_trajectories: int = 10,
    stop_l1: float | None = None,
    scoop: ScoopGeometry | None = None,
    empty_height: float | None = None,
    depth: float = DEFAULT_DEPTH,
    density: float | None = None,
) -> TaskResult:
    """Plan, execute, observe, replan until ``max_trajectories`` plans or the L1 drops to ``stop_l1``.

    ``planner(store, state, tool_pose)`` returns the next plan, e.g.
    ``lambda s, st, pose: plan_mppi(dyn, s, target, state=st, tool_pose=pose, budget=1)``
    or a :func:`receding_horizon` planner. A plan that does nothing (its verdict is not
    ``"improves"``) is recorded and not executed: the observed L1 stays as it was. The
    observed L1 is the planners' score (:class:`Scorer`); it ignores particles held in the
    scoop, and its ``empty_height`` defaults to the floor of the terrain observed first and
    stays fixed over the task.
    """
    scoop = scoop or ScoopGeometry()
    obs = executor.observe()
    scorer = Scorer.of(target, mask, as_store(obs.terrain, depth, density), empty_height)

    def measure(o: Observation) -> tuple[TerrainStore, str, float]:
        store = as_store(o.terrain, depth, density)
        st = "holding" if o.holding else "empty"
        return store, st, scorer.now(store, carried_particles(store, st, o.tool_pose, scoop))[1]

    store, st, l1 = measure(obs)
    plans, l1s, states = [], [l1], [st]
    for _ in range(int(max_trajectories)):
        if stop_l1 is not None and l1 <= stop_l1:
            break
        plan = planner(store, st, obs.tool_pose)
        if plan.improves:  # doing nothing is always a candidate: only a plan predicted to beat it runs
            obs = executor.execute(plan.poses, plan.family, plan.params)
            store, st, l1 = measure(obs)
        plans.append(plan)
        l1s.append(l1)
        states.append(st)
    return TaskResult(plans, l1s, states, obs)


def receding_horizon(dynamics: Dynamics, target: Heightmap, *, mask: np.ndarray | None = None,
                     workspaces: dict[str, Workspace] | None = None, heuristic_proposals: int = HEURISTIC_PROPOSALS,
                     excess_share: float = EXCESS_SHARE, min_gain: float = 0.0, seed: int = 0,
                     **mppi_options) -> Planner:
    """An MPPI planner for :func:`run_task` that warm-starts each plan.

    Every plan's first batch holds, before the random samples: the last plan of the same
    family in this task (receding horizon: the next scoop is often next to the last one)
    and the ``heuristic_proposals`` best candidates of the heuristic's DP
    (:func:`lgbnd.plan.heuristic.heuristic_candidates`), so the model ranks the heuristic's
    open-loop volume guesses next to MPPI's own samples; ``excess_share`` of its random
    scoops are centred on terrain above the target (:class:`lgbnd.plan.mppi.ExcessPrior`), and a
    scoop is executed only when predicted to gain more than ``min_gain`` (m).
    ``workspaces`` maps a scoop state to its :class:`Workspace`; ``mppi_options`` go to
    :func:`plan_mppi` (budget, batch_size, ...).
    """
    last: dict[str, TrajectoryParams] = {}
    count = iter(range(1 << 30))

    def plan(store: TerrainStore, state: str, tool_pose) -> PlanDecision:
        ws = (workspaces or {}).get(state) or Workspace.of(target)
        family = STATE_FAMILY[check_state(state)]
        result = plan_mppi(dynamics, store, target, mask=mask, state=state, tool_pose=tool_pose, workspace=ws,
                           proposals=[last[family]] if family in last else [], heuristic_proposals=heuristic_proposals,
                           excess_share=excess_share, min_gain=min_gain, seed=seed * 1000 + next(count),
                           **mppi_options)
        if result.params is not None:
            last[family] = result.params
        return result

    return plan
