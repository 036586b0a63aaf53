"""Service settings: defaults, overridable from ``LGBND_*`` environment variables or code.

``Settings`` is a pydantic-settings ``BaseSettings``: every field ``name`` reads ``LGBND_<NAME>``
(case-insensitive), keyword arguments win over the environment. ``api_keys`` also takes the
file ``LGBND_API_KEYS_FILE`` (one key per line, ``#`` comments).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from lgbnd.model.machine import DEFAULT_DEVICE, DEVICE_ENV, parse_device
from lgbnd.model.models_dir import default_models_dir

QUEUE_BACKENDS = ("inprocess", "redis")
DEFAULT_SESSION_LOG_DIR = Path("sessions")  # relative to the working directory (`lgbnd serve` / `lgbnd demo`)
SESSION_LOG_OFF = ("", "off", "none", "0", "false", "no")


def session_log_dir_from(raw: str | None) -> Path | None:
    """A session log folder from ``LGBND_SESSION_LOG_DIR`` / ``--session-log-dir`` ("" or "off": None)."""
    if raw is None or raw.strip().lower() in SESSION_LOG_OFF:
        return None
    return Path(raw)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LGBND_", extra="forbid", validate_assignment=True)

    models_dir: Path = Field(default_factory=default_models_dir)
    default_model: str | None = None  # None: the one models_dir/DEFAULT names, else its first checkpoint folder
    # True: a models_dir without checkpoints serves an untrained model ("random-init", and every response's
    # X-LGBND-Untrained header says so); False: the service refuses to start, naming the folder
    allow_random_init: bool = False
    torch_threads: int = 1
    # where the in-process backend's models run: auto | cpu | cuda | cuda:N, checked here (without torch) and
    # resolved when the service starts; CUDA asked for where it is not available refuses the start
    # (lgbnd_service.service.Service). With queue_backend "redis" the workers' --device / LGBND_DEVICE count.
    device: str = DEFAULT_DEVICE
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
    # a plan request without budget_s gets this (None: 10 s, or max_plan_budget_s if lower): on one CPU core a
    # scoop rollout takes about 0.5 s, so 1 s often evaluated nothing; 10 s judges about 20 scoops
    plan_budget_s: float | None = Field(None, gt=0, allow_inf_nan=False)
    max_plan_batch: int = 1024
    plan_queue_size: int = 8
    plan_jobs_kept: int = 256
    plan_shards: int = Field(1, ge=1)  # processes each plan's MPPI batches are split over (in-process backend)
    # auth: keys from LGBND_API_KEYS (comma separated) and/or the file LGBND_API_KEYS_FILE (one per line)
    api_keys: Annotated[tuple[str, ...], NoDecode] = ()
    api_keys_file: Path | None = None
    # queue backend: "inprocess" (the API runs the models) | "redis" (lgbnd worker processes do)
    queue_backend: Literal["inprocess", "redis"] = "inprocess"
    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_prefix: str = "lgbnd"
    # MCAP session logs (one file per X-Session-Id); None: off. `lgbnd serve` / `lgbnd demo` default to
    # DEFAULT_SESSION_LOG_DIR; LGBND_SESSION_LOG_DIR="" (or "off") turns them off there too
    session_log_dir: Path | None = None
    session_idle_close_s: float = 300.0  # finish a session's file after this long without a request
    # retention of the session log folder (0 = no limit): finished files beyond these are deleted, oldest first
    session_max_open: int = 64  # files open at once; the least recently written is finished first
    session_max_files: int = 1000
    session_max_bytes: int = 1 << 30  # 1 GiB for the whole folder
    session_max_age_s: float = 7 * 86400.0
    session_max_file_bytes: int = 64 << 20  # a session's file past this size continues in a new part
    # docs: /docs (Swagger UI, served from the installed swagger-ui-bundle, no CDN) and /openapi.json;
    # True: they need the API key too when auth is on
    docs_require_key: bool = False

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if isinstance(v, str):
            v = v.split(",")
        return tuple(k.strip() for k in v if k and k.strip())

    @field_validator("device", mode="before")
    @classmethod
    def _device(cls, v):
        return parse_device(v, DEVICE_ENV)

    @field_validator("session_log_dir", mode="before")
    @classmethod
    def _log_dir(cls, v):
        return session_log_dir_from(v) if isinstance(v, str) else v

    @field_validator("default_model", mode="before")
    @classmethod
    def _no_empty_name(cls, v):
        return v or None

    @model_validator(mode="after")
    def _default_budget_within_the_limit(self) -> "Settings":
        if self.plan_budget_s is not None and self.plan_budget_s > self.max_plan_budget_s:
            raise ValueError(f"plan_budget_s {self.plan_budget_s:g} s is more than max_plan_budget_s "
                             f"{self.max_plan_budget_s:g} s: every plan without a budget would be refused")
        return self

    @model_validator(mode="after")
    def _keys_from_file(self) -> "Settings":
        if self.api_keys_file is not None:
            lines = self.api_keys_file.read_text().splitlines()
            extra = tuple(k for k in (line.strip() for line in lines if not line.startswith("#")) if k)
            self.__dict__["api_keys"] = tuple(dict.fromkeys(self.api_keys + extra))  # no re-validation loop
            self.__dict__["api_keys_file"] = None  # read once: copies do not read it again
        return self

    @property
    def default_plan_budget_s(self) -> float:
        """The budget of a plan request that names none."""
        return self.plan_budget_s if self.plan_budget_s is not None else min(10.0, self.max_plan_budget_s)

    @classmethod
    def from_env(cls, embedded: bool = False, **overrides) -> "Settings":
        """Settings from ``LGBND_*`` variables, then ``overrides``. ``embedded`` (``lgbnd serve`` /
        ``lgbnd demo``): session logs default to ``DEFAULT_SESSION_LOG_DIR`` instead of off."""
        import os

        if embedded and "session_log_dir" not in overrides and "LGBND_SESSION_LOG_DIR" not in os.environ:
            overrides["session_log_dir"] = DEFAULT_SESSION_LOG_DIR
        try:
            return cls(**overrides)
        except ValidationError as e:  # pydantic's report spans lines: a start-up error is one, naming the variable
            raise SettingsError(one_line(e, overrides)) from None


class SettingsError(ValueError):
    """A setting that cannot be used, as one line naming its ``LGBND_*`` variable (``Settings.from_env``)."""


def one_line(error: ValidationError, overrides: dict) -> str:
    """The first problem of a ``ValidationError`` as one line: the variable (or the keyword, for a value given
    in code or on the command line), the message, the value."""
    first = error.errors()[0]
    field = str(first["loc"][0]) if first.get("loc") else ""
    where = field if field in overrides else f"LGBND_{field.upper()}" if field else "settings"
    message = str(first.get("msg", error)).removeprefix("Value error, ")
    if message.startswith((f"{where}: ", f"LGBND_{field.upper()}: ")):  # the validator named it already (device)
        return message
    shown = "" if "input" not in first or isinstance(first["input"], dict) else f" (got {first['input']!r})"
    return f"{where}: {message}{shown}"
