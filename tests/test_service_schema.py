"""Schemathesis against the served OpenAPI schema: generated requests never get a 5xx.

A bounded number of examples per operation (``LGBND_SCHEMA_EXAMPLES``, default 30) against a
server with small limits, so that generated-but-valid requests stay cheap.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance  # noqa: E402

from lgbnd_service.app import create_app  # noqa: E402
from lgbnd_service.config import Settings  # noqa: E402
from lgbnd_service.server import running_server  # noqa: E402

EXAMPLES = int(os.environ.get("LGBND_SCHEMA_EXAMPLES", "30"))


def _settings(models_dir) -> Settings:
    return Settings(
        models_dir=models_dir,
        allow_random_init=True,  # no checkpoint: the schema and the fuzzing need none (asked for, as a user must)
        max_wait_ms=1.0,
        max_particles=3000,
        max_heightmap_cells=2000,
        max_steps=6,
        max_body_bytes=256_000,
        max_plan_budget_s=0.3,
        max_plan_batch=4,
        plan_queue_size=1000,
        queue_size=1000,
        request_timeout_s=30.0,
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with running_server(_settings(tmp_path_factory.mktemp("no_models"))) as url:  # random-init model
        yield url


# The schema is the one the server serves (same app factory); the calls go to the live server.
# (Loading it lazily from a fixture with schemathesis.pytest.from_fixture breaks on pytest 9.)
schema = schemathesis.openapi.from_dict(create_app(_settings(Path(tempfile.gettempdir()) / "lgbnd-none")).openapi())


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_no_server_errors(case, served):
    case.call_and_validate(base_url=served, checks=[not_a_server_error, response_schema_conformance], timeout=60)


def test_served_schema_is_the_tested_one(served):
    import httpx

    assert httpx.get(served + "/openapi.json").json()["paths"].keys() == schema.raw_schema["paths"].keys()


def test_models_default_file_names_the_default_checkpoint(tmp_path):
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd_service.models import ModelRegistry

    for name in ("a-model", "b-model"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text("{}")
    assert default_checkpoint(tmp_path) == tmp_path / "a-model"  # no DEFAULT: the first by name
    assert ModelRegistry(tmp_path).default == "a-model"
    (tmp_path / "DEFAULT").write_text("b-model\n")
    assert default_checkpoint(tmp_path) == tmp_path / "b-model"
    assert ModelRegistry(tmp_path).default == "b-model"
    assert ModelRegistry(tmp_path, default="a-model").default == "a-model"  # an explicit choice wins
    (tmp_path / "DEFAULT").write_text("c-model")
    with pytest.raises(FileNotFoundError, match="c-model"):
        default_checkpoint(tmp_path)
