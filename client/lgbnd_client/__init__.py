"""Client SDK for the L-GBND planning service: ``Client`` (sync) and ``AsyncClient``.

Depends only on httpx, pydantic and numpy (plus the shared ``lgbnd_types``)::

    from lgbnd_client import Client, load_heightmap
    from lgbnd_types import TrajectoryParams
    bed, target = load_heightmap("bed.npz"), load_heightmap("hole.npz")  # files `lgbnd terrain` wrote
    with Client("http://127.0.0.1:8000", api_key=None) as c:
        pred = c.predict(bed, TrajectoryParams.from_dict("pds", {...}))
        plan = c.plan(bed, target)  # the server's default budget (10 s unless LGBND_PLAN_BUDGET_S)
        if plan.improves:  # execute it, observe the terrain, then
            outcome = c.report_outcome(plan, observed)  # .prediction_error, .observed_gain, .made_worse

``AsyncClient`` has the same methods, awaited. ``load_heightmap`` / ``save_heightmap`` read and write the
terrain files of ``lgbnd terrain`` (``lgbnd_types.files``, numpy only).
"""

from lgbnd_client.client import (
    AsyncClient,
    AuthError,
    BadRequest,
    Client,
    Conflict,
    LGBNDError,
    NotFound,
    Outcome,
    PayloadTooLarge,
    Plan,
    Prediction,
    ServerError,
    ServiceUnavailable,
    Timeout,
    plan_request,
    predict_request,
)
from lgbnd_types.files import load_heightmap, save_heightmap

__all__ = [
    "AsyncClient",
    "AuthError",
    "BadRequest",
    "Client",
    "Conflict",
    "LGBNDError",
    "NotFound",
    "Outcome",
    "PayloadTooLarge",
    "Plan",
    "Prediction",
    "ServerError",
    "ServiceUnavailable",
    "Timeout",
    "load_heightmap",
    "plan_request",
    "predict_request",
    "save_heightmap",
]
