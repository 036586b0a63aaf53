"""Liveness probe of a worker pod: exit 0 if a worker on this host has a live heartbeat in Redis.

    python -m lgbnd_service.worker_probe    # uses LGBND_REDIS_URL / LGBND_REDIS_PREFIX
"""

from __future__ import annotations

import os
import socket
import sys


def alive(url: str, prefix: str, host: str | None = None) -> bool:
    import redis

    from lgbnd_service.redis_queue import Keys

    keys = Keys(prefix)
    host = host or socket.gethostname()
    r = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=2)
    mine = [m.decode() for m in r.smembers(keys.workers) if m.decode().startswith(host + "-")]
    return any(r.exists(keys.worker(w)) for w in mine)


def main() -> int:
    url = os.environ.get("LGBND_REDIS_URL", "redis://127.0.0.1:6379/0")
    prefix = os.environ.get("LGBND_REDIS_PREFIX", "lgbnd")
    try:
        ok = alive(url, prefix)
    except Exception as e:  # noqa: BLE001 - Redis down is not this pod's fault: stay alive
        print(f"probe: Redis unreachable ({type(e).__name__}); not restarting the worker", file=sys.stderr)
        return 0
    if not ok:
        print("probe: no live heartbeat from a worker on this host", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
