"""The model side of the seam: ``ModelRunner`` owns the models and runs every model call.

The in-process batcher and ``lgbnd worker`` hand it the same jobs: ``runner(model, payloads)``
runs a batch of ``PredictJob``s as one rollout, ``runner.run_plan(model, spec, context)`` runs
one ``PlanSpec`` with ``lgbnd.plan.plan_mppi``. A plan reports its progress (iterations,
rollouts, best score so far) through the context after every batched prediction and stops at
the next one once the context says it was cancelled. Its budget counts from when the API
accepted the job (``PlanSpec.accepted_at``), so time spent queued, or on a worker that died,
is not granted twice. Plan results travel as the JSON of the wire ``PlanResult``.

``synthetic_runner`` is a cheap deterministic runner (no torch) for queue tests and benchmarks.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from lgbnd_client.wire import BatchStep, CandidateMsg, HeightmapMsg, PlanResult, TrajectoryMsg, poses_to_msgs
from lgbnd_service.batching import PlanContext
from lgbnd_service.models import ModelMeta, ModelRegistry
from lgbnd_service.plans import PlanCancelled, PlanFailed, PlanSpec


class ModelRunner:
    """Runs predict batches and plans on the models of a ``ModelRegistry`` (loaded on first use)."""

    def __init__(self, registry: ModelRegistry, plan_shards: int = 1):
        self.registry = registry
        self.plan_shards = int(plan_shards)  # processes each plan's MPPI batches are split over
        # (name, precision) -> lgbnd.plan.ModelDynamics / ShardedDynamics (plan thread only)
        self._dynamics_by_model: dict[tuple[str, str], object] = {}

    def names(self) -> list[str]:
        return self.registry.names()

    def meta(self, name: str) -> ModelMeta:
        return self.registry.meta(name)

    def __call__(self, model: str, payloads: list) -> list:
        from lgbnd_service.engine import run_predict_batch

        return run_predict_batch(self.registry.get(model), payloads)

    def _dynamics(self, name: str, model):
        """One planner dynamics per model, kept across plans: its cost estimate sizes the next plan's first
        batch, and with ``plan_shards > 1`` its worker processes serve every plan."""
        from lgbnd.plan import planner_dynamics

        key = (name, model.precision)
        dyn = self._dynamics_by_model.get(key)
        if dyn is None or dyn.model is not model:
            if dyn is not None:
                dyn.close()
            dyn = self._dynamics_by_model[key] = planner_dynamics(model, self.plan_shards)
        return dyn

    def prepare_plans(self, name: str | None = None) -> None:
        """Start the planner's worker processes for a model now, so no plan's budget pays for them."""
        model = self.registry.get(name)
        self._dynamics(name or self.registry.default, model)

    def close(self) -> None:
        """Stop the planner's worker processes."""
        for dyn in self._dynamics_by_model.values():
            dyn.close()
        self._dynamics_by_model.clear()

    def run_plan(self, name: str, spec: PlanSpec, context: PlanContext) -> str | BaseException:
        """The plan's ``PlanResult`` JSON, or the ``PlanFailed`` / ``PlanCancelled`` to answer with."""
        from lgbnd.model.terrain import TerrainStore
        from lgbnd.plan import PlanningError, Scorer

        started = time.time()
        progress = {"iterations": 0, "rollouts": 0, "best_score": None, "elapsed_s": 0.0, "started_at": started}
        context.report(progress)
        budget = max(0.0, spec.budget - max(0.0, started - spec.accepted_at)) if spec.accepted_at else spec.budget
        try:
            model = self.registry.get(name).with_precision(spec.precision)
            store = TerrainStore(spec.positions, history=model.history, frame_id=spec.frame_id)
            scorer = Scorer.of(spec.target, spec.mask, store, reference=spec.reference)
            dyn = _ProgressDynamics(self._dynamics(name, model), context, scorer, progress)
            res = plan_of_spec(dyn, model, spec, store, budget)
            return plan_message(name, res, spec.encoding, spec.precision, spec.motions).model_dump_json()
        except PlanCancelled as e:
            return e
        except (PlanningError, ValueError) as e:
            return PlanFailed(f"plan: {e}", 422, getattr(e, "field", None) or "body")
        except Exception as e:  # noqa: BLE001 - one plan fails, the runner keeps going
            return PlanFailed(f"internal error: {type(e).__name__}: {e}", 500, None)


def plan_of_spec(dynamics, model, spec: PlanSpec, store, budget: float | None, replay: list[dict] | None = None,
                 seed: int | None = None):
    """The service's plan of a request: ``lgbnd.plan.plan_mppi`` with the request's settings and the
    service's search defaults. With ``replay`` (a logged ``schedule``) and its ``seed``, the logged plan
    again (``lgbnd replay``)."""
    from lgbnd.plan import EXCESS_SHARE, HEURISTIC_PROPOSALS, Workspace, motion_ranges, plan_mppi

    return plan_mppi(
        dynamics,
        store,
        spec.target,
        mask=spec.mask,
        state=spec.state,
        budget=budget,
        batch_size=spec.batch_size,
        seed=spec.seed if seed is None else seed,
        iterations=spec.iterations,
        workspace=Workspace(*(spec.workspace or spec.target.extent), tool_box=spec.tool_box),
        tool_pose=spec.tool_pose,
        heuristic_proposals=HEURISTIC_PROPOSALS,
        excess_share=EXCESS_SHARE,
        param_ranges=motion_ranges(spec.motions, model.trained_motions),
        replay=replay,
        reference=spec.reference,
        screen=spec.screen,
    )


