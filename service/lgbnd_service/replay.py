"""Replay a session log: re-run every logged predict and plan request and compare with the logged response.

The log holds the decoded request body, so replay needs only the library (wire types, engine
conversion, the model), not a running service. With the same checkpoint on the CPU the
re-run outputs are identical to a request that ran alone (batched requests can differ in the
last float bits, since a batch translates each terrain to its own strip). A plan is re-run from
its logged seed and ``schedule`` (what each MPPI iteration drew, rolled out and finished) on as
many processes as it ran on, so its time budget no longer decides what is evaluated: the verdict,
the trajectory and the score must come out the same.
"""

from __future__ import annotations

import base64
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lgbnd_service.session_log import ENDPOINTS, exchange_topic, read_messages


@dataclass
class ReplayItem:
    request_id: str
    status: str  # "compared" | "error" | "no-response" | "logged-error" | "not-replayable" (a plan logged without a schedule)
    model: str | None = None  # the model replay ran: --checkpoint's folder, else the logged model
    logged_model: str | None = None  # the model the logged response names
    endpoint: str = "predict"  # "predict" | "plan"
    verdict_same: bool | None = None  # plans: the same verdict, ...
    trajectory_same: bool | None = None  # ... the same family and parameters (or both do nothing), ...
    score_max_abs: float | None = None  # ... and the same predicted score (m)
    heightmap_max_abs: float | None = None  # metres, NaN cells must match
    cloud_max_abs: float | None = None
    steps_max_abs: float | None = None
    roi_sizes_equal: bool | None = None
    poses_max_abs: float | None = None
    # compared items: every output the same; None where nothing was compared (a logged error is not re-run)
    identical: bool | None = False
    error: str | None = None


@dataclass
class ReplayReport:
    path: str
    items: list[ReplayItem] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)  # endpoint -> logged requests not replayed (plan jobs)

    @property
    def identical(self) -> bool:
        return all(i.identical for i in self.items if i.status == "compared")

    @property
    def strict_ok(self) -> bool:
        """What ``lgbnd replay --strict`` requires: every request replayed and identical, but for those the service
        answered with an error (the log holds no output to compare; they are not re-run)."""
        return self.identical and all(i.status in ("compared", "logged-error") for i in self.items)

    def to_dict(self) -> dict:
        return {"path": self.path, "identical": self.identical, "strict_ok": self.strict_ok,
                "items": [asdict(i) for i in self.items],
                "skipped": self.skipped}


def _array(msg: dict | None) -> np.ndarray | None:
    if not isinstance(msg, dict):
        return None
    if msg.get("b64") is not None:
        dt = {"float32": "<f4", "float64": "<f8", "uint8": "u1"}[msg.get("dtype", "float32")]
        return np.frombuffer(base64.b64decode(msg["b64"]), dt).reshape(msg["shape"]).astype(np.float64)
    return np.array([[np.nan if v is None else v for v in row] if isinstance(row, list) else (np.nan if row is None else row)
                     for row in msg["values"]], np.float64)


def _diff(a: np.ndarray | None, b: np.ndarray | None) -> float | None:
    if a is None and b is None:
        return None
    if a is None or b is None or a.shape != b.shape:
        return float("inf")
    na, nb = np.isnan(a), np.isnan(b)
    if (na != nb).any():
        return float("inf")
    return float(np.abs(a[~na] - b[~nb]).max()) if (~na).any() else 0.0


