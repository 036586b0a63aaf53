"""``lgbnd serve`` (the planning service under uvicorn) and ``lgbnd demo`` (plan a hole through the SDK)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_serve(args) -> None:
    import uvicorn

    from lgbnd.model.machine import device_label
    from lgbnd_service import Settings
    from lgbnd_service.app import create_app
    from lgbnd_service.models import UnknownModel
    from lgbnd_service.server import EnvelopeH11Protocol

    overrides = {"torch_threads": args.threads}
    if args.random_init:
        overrides["allow_random_init"] = True
    if args.models_dir:
        overrides["models_dir"] = Path(args.models_dir)
    if args.model:
        overrides["default_model"] = args.model
    if args.no_batching:
        overrides["batching"] = False
    if args.max_batch_size is not None:
        overrides["max_batch_size"] = args.max_batch_size
    if args.max_wait_ms is not None:
        overrides["max_wait_ms"] = args.max_wait_ms
    if args.queue is not None:
        overrides["queue_backend"] = args.queue
    if args.redis is not None:
        overrides["redis_url"] = args.redis
    if args.redis_prefix is not None:
        overrides["redis_prefix"] = args.redis_prefix
    if args.session_log_dir is not None:
        from lgbnd_service.config import session_log_dir_from

        overrides["session_log_dir"] = session_log_dir_from(args.session_log_dir)
    if args.device is not None:
        overrides["device"] = args.device
    settings = Settings.from_env(embedded=True, **overrides)
    if settings.queue_backend == "inprocess":  # CUDA asked for and missing: one line naming where it was asked
        from lgbnd.model.machine import DEVICE_ENV, resolve_device

        resolve_device(settings.device, "--device" if args.device else DEVICE_ENV)
    elif args.device is not None:  # an explicit option is never ignored: the models run on the workers
        raise ValueError(f"--device {args.device}: with the Redis queue the models run on the `lgbnd worker` "
                         "processes: give --device to them")
    try:  # the app first: a models folder without checkpoints or an unknown model is refused before the banner
        app = create_app(settings)
    except UnknownModel as e:
        given = "--model" if args.model else "LGBND_DEFAULT_MODEL"
        raise ValueError(f"{given} {e.name}: no such model in {settings.models_dir} "
                         f"(available: {', '.join(e.known) or 'none'})") from None
    auth = f"on ({len(settings.api_keys)} key(s))" if settings.api_keys else "off (set LGBND_API_KEYS or LGBND_API_KEYS_FILE)"
    models = settings.models_dir if not app.state.service.registry.untrained else \
        f"{settings.models_dir} (no checkpoint: serving random, untrained weights as 'random-init')"
    print(f"lgbnd serve: http://{args.host}:{args.port}  docs /docs  models from {models}  auth {auth}")
    service = app.state.service
    queue = f"in-process batcher on {device_label(service.device_info)}" if service.in_process else (
        f"Redis {settings.redis_prefix}@{_safe(settings.redis_url)} (run `lgbnd worker`; /readyz lists their devices)")
    logs = settings.session_log_dir.resolve() if settings.session_log_dir else "off"
    print(f"lgbnd serve: queue {queue}  session logs {logs}")
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, http=EnvelopeH11Protocol)


def _safe(url: str) -> str:
    head, at, tail = url.rpartition("@")
    return ("redis://***@" + tail) if at else url


def cmd_demo(args) -> int:
    from lgbnd_service.demo import run_demo

    return run_demo(args)


def budget_seconds(text: str) -> float:
    """--budget of the demo: a finite number of seconds > 0 (a plan of 0 s evaluates nothing)."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return value


def demo_options(d: argparse.ArgumentParser) -> None:
    """The demo's options, for `lgbnd demo` and `python -m lgbnd_service.demo` alike: every one is checked when
    parsed, so a bad one is one line before the service starts or anything is planned."""
    from lgbnd.cli.options import picture_file

    d.add_argument("--out", type=picture_file, default="demo_plan.png", help="the figure to write (.png/.pdf/.svg)")
    d.add_argument("--budget", type=budget_seconds, default=15.0,
                   help="planning budget, s > 0 (a CPU evaluates a few rollouts per second)")
    d.add_argument("--batch-size", type=int, default=16, help="most trajectories per MPPI batch (sized to the time left)")
    d.add_argument("--executor", choices=("sapien", "none"), default="none",
                   help="sapien: plan on a bed of cubes and execute the plan in SAPIEN (about a minute more); "
                   "none: plan on a synthetic heightmap, execute nothing (default)")
    d.add_argument("--seed", type=int, default=2_000_000, help="SAPIEN bed seed")
    d.add_argument("--url", help="use a running service instead of starting one")


def register_serve(subparsers) -> None:
    from lgbnd.cli.options import device_option

    p = subparsers.add_parser("serve", help="run the planning service (HTTP API, see /docs)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--models-dir", help="folder of checkpoint folders (default: the repository's models/)")
    p.add_argument("--model", help="default model name (a folder in the models dir)")
    p.add_argument("--random-init", action="store_true",
                   help="serve a randomly initialised, untrained model when the models dir holds no checkpoint "
                        "(env LGBND_ALLOW_RANDOM_INIT; every response then carries the X-LGBND-Untrained header)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    device_option(p, default=None, help="where the in-process backend's models run: cpu, cuda or cuda:N (a GPU; "
                  "the service refuses to start where CUDA is not available), auto (the first GPU if there is one); "
                  "default env LGBND_DEVICE, else cpu. With --queue redis give it to the workers")
    p.add_argument("--no-batching", action="store_true", help="one model call per request")
    p.add_argument("--max-batch-size", type=int)
    p.add_argument("--max-wait-ms", type=float)
    p.add_argument("--queue", choices=["inprocess", "redis"], help="queue backend (env LGBND_QUEUE_BACKEND; default inprocess)")
    p.add_argument("--redis", metavar="URL", help="Redis URL for --queue redis (env LGBND_REDIS_URL)")
    p.add_argument("--redis-prefix", metavar="PREFIX", help="Redis key prefix, as the workers' --prefix (env LGBND_REDIS_PREFIX)")
    p.add_argument("--session-log-dir", metavar="DIR",
                   help="MCAP session logs (env LGBND_SESSION_LOG_DIR; default ./sessions; '' or 'off' disables)")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_serve)


def register_demo(subparsers) -> None:
    d = subparsers.add_parser("demo", help="start the service, plan a hole through the SDK, print the verdict, "
                              "write a PNG (--executor sapien: and execute the plan in SAPIEN)")
    demo_options(d)
    d.set_defaults(func=cmd_demo)