class _ProgressDynamics:
    """Wraps planner dynamics: counts rollouts, tracks the best score, reports, honours cancellation."""

    def __init__(self, inner, context: PlanContext, scorer, progress: dict):
        self.inner = inner
        self.scoop = inner.scoop
        self.model = getattr(inner, "model", None)
        self.context = context
        self.scorer = scorer  # lgbnd.plan.Scorer: the planner's own score
        self.progress = progress

    @property
    def step_cost(self):
        """The inner dynamics' cost estimate (the planner sizes its batches with it)."""
        return self.inner.step_cost

    @property
    def shards(self) -> int:
        """The processes the inner dynamics splits a batch over (the planner sizes its batches with it)."""
        return int(getattr(self.inner, "shards", 1))

    def predict(self, store, paths, grid, **kw):
        if self.context.cancelled():
            raise PlanCancelled("the plan was cancelled")
        pred = self.inner.predict(store, paths, grid, **kw)
        prog = self.progress
        prog["iterations"] += 1
        done = int(pred.done.sum())
        prog["rollouts"] += done
        if done:
            best = float(self.scorer.l1(self.scorer.rendered(pred.heightmaps[pred.done])).min())
            if prog["best_score"] is None or best < prog["best_score"]:
                prog["best_score"] = best
        prog["elapsed_s"] = time.time() - prog["started_at"]
        self.context.report(prog)
        return pred


def _finite_or_none(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def plan_message(model: str, res, encoding: str, precision: str = "fp32", motions: str = "trained") -> PlanResult:
    """The wire form of an ``lgbnd.plan.result.PlanDecision``."""

    def heightmap(hm):
        return None if hm is None else HeightmapMsg.from_heightmap(hm, encoding)

    c = res.candidate
    return PlanResult(
        model=model,
        planner=res.planner,
        family=res.family,
        verdict=res.verdict,
        trajectory=None if res.params is None else TrajectoryMsg(family=res.family, params=res.params.as_dict()),
        poses=poses_to_msgs(res.poses),
        predicted=heightmap(res.predicted),
        score=_finite_or_none(res.score),
        current_score=float(res.current_score),
        rollouts=res.rollouts,
        screened=res.screened,
        iterations=res.iterations,
        batch_sizes=list(res.batch_sizes),
        time_s=res.elapsed,
        score_history=[_finite_or_none(v) for v in res.history],
        stopped_by=res.stopped_by,
        state_after=res.state_after,
        candidate=None if c is None else CandidateMsg(
            trajectory=TrajectoryMsg(family=c.params.family, params=c.params.as_dict()),
            poses=poses_to_msgs(c.poses), predicted=heightmap(c.predicted), score=float(c.score),
            state_after=c.state_after),
        seed=res.seed,
        rollout_s=res.rollout_s,
        first_improving_s=res.first_improving_s,
        schedule=[BatchStep(**s) for s in res.schedule],
        shards=res.shards,
        precision=precision,
        motions=motions,
    )


def predict_runner(models_dir, default: str | None = None, allow_random_init: bool = False,
                   threads: int = 1, plan_shards: int = 1) -> tuple[ModelRunner, list[str]]:
    """The service's runner over a ``ModelRegistry`` of ``models_dir`` (for ``lgbnd worker``), and its models."""
    import torch

    torch.set_num_threads(threads)
    runner = ModelRunner(ModelRegistry(models_dir, default=default, allow_random_init=allow_random_init),
                         plan_shards=plan_shards)
    return runner, runner.names()


def synthetic_runner(model: str, payloads: list) -> list:
    """A cheap deterministic runner for tests and benchmarks (no torch).

    Each payload is a dict: ``x`` (number), optional ``poison`` (the whole batch raises),
    ``sleep`` (seconds per batch; the max over the batch), ``sleep_per_job`` and ``blob`` (an
    array, echoed back). Returns ``{"y": 2 * x, "model": model, "worker": pid, "batch": n}`` per job.
    """
    if any(p.get("poison") for p in payloads):
        raise RuntimeError("poison job")
    time.sleep(max(p.get("sleep", 0.0) for p in payloads) + sum(p.get("sleep_per_job", 0.0) for p in payloads))
    out = [{"y": 2 * p["x"], "model": model, "worker": os.getpid(), "batch": len(payloads)} for p in payloads]
    for o, p in zip(out, payloads):
        if "blob" in p:  # echo an array back: a result as big as a predicted heightmap / cloud
            o["blob"] = np.asarray(p["blob"]) if isinstance(p["blob"], np.ndarray) else p["blob"]
    return out
