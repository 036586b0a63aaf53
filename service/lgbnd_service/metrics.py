"""Prometheus metrics (one registry per app, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from lgbnd_service.batching import Hooks

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)
SIZE_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
ERROR_BUCKETS = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1)  # m of L1
# m; a gain is negative where the plan left the terrain further from the target
GAIN_BUCKETS = (-0.02, -0.01, -0.005, -0.002, -0.001, -1e-5, 1e-5, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05)


class Metrics(Hooks):
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("lgbnd_requests", "HTTP requests", ["route", "method", "status"], registry=r)
        self.latency = Histogram(
            "lgbnd_request_latency_seconds", "HTTP request latency", ["route"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.batch_size = Histogram("lgbnd_batch_size", "predict requests per model call", buckets=SIZE_BUCKETS, registry=r)
        self.batch_particles = Histogram(
            "lgbnd_batch_particles",
            "particles in reach of the tool per model call",
            buckets=(1e2, 1e3, 3e3, 1e4, 3e4, 1e5, 3e5, 1e6),
            registry=r,
        )
        self.model_seconds = Histogram(
            "lgbnd_model_call_seconds", "duration of a batched model call", buckets=LATENCY_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("lgbnd_queue_depth", "predict requests waiting for a batch", registry=r)
        self.dropped_total = Counter("lgbnd_dropped", "requests dropped before model time", ["reason"], registry=r)
        self.plan_jobs = Counter("lgbnd_plan_jobs", "finished plan jobs", ["state"], registry=r)
        self.plan_seconds = Histogram("lgbnd_plan_seconds", "plan job duration", buckets=LATENCY_BUCKETS, registry=r)
        self.plans_active = Gauge("lgbnd_plans_active", "plan jobs queued or running", registry=r)
        self.session_log_errors = Counter("lgbnd_session_log_errors", "exchanges the session log could not write", registry=r)
        # plan outcomes reported by clients: how the model does on their material
        self.outcomes = Counter("lgbnd_outcomes", "plan outcomes reported", ["model"], registry=r)
        self.outcomes_made_worse = Counter("lgbnd_outcomes_made_worse", "reported plans whose observed L1 rose",
                                           ["model"], registry=r)
        self.outcome_prediction_error = Histogram(
            "lgbnd_outcome_prediction_error_meters", "mean |observed - predicted| over a plan's scored cells",
            ["model"], buckets=ERROR_BUCKETS, registry=r)
        self.outcome_observed_gain = Histogram(
            "lgbnd_outcome_observed_gain_meters", "L1 before - L1 observed after a reported plan", ["model"],
            buckets=GAIN_BUCKETS, registry=r)
        self.outcome_predicted_gain = Histogram(
            "lgbnd_outcome_predicted_gain_meters", "L1 before - L1 predicted, of the reported plans", ["model"],
            buckets=GAIN_BUCKETS, registry=r)

    # batcher hooks
    def batch(self, size: int, cost: int, seconds: float) -> None:
        self.batch_size.observe(size)
        self.batch_particles.observe(cost)
        self.model_seconds.observe(seconds)

    def dropped(self, reason: str) -> None:
        self.dropped_total.labels(reason).inc()

    def depth(self, n: int) -> None:
        self.queue_depth.set(n)

    def outcome(self, result) -> None:
        """One reported plan outcome (``lgbnd_client.wire.OutcomeResult``)."""
        self.outcomes.labels(result.model).inc()
        if result.made_worse:
            self.outcomes_made_worse.labels(result.model).inc()
        self.outcome_prediction_error.labels(result.model).observe(result.prediction_error)
        self.outcome_observed_gain.labels(result.model).observe(result.observed_gain)
        self.outcome_predicted_gain.labels(result.model).observe(result.predicted_gain)

    def plan_finished(self, state: str, seconds: float) -> None:
        self.plan_jobs.labels(state).inc()
        self.plan_seconds.observe(seconds)
