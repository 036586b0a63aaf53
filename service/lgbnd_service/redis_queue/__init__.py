"""Redis Streams job queue, split along its seams:

* ``keys``     the key schema, the result envelope and the errors both sides share;
* ``backend``  ``RedisStreamsBackend``, the API side (a ``BatchBackend``; never imports torch);
* ``worker``   ``Worker`` / ``WorkerConfig``, the model side (``lgbnd worker``);
* the runner the worker calls lives in ``lgbnd_service.runner`` (predict batches and plans).
"""

from lgbnd_service.batching import BackendUnavailable
from lgbnd_service.redis_queue.backend import RedisStreamsBackend
from lgbnd_service.redis_queue.keys import GROUP, JobFailed, Keys, result_envelope
from lgbnd_service.redis_queue.worker import StreamEntry, Worker, WorkerConfig, rebase_arrival
from lgbnd_service.runner import predict_runner, synthetic_runner

__all__ = ["GROUP", "BackendUnavailable", "JobFailed", "Keys", "RedisStreamsBackend", "StreamEntry", "Worker",
           "WorkerConfig", "predict_runner", "rebase_arrival", "result_envelope", "synthetic_runner"]