def _terrain_arrays(body: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    hm = body.get("heightmap")
    cl = body.get("cloud")
    return (_array(hm["data"]) if hm else None), (_array(cl["positions"]) if cl else None)


def compare(logged: dict, fresh: dict, item: ReplayItem) -> ReplayItem:
    h0, c0 = _terrain_arrays(logged)
    h1, c1 = _terrain_arrays(fresh)
    item.heightmap_max_abs = _diff(h0, h1)
    item.cloud_max_abs = _diff(c0, c1)
    s0, s1 = logged.get("steps") or [], fresh.get("steps") or []
    if s0 or s1:
        if len(s0) != len(s1):
            item.steps_max_abs = float("inf")
        else:
            ds = [d for a, b in zip(s0, s1) for d in (_diff(*_pair(a, b, 0)), _diff(*_pair(a, b, 1))) if d is not None]
            item.steps_max_abs = max(ds) if ds else 0.0
    item.roi_sizes_equal = logged.get("roi_sizes") == fresh.get("roi_sizes")
    p0 = np.array([[p[k] for k in ("x", "y", "z", "yaw", "pitch", "roll")] for p in logged.get("poses", [])])
    p1 = np.array([[p[k] for k in ("x", "y", "z", "yaw", "pitch", "roll")] for p in fresh.get("poses", [])])
    item.poses_max_abs = _diff(p0, p1) if len(p0) or len(p1) else None
    diffs = [d for d in (item.heightmap_max_abs, item.cloud_max_abs, item.steps_max_abs, item.poses_max_abs) if d is not None]
    item.identical = bool(item.roi_sizes_equal) and all(d == 0.0 for d in diffs)
    return item


def compare_plans(logged: dict, fresh: dict, item: ReplayItem) -> ReplayItem:
    item.verdict_same = logged.get("verdict") == fresh.get("verdict")
    item.trajectory_same = logged.get("trajectory") == fresh.get("trajectory")
    s0, s1 = logged.get("score"), fresh.get("score")
    item.score_max_abs = 0.0 if s0 == s1 else (abs(s0 - s1) if s0 is not None and s1 is not None else float("inf"))
    p0 = np.array([[p[k] for k in ("x", "y", "z", "yaw", "pitch", "roll")] for p in logged.get("poses", [])])
    p1 = np.array([[p[k] for k in ("x", "y", "z", "yaw", "pitch", "roll")] for p in fresh.get("poses", [])])
    item.poses_max_abs = _diff(p0, p1) if len(p0) or len(p1) else None
    item.identical = bool(item.verdict_same and item.trajectory_same and item.score_max_abs == 0.0
                          and item.poses_max_abs in (None, 0.0))
    return item


def _replay_plan(body: dict, logged: dict, models, settings, item: ReplayItem) -> None:
    from lgbnd.model.terrain import TerrainStore
    from lgbnd.plan import planner_dynamics
    from lgbnd_client.wire import PlanRequest
    from lgbnd_service.plans import prepare_plan
    from lgbnd_service.runner import plan_message, plan_of_spec

    if not logged.get("schedule") or logged.get("seed") is None:
        item.status, item.error = "not-replayable", "logged without a schedule (by a service before plans recorded one)"
        return
    req = PlanRequest.model_validate(body)
    name = logged.get("model") or req.model
    item.logged_model, item.model = name, models.label(name)
    precision = logged.get("precision", "fp32")
    model = models.get(name).with_precision(precision)
    spec = prepare_plan(req, name, model, settings)
    store = TerrainStore(spec.positions, history=model.history, frame_id=spec.frame_id)
    dynamics = planner_dynamics(model, int(logged.get("shards", 1)))
    try:
        res = plan_of_spec(dynamics, model, spec, store, None, replay=logged["schedule"], seed=int(logged["seed"]))
    finally:
        dynamics.close()
    fresh = plan_message(name, res, spec.encoding, precision, spec.motions).model_dump(mode="json")
    compare_plans(logged, fresh, item)


def _pair(a: dict, b: dict, k: int):
    return _terrain_arrays(a)[k], _terrain_arrays(b)[k]


class _Models:
    """The model to replay against: one checkpoint for every request, or the service's registry."""

    def __init__(self, checkpoint: str | Path | None, settings, model=None, device="cpu"):
        self.model = model
        self.registry = None
        self.checkpoint_name = None if checkpoint is None else Path(checkpoint).name
        if model is None and checkpoint is not None:
            from lgbnd.model.checkpoint import load_checkpoint

            self.model = load_checkpoint(checkpoint, device).eval()
        elif model is None:
            from lgbnd_service.models import ModelRegistry

            self.registry = ModelRegistry(settings.models_dir, allow_random_init=settings.allow_random_init,
                                          device=device)

    def get(self, name: str | None):
        return self.model if self.model is not None else self.registry.get(name)

    def label(self, name: str | None) -> str | None:
        """The name of the model ``get(name)`` runs: the checkpoint's folder when one was given."""
        return self.checkpoint_name or name


def replay(path: str | Path, checkpoint: str | Path | None = None, model=None, settings=None,
           endpoints: tuple[str, ...] = ("predict", "plan"), device: str | None = None) -> ReplayReport:
    """Re-run every ``/lgbnd/<endpoint>/request`` of ``endpoints`` in ``path`` and compare with its response.

    Requests of the other endpoints (plan jobs) are counted in ``report.skipped``. The models load on
    ``device`` (``--device``; None: the settings' ``LGBND_DEVICE``); a ``model`` given stays where it is."""
    import time

    import torch

    from lgbnd_client.wire import PredictRequest
    from lgbnd_service.config import Settings
    from lgbnd_service.engine import predict_response, prepare_predict, run_predict_batch

    settings = settings or Settings.from_env()  # LGBND_MODELS_DIR etc., as the service that wrote the log
    torch.set_num_threads(settings.torch_threads)
    from lgbnd.model.machine import DEVICE_ENV, resolve_device

    where = None  # a model given stays where it is
    if model is None:  # CUDA asked for and missing: one line naming where it was asked, before any model loads
        where = resolve_device(device, "--device") if device is not None else resolve_device(settings.device, DEVICE_ENV)
    models = _Models(checkpoint, settings, model, where)
    req_topics = {exchange_topic(e, "request"): e for e in endpoints}
    resp_topics = {exchange_topic(e, "response"): e for e in endpoints}
    requests: dict[str, dict] = {}
    responses: dict[str, dict] = {}
    order: list[tuple[str, str]] = []  # (endpoint, request id) in logged order
    others = {exchange_topic(e, "request"): e for e in ENDPOINTS if e not in endpoints}
    skipped: dict[str, int] = {}
    for topic, _, msg in read_messages(path, topics=[*req_topics, *resp_topics, *others]):
        if topic in others:
            skipped[others[topic]] = skipped.get(others[topic], 0) + 1
        elif topic in req_topics:
            requests[msg["request_id"]] = msg
            order.append((req_topics[topic], msg["request_id"]))
        else:
            responses[msg["request_id"]] = msg
    report = ReplayReport(str(path), skipped=skipped)
    for endpoint, rid in order:
        logged = responses.get(rid)
        item = ReplayItem(rid, "compared", endpoint=endpoint)
        if logged is None:
            item.status = "no-response"
        elif int(logged.get("status", 200)) >= 400:
            item.status, item.identical = "logged-error", None
            item.error = f"logged HTTP {logged.get('status')}, not re-run"
            item.logged_model = requests[rid].get("model") or (requests[rid].get("body") or {}).get("model")
            item.model = models.label(item.logged_model)
        elif endpoint == "plan":
            try:
                _replay_plan(requests[rid]["body"], logged["body"], models, settings, item)
            except Exception as e:  # noqa: BLE001 - reported per request
                item.status, item.error = "error", f"{type(e).__name__}: {e}"
        else:
            try:
                req = PredictRequest.model_validate(requests[rid]["body"])
                name = logged["body"].get("model") or req.model
                item.logged_model, item.model = name, models.label(name)
                m = models.get(name)
                job = prepare_predict(req, name, m, settings)
                out = run_predict_batch(m, [job])[0]
                if isinstance(out, BaseException):
                    raise out
                fresh = predict_response(job, out, time.perf_counter()).model_dump(mode="json")
                compare(logged["body"], fresh, item)
            except Exception as e:  # noqa: BLE001 - reported per request
                item.status, item.error = "error", f"{type(e).__name__}: {e}"
        report.items.append(item)
    return report
