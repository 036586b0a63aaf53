"""Client SDK for the L-GBND planning service: ``Client`` (sync) and ``AsyncClient``.

Depends only on httpx, pydantic and numpy (plus the shared ``lgbnd_types``)::

    from lgbnd_client import Client
    with Client("http://127.0.0.1:8000", api_key=None) as c:
        pred = c.predict(heightmap, TrajectoryParams.from_dict("pds", {...}))
        plan = c.plan(heightmap, target, mask, budget=1.0)
"""

from lgbnd_client.client import (
    AsyncClient,
    AuthError,
    BadRequest,
    Client,
    LGBNDError,
    NotFound,
    PayloadTooLarge,
    Plan,
    Prediction,
    ServerError,
    ServiceUnavailable,
    Timeout,
    plan_request,
    predict_request,
)

__all__ = [
    "AsyncClient",
    "AuthError",
    "BadRequest",
    "Client",
    "LGBNDError",
    "NotFound",
    "PayloadTooLarge",
    "Plan",
    "Prediction",
    "ServerError",
    "ServiceUnavailable",
    "Timeout",
    "plan_request",
    "predict_request",
]
