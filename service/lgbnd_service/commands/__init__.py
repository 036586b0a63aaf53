"""The service's subcommands of ``lgbnd`` (``serve``, ``demo``, ``worker``, ``replay``, ``log``).

They join the core's command line through the ``lgbnd.commands`` entry-point group (pyproject.toml),
each entry point marked ``[service]``. Importing a command module checks, without importing them,
that the service extra's modules are installed: where one is missing the import fails with
``ModuleNotFoundError`` naming it, and ``lgbnd`` lists the command as not available here and says
what to install. Nothing heavy (FastAPI, torch) is imported until a command runs.
"""

from __future__ import annotations

import importlib.util

# the modules of the `service` extra (pyproject.toml) the commands need
SERVICE_MODULES = ("fastapi", "uvicorn", "pydantic_settings", "httpx", "prometheus_client", "redis", "mcap",
                   "mcap_protobuf", "foxglove_schemas_protobuf", "swagger_ui_bundle")


def require_service_extra() -> None:
    """Raise ``ModuleNotFoundError`` for the first module of the service extra that is not installed."""
    for name in SERVICE_MODULES:
        if importlib.util.find_spec(name) is None:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


require_service_extra()
