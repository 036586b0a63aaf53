"""Service settings: defaults, overridable from ``LGBND_*`` environment variables or code."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path


def _repo_models() -> Path:
    return Path(__file__).resolve().parents[2] / "models"


@dataclass
class Settings:
    models_dir: Path = field(default_factory=_repo_models)
    default_model: str | None = None  # None: the first checkpoint folder in models_dir, else random init
    allow_random_init: bool = True  # serve a random-init model when models_dir holds no checkpoint
    torch_threads: int = 1
    # batching
    max_batch_size: int = 32
    max_wait_ms: float = 5.0
    max_batch_particles: int = 400_000  # particles in reach of the tool, summed over a batch
    queue_size: int = 256  # pending predict requests; beyond this: 503 + Retry-After
    retry_after_s: int = 1
    batching: bool = True  # False: every request is its own model call (max_batch_size = 1)
    # limits on one request
    max_body_bytes: int = 64 * 1024 * 1024
    max_heightmap_cells: int = 1_000_000
    max_particles: int = 2_000_000
    max_steps: int = 2000
    max_output_values: int = 50_000_000  # numbers in one response (per-step outputs multiply)
    request_timeout_s: float = 120.0
    # planning
    max_plan_budget_s: float = 60.0
    max_plan_batch: int = 1024
    plan_queue_size: int = 8
    plan_jobs_kept: int = 256
    # auth: keys from LGBND_API_KEYS (comma separated) and/or the file LGBND_API_KEYS_FILE (one per line)
    api_keys: tuple[str, ...] = ()

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, **overrides) -> "Settings":
        env = dict(os.environ if env is None else env)
        kwargs: dict = {}
        for f in fields(cls):
            key = "LGBND_" + f.name.upper()
            if key not in env or f.name == "api_keys":
                continue
            raw = env[key]
            kind = type(getattr(cls(), f.name))
            if f.name == "models_dir":
                kwargs[f.name] = Path(raw)
            elif f.name == "default_model":
                kwargs[f.name] = raw or None
            elif kind is bool:
                kwargs[f.name] = raw.strip().lower() in ("1", "true", "yes", "on")
            else:
                kwargs[f.name] = kind(raw)
        kwargs["api_keys"] = load_api_keys(env)
        kwargs.update(overrides)
        return cls(**kwargs)


def load_api_keys(env: dict[str, str]) -> tuple[str, ...]:
    keys = [k.strip() for k in env.get("LGBND_API_KEYS", "").split(",")]
    path = env.get("LGBND_API_KEYS_FILE")
    if path:
        keys += [line.strip() for line in Path(path).read_text().splitlines() if not line.startswith("#")]
    return tuple(k for k in keys if k)
