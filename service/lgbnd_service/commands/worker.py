"""``lgbnd worker``: a model worker consuming the Redis Streams job queue.

    lgbnd worker --redis redis://redis:6379/0 --models-dir /models --model sand-v1 --model gravel-v1

Without ``--model`` the worker holds every checkpoint in ``--models-dir``. SIGTERM / Ctrl-C
finish and acknowledge the batch in progress, then deregister.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys


def _runner_from_spec(spec: str):
    if spec == "synthetic":
        from lgbnd_service.redis_queue import synthetic_runner

        return synthetic_runner
    module, _, name = spec.partition(":")
    if not name:
        raise ValueError(f"--runner: expected 'predict', 'synthetic' or module:function, got {spec!r}")
    try:
        runner = getattr(importlib.import_module(module), name)
    except ImportError as e:
        raise ValueError(f"--runner {spec}: cannot import {module!r} ({e})") from None
    except AttributeError:
        raise ValueError(f"--runner {spec}: module {module!r} has no {name!r}") from None
    if not callable(runner):
        raise ValueError(f"--runner {spec}: {name!r} is not a function")
    return runner


def _device(args):
    """The torch.device --device (else LGBND_DEVICE, else cpu) names here; CUDA asked for and missing is one
    line naming where it was asked for, before the worker connects to anything."""
    from lgbnd.model.machine import DEFAULT_DEVICE, DEVICE_ENV, resolve_device

    if args.device:
        return resolve_device(args.device, "--device")
    return resolve_device(os.environ.get(DEVICE_ENV) or DEFAULT_DEVICE, DEVICE_ENV)


def cmd_worker(args) -> None:
    from lgbnd.model.machine import check_shards, describe_device, device_label
    from lgbnd_service.redis_queue import Worker, WorkerConfig
    from lgbnd_service.redis_queue.keys import safe_url

    device = _device(args)
    if args.plan_shards > 1 and device.type != "cpu":  # shards are CPU processes; a GPU batches in one
        raise ValueError(f"--plan-shards {args.plan_shards} splits plans over CPU processes: give 1 on {device}")
    check_shards(args.plan_shards, "--plan-shards")
    models = list(args.model or [])
    if args.runner == "predict":
        from pathlib import Path

        import torch

        from lgbnd_service.config import Settings
        from lgbnd_service.models import ModelRegistry
        from lgbnd_service.runner import ModelRunner

        settings = Settings.from_env()
        models_dir = Path(args.models_dir) if args.models_dir else settings.models_dir
        torch.set_num_threads(args.threads)
        random_init = args.random_init or settings.allow_random_init
        runner = ModelRunner(ModelRegistry(models_dir, allow_random_init=random_init, device=device),
                             plan_shards=args.plan_shards)
        names = runner.names()
        unknown = [m for m in models if m not in names]
        if unknown:
            raise ValueError(f"--model: {unknown} not in {models_dir} (available: {names})")
        models = models or names
    else:
        runner = _runner_from_spec(args.runner)
        if not models:
            raise ValueError("--model is required with a custom --runner")
    cfg = WorkerConfig(
        url=args.redis,
        prefix=args.prefix,
        models=tuple(models),
        max_batch_size=args.max_batch_size,
        max_batch_cost=args.max_batch_particles,
        batch_window_ms=args.batch_window_ms,
        heartbeat_s=args.heartbeat_s,
        worker_ttl_s=max(args.heartbeat_s * 3, 1.0),
        claim_idle_s=args.claim_idle_s,
        reclaim_every_s=min(1.0, args.claim_idle_s / 2),
        max_deliveries=args.max_deliveries,
        **describe_device(device),
    )
    if args.worker_id:
        cfg.worker_id = args.worker_id
    worker = Worker(runner, cfg)

    def _stop(signum, frame):
        worker.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(f"lgbnd worker {cfg.worker_id}: models {list(cfg.models)} on {device_label(describe_device(device))}, "
          f"queue {args.prefix}@{safe_url(args.redis)}", file=sys.stderr, flush=True)
    try:
        worker.run_forever()
    finally:
        getattr(runner, "close", lambda: None)()
    print(f"lgbnd worker {cfg.worker_id}: stopped ({worker.stats})", file=sys.stderr, flush=True)


def register(subparsers) -> None:
    from lgbnd.cli.options import device_option

    p = subparsers.add_parser("worker", help="run a model worker on the Redis Streams job queue")
    p.add_argument("--redis", default=os.environ.get("LGBND_REDIS_URL", "redis://127.0.0.1:6379/0"),
                   help="Redis URL (env LGBND_REDIS_URL)")
    p.add_argument("--prefix", default=os.environ.get("LGBND_REDIS_PREFIX", "lgbnd"), help="key prefix (env LGBND_REDIS_PREFIX)")
    p.add_argument("--models-dir", help="checkpoint folders (default: LGBND_MODELS_DIR or the repo's models/)")
    p.add_argument("--random-init", action="store_true",
                   help="hold a randomly initialised, untrained model when the models dir holds no checkpoint "
                        "(env LGBND_ALLOW_RANDOM_INIT), as lgbnd serve --random-init")
    p.add_argument("--model", action="append", help="a model to hold (repeatable; default: all in --models-dir)")
    p.add_argument("--runner", default="predict", help="predict (default) | synthetic | module:function")
    p.add_argument("--max-batch-size", type=int, default=int(os.environ.get("LGBND_MAX_BATCH_SIZE", 32)))
    p.add_argument("--max-batch-particles", type=int, default=int(os.environ.get("LGBND_MAX_BATCH_PARTICLES", 400_000)))
    p.add_argument("--batch-window-ms", type=float, default=float(os.environ.get("LGBND_MAX_WAIT_MS", 5.0)))
    p.add_argument("--heartbeat-s", type=float, default=1.0)
    p.add_argument("--claim-idle-s", type=float, default=10.0, help="reclaim a dead worker's jobs after this idle time")
    p.add_argument("--max-deliveries", type=int, default=3, help="dead-letter a job after this many failed deliveries")
    # defaults as text: argparse checks them when `worker` is parsed (a bad variable is one line there, not a
    # traceback of every lgbnd command)
    p.add_argument("--threads", type=int, default=os.environ.get("LGBND_TORCH_THREADS", "1"),
                   help="torch CPU threads (env LGBND_TORCH_THREADS)")
    p.add_argument("--plan-shards", type=int, default=os.environ.get("LGBND_PLAN_SHARDS", "1"),
                   help="processes each plan's MPPI batches are split over (env LGBND_PLAN_SHARDS): 1 to the CPU "
                        "cores this process may use; 1 on a GPU")
    device_option(p, default=None, help="where the models run: cpu, cuda or cuda:N (a GPU; an error where CUDA is not "
                  "available, never a quiet CPU), auto (the first GPU if there is one); default env LGBND_DEVICE, "
                  "else cpu")
    p.add_argument("--worker-id", help="consumer name (default: host-pid-random)")
    p.set_defaults(func=cmd_worker)


def main(argv: list[str] | None = None) -> int:
    """``python -m lgbnd_service.commands.worker``: ``lgbnd worker`` as it runs there (checked options, one line
    and exit 2 for bad input), without the rest of the ``lgbnd`` command line."""
    from lgbnd.cli import run_command
    from lgbnd.cli.options import Parser

    parser = Parser(prog="lgbnd")
    register(parser.add_subparsers(dest="command", required=True))
    return run_command(parser.parse_args(["worker", *(sys.argv[1:] if argv is None else argv)]))


if __name__ == "__main__":  # python -m lgbnd_service.commands.worker ... (same options as `lgbnd worker`)
    sys.exit(main())
