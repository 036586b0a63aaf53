"""Terrain manipulation planning (paper Sec. III-E, Alg. 2): one import for the planners' API.

The code lives along its seams:

* :mod:`lgbnd.plan.scene`: the scene (terrain store, held material, workspace, entry
  surface) and the one score (:class:`Scorer`, :func:`beats_doing_nothing`);
* :mod:`lgbnd.plan.result`: what a planner returns (:class:`PlanDecision`: a trajectory
  predicted to beat doing nothing, or doing nothing) and its description in words;
* :mod:`lgbnd.plan.mppi`: MPPI over trajectory-family parameters with the model as dynamics;
* :mod:`lgbnd.plan.sharded`: the same dynamics with each batch split over processes;
* :mod:`lgbnd.plan.tasks`: executors and the multi-step task loop (plan, execute, observe);
* :mod:`lgbnd.plan.heuristic`: the DP baseline planner.
"""

from lgbnd.plan.mppi import (
    COST_SAFETY,
    EXCESS_SHARE,
    HEURISTIC_PROPOSALS,
    PROBE_BATCH,
    BatchPrediction,
    Dynamics,
    ExcessPrior,
    ModelDynamics,
    ParamSpace,
    StepCost,
    affordable_batch,
    draw_samples,
    interleave,
    mppi_update,
    plan_mppi,
)
from lgbnd.plan.result import Candidate, PlanDecision, decide, describe, verdict_line
from lgbnd.plan.scene import (
    DEFAULT_DEPTH,
    STATE_FAMILY,
    STATES,
    Carried,
    PlanningError,
    Scorer,
    Workspace,
    as_store,
    beats_doing_nothing,
    carried_particles,
    check_state,
    current_heightmap,
    entry_surface,
    heightmap_l1,
    motion_ranges,
    planning_terrain,
    scored_cells,
    tool_path,
)
from lgbnd.plan.tasks import Executor, ModelExecutor, Observation, Planner, TaskResult, receding_horizon, run_task
from lgbnd.plan.sharded import ShardedDynamics, planner_dynamics
from lgbnd_types import VERDICTS

__all__ = [
    "COST_SAFETY",
    "DEFAULT_DEPTH",
    "EXCESS_SHARE",
    "HEURISTIC_PROPOSALS",
    "PROBE_BATCH",
    "STATES",
    "STATE_FAMILY",
    "VERDICTS",
    "BatchPrediction",
    "Candidate",
    "Carried",
    "Dynamics",
    "ExcessPrior",
    "Executor",
    "ModelDynamics",
    "ModelExecutor",
    "Observation",
    "ParamSpace",
    "PlanDecision",
    "Planner",
    "PlanningError",
    "Scorer",
    "ShardedDynamics",
    "StepCost",
    "TaskResult",
    "Workspace",
    "affordable_batch",
    "as_store",
    "beats_doing_nothing",
    "carried_particles",
    "check_state",
    "current_heightmap",
    "decide",
    "describe",
    "draw_samples",
    "entry_surface",
    "heightmap_l1",
    "interleave",
    "motion_ranges",
    "mppi_update",
    "plan_mppi",
    "planner_dynamics",
    "planning_terrain",
    "receding_horizon",
    "run_task",
    "scored_cells",
    "tool_path",
    "verdict_line",
]
