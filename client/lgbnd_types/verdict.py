"""A plan's verdict, one vocabulary for the core planner, the service's wire format and the SDK."""

from __future__ import annotations

# improves: execute the trajectory; no_improvement: candidates were scored and none beats doing
# nothing; not_evaluated: none was scored within the budget (both mean: do nothing)
VERDICTS = ("improves", "no_improvement", "not_evaluated")


class PlanVerdict:
    """What a plan's ``verdict``, ``score`` and ``current_score`` (m of L1 to the target) say.

    A mixin for the plan records (``lgbnd.plan.result.PlanDecision``, ``lgbnd_client.Plan``).
    """

    verdict: str
    score: float
    current_score: float

    @property
    def improves(self) -> bool:
        """The plan is a trajectory predicted to beat doing nothing."""
        return self.verdict == "improves"

    @property
    def evaluated(self) -> bool:
        """At least one candidate was scored (for MPPI: at least one rollout finished)."""
        return self.verdict != "not_evaluated"

    @property
    def gain(self) -> float:
        """Predicted drop of the L1 to the target (m), >= 0 (0 when doing nothing)."""
        return float(self.current_score - self.score)
