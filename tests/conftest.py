import numpy as np
import pytest
import torch

from lgbnd.model.dynamics import LGBND
from lgbnd.model.fused import cpu_kernels
from lgbnd.model.gnn import GNNConfig
from lgbnd.model.roi import RoIConfig
from lgbnd.model.terrain import TerrainStore
from lgbnd_types import Heightmap

torch.set_num_threads(1)
cpu_kernels()  # built (or loaded from the disk cache) before any test times a subprocess


def bumpy_heightmap(n: int = 16, res: float = 0.025, seed: int = 0) -> Heightmap:
    rng = np.random.default_rng(seed)
    x = np.linspace(0, 1, n)
    data = 0.05 + 0.01 * np.sin(6 * x)[None, :] * np.cos(4 * x)[:, None] + rng.uniform(0, 0.002, (n, n))
    return Heightmap(data.astype(np.float32), res, (0.0, 0.0))


@pytest.fixture
def store() -> TerrainStore:
    return TerrainStore.from_heightmap(bumpy_heightmap(), depth=0.04, density=5e5, seed=1)


def random_model(kind: str = "learned", node_features: str = "normals", seed: int = 0, carry_prior: bool = False,
                 **roi) -> LGBND:
    torch.manual_seed(seed)
    model = LGBND(GNNConfig(node_features=node_features, carry_prior=carry_prior), RoIConfig(kind=kind, **roi)).eval()
    # a random (untrained) model: perturb the RoI head so the learned RoI is not just its prior
    if kind == "learned":
        with torch.no_grad():
            torch.nn.init.normal_(model.proposer.unet.head.weight, std=0.01)
    return model


def scoop_path(x: float = 0.2, y: float = 0.2, yaw: float = 0.3, steps: int = 6, z: float = 0.05) -> np.ndarray:
    """A short straight drag through the bed, pitched slightly."""
    t = np.arange(steps + 1)[:, None]
    start = np.array([x, y, z - 0.02, yaw, 0.3, 0.0])
    step = np.array([0.01 * np.cos(yaw), 0.01 * np.sin(yaw), -0.002, 0.0, 0.0, 0.0])
    return start + t * step


# -- real services for the queue tests ----------------------------------------------------
def require(msg: str):
    """A missing service fails under CI (CI=true) and skips elsewhere."""
    import os

    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg)
    pytest.skip(msg)


def start_private_redis(port: int, password: str | None = None):
    """A throw-away ``redis-server`` on ``port`` (nothing kept on disk; ``password``: its one), once it answers."""
    import shutil
    import subprocess
    import time

    import redis

    exe = shutil.which("redis-server")
    if exe is None:
        require("redis-server is not installed")
    auth = ["--requirepass", password] if password else []
    proc = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", *auth],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 10
    while time.monotonic() < end:
        try:
            redis.Redis(port=port, password=password, socket_connect_timeout=0.2).ping()
            return proc
        except Exception:  # noqa: BLE001
            time.sleep(0.05)
    proc.kill()
    raise AssertionError("redis-server did not start")


def stop_process(proc) -> None:
    """SIGTERM, then SIGKILL if it has not exited within 10 s."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def redis_key_prefix(url: str, stem: str):
    """Yield a key prefix of its own on the shared Redis at ``url``; its keys are deleted afterwards.

    Use from a fixture: ``yield from redis_key_prefix(URL, "lgbnd-test")``.
    """
    import uuid

    try:
        import redis
    except ImportError:
        require("the redis package is not installed")
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1).ping()
    except Exception as e:  # noqa: BLE001
        require(f"Redis is not reachable at {url}: {e}")
    prefix = f"{stem}-{uuid.uuid4().hex[:10]}"
    yield prefix
    r = redis.Redis.from_url(url)
    keys = list(r.scan_iter(match=prefix + ":*", count=1000))
    if keys:
        r.delete(*keys)
