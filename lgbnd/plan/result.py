"""What a planner returns: a trajectory predicted to beat doing nothing, or doing nothing.

Never worse than doing nothing: doing nothing is always a candidate. A trajectory is
returned only when it beats it (:func:`lgbnd.plan.scene.beats_doing_nothing`: a scoop lowers
the L1, a dump empties the scoop without raising it); otherwise the plan is to do nothing,
with the verdict ``"no_improvement"`` (the best rejected trajectory in ``candidate``) or
``"not_evaluated"`` (no rollout finished within the budget). See :class:`PlanDecision`;
:func:`describe` and :func:`verdict_line` say it in words.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lgbnd_types import FAMILIES, Grid, Heightmap, PlanVerdict, TrajectoryParams


@dataclass
class Candidate:
    """One evaluated trajectory: what it is, what it is predicted to do, and its score."""

    params: TrajectoryParams
    poses: np.ndarray  # (T+1, 6) tool poses, one per 0.1 s step
    predicted: Heightmap | None  # predicted terrain after it, on the target's grid (None: not evaluated)
    score: float  # predicted L1 to the target (m); NaN if not evaluated
    state_after: str  # predicted scoop state after it


@dataclass
class PlanDecision(PlanVerdict):
    """What to do next, and why: never worse than doing nothing.

    ``verdict`` is ``"improves"`` when a trajectory is predicted to beat doing nothing
    (:func:`beats_doing_nothing`); then ``params``/``poses`` are that trajectory and
    ``predicted``/``score`` what it is predicted to leave. Otherwise the plan is to do
    nothing: ``params`` is None, ``poses`` is empty (0, 6), ``predicted`` is the terrain
    now and ``score == current_score``; the verdict says why (``"no_improvement"``:
    candidates were evaluated and none beat doing nothing, the best of them is in
    ``candidate``; ``"not_evaluated"``: no candidate was scored within the budget).
    """

    planner: str  # "mppi" | "heuristic"
    family: str  # "pds" | "dump": the family that was searched
    verdict: str  # one of lgbnd_types.VERDICTS
    params: TrajectoryParams | None  # the trajectory to execute; None = do nothing
    poses: np.ndarray  # (T+1, 6) tool poses, one per 0.1 s step; (0, 6) = do nothing
    predicted: Heightmap  # predicted terrain after executing the plan, on the target's grid
    score: float  # predicted L1 to the target after the plan (m); <= current_score
    current_score: float  # L1 of the terrain before the trajectory (m)
    rollouts: int  # trajectories evaluated with the model (predictions that finished)
    iterations: int  # sampling iterations started
    elapsed: float  # seconds
    history: list[float] = field(default_factory=list)  # best score found in each iteration (NaN: none finished)
    batch_sizes: list[int] = field(default_factory=list)  # trajectories rolled out in each iteration
    stopped_by: str = "iterations"  # "budget" | "iterations"
    truncated_batch: bool = False  # the last batch was cut mid-rollout by the deadline
    state_after: str = "empty"  # predicted scoop state after the plan
    candidate: Candidate | None = None  # the best evaluated trajectory when it was rejected (verdict no_improvement)
    seed: int | None = None
    # verdict not_evaluated: about how long one rollout of the shortest trajectory drawn takes here (s, the
    # measured step cost times its steps), the least budget that could evaluate one; None when unknown
    rollout_s: float | None = None
    first_improving_s: float | None = None  # seconds into the search when the first improving trajectory was found
    restarts: int = 0  # times the sampling distribution collapsed and was widened again (MPPI)
    # MPPI, per iteration: {"drawn": paths drawn, "chosen": those rolled out, "done": those that finished}
    # (plan_mppi(replay=...) re-runs the search from it and the seed); shards: processes a batch was split over
    schedule: list[dict] = field(default_factory=list)
    shards: int = 1
    screened: int = 0  # paths ranked by the cheap screen before the model judged the best of them (MPPI)

    @property
    def budget_exhausted(self) -> bool:
        """The time budget ended the search (before a requested iteration count was reached)."""
        return self.stopped_by == "budget"



def decide(planner: str, family: str, state: str, grid: Grid, now: np.ndarray, current_score: float,
           best: Candidate | None, accepted: Candidate | None, **stats) -> PlanDecision:
    """The plan from a search: ``accepted`` (the best candidate that beats doing nothing), else do nothing.

    ``best`` is the best evaluated candidate, accepted or not; ``stats`` are the remaining
    :class:`PlanDecision` fields (rollouts, iterations, elapsed, history, ...).
    """
    if accepted is not None:
        return PlanDecision(planner, family, "improves", accepted.params, accepted.poses, accepted.predicted,
                          accepted.score, current_score, state_after=accepted.state_after, **stats)
    verdict = "no_improvement" if best is not None else "not_evaluated"
    return PlanDecision(planner, family, verdict, None, np.empty((0, 6)), grid.heightmap(np.asarray(now, np.float32)),
                      current_score, current_score, state_after=state, candidate=best, **stats)


def verdict_line(verdict: str, current_score: float, score: float, seconds: float,
                 candidate_score: float | None = None, family: str | None = None,
                 rollout_s: float | None = None) -> str:
    """One sentence a person can act on: what a plan is predicted to do, or why it does nothing (scores in m).

    A dump that empties the scoop where no scored cell changes (a spoil area) leaves the L1
    as it is; it is executed for the scoop it frees, and says so (``family="dump"``).
    """
    now = current_score * 1e3
    if verdict == "improves" and family == "dump" and score >= current_score:
        return (f"verdict: empties the scoop without changing the L1 to target ({now:.2f} mm): "
                "the scoop is free for the next scoop")
    if verdict == "improves":
        return (f"verdict: improves by {(current_score - score) * 1e3:.2f} mm (predicted L1 to target "
                f"{score * 1e3:.2f} mm, now {now:.2f} mm)")
    if verdict == "no_improvement":
        best = "" if candidate_score is None else f"; best candidate predicted {candidate_score * 1e3:.2f} mm"
        if candidate_score is not None and candidate_score < current_score and family != "dump":
            best += ", a gain too small to trust"  # below the planner's min_gain margin
        return f"verdict: no improving plan found in {seconds:.1f} s: do nothing (L1 now {now:.2f} mm{best})"
    larger = "give a larger budget" if rollout_s is None else \
        f"give a budget above {rollout_s:.1f} s (one rollout takes about that here)"
    return f"verdict: not evaluated: no rollout finished within {seconds:.1f} s: do nothing (L1 now {now:.2f} mm); {larger}"


def describe(plan: PlanDecision) -> list[str]:
    """Human-readable lines: the verdict, the trajectory with units (if any), rollouts, time."""
    candidate_score = None if plan.candidate is None else plan.candidate.score
    lines = [verdict_line(plan.verdict, plan.current_score, plan.score, plan.elapsed, candidate_score, plan.family,
                          plan.rollout_s)]
    shown = plan.params if plan.params is not None else (plan.candidate.params if plan.candidate else None)
    if shown is not None:
        specs = {s.name: s for s in FAMILIES[shown.family]}
        poses = plan.poses if plan.params is not None else plan.candidate.poses
        role = "trajectory" if plan.params is not None else "rejected candidate (not to execute)"
        lines.append(f"planner: {plan.planner}   {role}: {shown.family} ({len(poses) - 1} steps, "
                     f"{(len(poses) - 1) * 0.1:.1f} s of motion)")
        for name, value in shown.as_dict().items():
            lines.append(f"  {name:<12} {value:>9.4f} {specs[name].unit:<4} {specs[name].doc}")
    else:
        lines.append(f"planner: {plan.planner}   trajectory: none ({plan.family} searched)")
    sizes = ", ".join(str(b) for b in plan.batch_sizes) if plan.batch_sizes else "-"
    first = "" if plan.first_improving_s is None else f"; first improving trajectory after {plan.first_improving_s:.2f} s"
    screen = f", the best of {plan.screened} screened" if plan.screened else ""
    lines.append(f"rollouts: {plan.rollouts}{screen} in {plan.iterations} iteration(s) (batches {sizes}), {plan.elapsed:.2f} s "
                 f"(stopped by {plan.stopped_by}{', last batch cut short' if plan.truncated_batch else ''}{first})")
    lines.append(f"scoop after: {plan.state_after}")
    return lines
