"""MPPI's batch sharded over processes: planner dynamics that use every core (issue 12).

Two OpenMP threads on a small shared machine lose to one (barrier waits), so a plan gets
more rollouts from more cores only through processes. :class:`ShardedDynamics` is a
:class:`lgbnd.plan.mppi.Dynamics` that cuts every batch of tool paths into ``shards``
contiguous chunks of about equal work (model steps), rolls the first out in this process
and the others in worker processes (one torch thread each, each with a copy of the same
model), and joins the predictions in the batch's order. A sample is predicted exactly as
one :class:`~lgbnd.plan.mppi.ModelDynamics` would predict it; only the batch it shares its
matrix products with changes, which moves results by float32 rounding.

The workers start (and receive the model) when the object is made, outside any request's
time budget, and are reused by every plan until :meth:`close`. Deadlines are
``time.perf_counter()`` values, which on Linux read one system-wide monotonic clock, so
they mean the same instant in every worker on the machine.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

import numpy as np

from lgbnd.model.dynamics import LGBND
from lgbnd.model.fused import cpu_kernels
from lgbnd.model.machine import keep_freed_memory
from lgbnd.plan.mppi import BatchPrediction, ModelDynamics, StepCost
from lgbnd.plan.scene import is_carrying

_WORKER: ModelDynamics | None = None


def _init_worker(model: LGBND, hold_threshold: int) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)
    keep_freed_memory()  # what loading a checkpoint sets up in the parent: the allocator, the fused kernels
    cpu_kernels()
    _WORKER = ModelDynamics(model.eval(), hold_threshold)


def _ready() -> bool:
    return _WORKER is not None


def _predict_chunk(store, paths, grid, carried, deadline) -> BatchPrediction:
    return _WORKER.predict(store, paths, grid, carried=carried, deadline=deadline)


def split_by_work(steps: Sequence[int], shards: int) -> list[slice]:
    """Contiguous slices of a batch (its paths' step counts, in order), one per shard, of about
    equal total steps; none is empty, so there are at most ``len(steps)`` of them."""
    n = len(steps)
    shards = max(1, min(int(shards), n))
    cum = np.cumsum(np.asarray(steps, np.float64) + 1e-9)  # +eps: zero-step paths still split by count
    cuts = [0]
    for k in range(1, shards):
        i = int(np.searchsorted(cum, cum[-1] * k / shards, side="left")) + 1
        cuts.append(min(max(i, cuts[-1] + 1), n - (shards - k)))
    cuts.append(n)
    return [slice(a, b) for a, b in zip(cuts, cuts[1:])]


class ShardedDynamics:
    """L-GBND planner dynamics over ``shards`` processes (this one and ``shards - 1`` workers).

    Use it where :class:`~lgbnd.plan.mppi.ModelDynamics` is used; ``close()`` (or a ``with``
    block) stops the workers. ``shards=1`` runs everything here, like ModelDynamics.
    """

    def __init__(self, model: LGBND, shards: int = 2, hold_threshold: int = 3):
        if int(shards) < 1:
            raise ValueError(f"shards must be >= 1, got {shards}")
        self.model = model
        self.scoop = model.scoop
        self.shards = int(shards)
        self._local = ModelDynamics(model, hold_threshold)
        self.step_cost = StepCost()  # per sample-step in one process: a batch's wall time over its busiest shard's steps
        self._pool = None
        if self.shards > 1:
            self._pool = ProcessPoolExecutor(self.shards - 1, mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker, initargs=(model, hold_threshold))
            # start every worker now (spawn + model load take seconds), not inside a plan's budget
            for ok in [self._pool.submit(_ready) for _ in range(self.shards - 1)]:
                ok.result()

    def predict(self, store, paths, grid, *, carried=None, deadline=None) -> BatchPrediction:
        paths = [np.asarray(p, np.float64) for p in paths]
        t0 = time.perf_counter()
        parts = split_by_work([len(p) - 1 for p in paths], self.shards if self._pool else 1)
        try:
            remote = [self._pool.submit(_predict_chunk, store, paths[s], grid, carried, deadline) for s in parts[1:]]
            preds = [self._local.predict(store, paths[parts[0]], grid, carried=carried, deadline=deadline)]
            preds += [f.result() for f in remote]
        except BrokenProcessPool as e:
            raise RuntimeError(f"a planner worker process died ({e}); make a new ShardedDynamics") from e
        pred = BatchPrediction(
            heightmaps=np.concatenate([p.heightmaps for p in preds]),
            holding=np.concatenate([p.holding for p in preds]),
            done=np.concatenate([p.done for p in preds]),
            skipped=np.concatenate([p.skipped for p in preds]),
            sample_steps=sum(p.sample_steps for p in preds),
        )
        self.step_cost.measure(is_carrying(carried), time.perf_counter() - t0, max(p.sample_steps for p in preds))
        return pred

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "ShardedDynamics":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def planner_dynamics(model: LGBND, shards: int = 1):
    """ModelDynamics for one process, ShardedDynamics for several."""
    return ModelDynamics(model) if int(shards) <= 1 else ShardedDynamics(model, shards)
