"""Prometheus metrics (one registry per app, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from lgbnd_service.batching import Hooks

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)
SIZE_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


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

    # batcher hooks
    def batch(self, size: int, cost: int, seconds: float) -> None:
        self.batch_size.observe(size)
        self.batch_particles.observe(cost)
        self.model_seconds.observe(seconds)

    def dropped(self, reason: str) -> None:
        self.dropped_total.labels(reason).inc()

    def depth(self, n: int) -> None:
        self.queue_depth.set(n)

    def plan_finished(self, state: str, seconds: float) -> None:
        self.plan_jobs.labels(state).inc()
        self.plan_seconds.observe(seconds)
