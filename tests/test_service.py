"""The planning service end to end: real app under uvicorn on 127.0.0.1, called through the SDK."""

from __future__ import annotations

import asyncio
import base64
import json

import httpx
import numpy as np
import pytest
import torch

from lgbnd.model.checkpoint import save_checkpoint
from lgbnd.model.dynamics import LGBND
from lgbnd.model.roi import RoIConfig, build_proposer
from lgbnd.model.rollout import rollout
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry, tool_particles
from lgbnd_client import AsyncClient, AuthError, BadRequest, Client, NotFound, ServiceUnavailable
from lgbnd_client.client import plan_request, predict_request
from lgbnd_service.config import Settings
from lgbnd_service.server import running_server
from lgbnd_types import Heightmap, ParticleCloud, TrajectoryParams, heightmap_to_particles

RES = 0.025

TINY_DENSITY = 3e5  # particles per m^3 recorded in the test checkpoint


def bed(n: int = 10, seed: int = 0) -> Heightmap:
    rng = np.random.default_rng(seed)
    x = np.linspace(0, 1, n)
    data = 0.05 + 0.005 * np.sin(5 * x)[None, :] * np.cos(3 * x)[:, None] + rng.uniform(0, 0.001, (n, n))
    return Heightmap(data.astype(np.float32), RES, (0.0, 0.0))


def drag(x=0.08, y=0.12, steps=3, z=0.035) -> np.ndarray:
    t = np.arange(steps + 1)[:, None]
    return np.array([x, y, z, 0.0, 0.3, 0.0]) + t * np.array([0.01, 0.0, -0.002, 0, 0, 0])


def settings(tmp_path, **kw) -> Settings:
    base = dict(
        models_dir=tmp_path,
        max_wait_ms=150.0,
        max_batch_size=8,
        max_particles=20_000,
        max_heightmap_cells=4096,
        max_steps=60,
        max_body_bytes=1_000_000,
        max_plan_budget_s=30.0,
        max_plan_batch=16,
        queue_size=64,
        request_timeout_s=60.0,
        max_output_values=100_000,
    )
    base.update(kw)
    return Settings(**base)


def tiny_models(d):
    """A models folder with one random-weight checkpoint, "tiny", that records a training density and
    the generator's motion box."""
    from lgbnd.sim.episode import generator_motions

    torch.manual_seed(0)
    save_checkpoint(LGBND(terrain_density=TINY_DENSITY, trained_motions=generator_motions(1)), d / "tiny")
    (d / "tiny" / "model_card.md").write_text("# tiny\nrandom weights for tests\n")
    return d


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return tiny_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def url(models_dir):
    with running_server(settings(models_dir)) as u:
        yield u


@pytest.fixture(scope="module")
def client(url):
    with Client(url) as c:
        yield c


def metric(url: str, name: str, **labels) -> float:
    total = 0.0
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(name) and not line.startswith("#"):
            key, _, val = line.rpartition(" ")
            if all(f'{k}="{v}"' in key for k, v in labels.items()) and (key == name or key.startswith(name + "{")):
                total += float(val)
    return total


def direct(models_dir, hm: Heightmap, path: np.ndarray) -> np.ndarray:
    """The library's own answer for the same terrain and path."""
    from lgbnd.model.checkpoint import load_checkpoint

    model = load_checkpoint(models_dir / "tiny")
    assert model.fill_density == TINY_DENSITY  # requests without a density are filled at the model's
    store = TerrainStore(heightmap_to_particles(hm, 0.05, model.fill_density, seed=0).positions, history=model.history)
    res = rollout(model, store, [path])
    return res.heightmap(store, 0, hm.resolution, hm.origin, hm.shape).data


def direct_cloud(models_dir, hm: Heightmap, path: np.ndarray) -> np.ndarray:
    """The library's particle positions (float64) after the same terrain and path."""
    from lgbnd.model.checkpoint import load_checkpoint

    model = load_checkpoint(models_dir / "tiny")
    store = TerrainStore(heightmap_to_particles(hm, 0.05, model.fill_density, seed=0).positions, history=model.history)
    res = rollout(model, store, [path])
    positions = np.array(store.positions, np.float64)
    positions[res.ids[0]] = res.positions[0]
    return positions


# -- round trips -------------------------------------------------------------------------
def test_health_ready_models(client):
    assert client.health() == {"status": "ok"}
    assert client.ready()["model"] == "tiny"
    (m,) = client.models()
    assert m["name"] == "tiny" and m["default"] and m["source"] == "checkpoint"
    assert "gnn" in m["config"] and m["card"].startswith("# tiny")
    assert m["fill_density"] == m["config"]["terrain"]["density"] == TINY_DENSITY


def test_predict_round_trip_matches_library(client, models_dir):
    hm, path = bed(), drag()
    pred = client.predict(hm, poses=path, cloud=True, per_step=True)
    assert pred.model == "tiny"
    assert pred.heightmap.shape == hm.shape and pred.heightmap.origin == hm.origin
    assert len(pred.roi_sizes) == 3 and (pred.roi_sizes > 0).all()
    assert len(pred.steps) == 3 and pred.steps[-1][0].shape == hm.shape
    np.testing.assert_allclose(pred.steps[-1][0].data, pred.heightmap.data, equal_nan=True)
    assert len(pred.cloud) == pred.num_particles
    np.testing.assert_allclose(pred.poses, path)
    assert pred.timing["model_ms"] > 0 and pred.timing["batch_size"] >= 1
    np.testing.assert_allclose(pred.heightmap.data, direct(models_dir, hm, path), atol=1e-5, equal_nan=True)


SURVEY_ORIGIN = (500_000.0, 4_000_000.0)  # x = +500 km, y = +4,000 km: a survey-grid scene


def test_survey_grid_scene_predicts_through_http_like_the_library(client, models_dir):
    """At survey-grid coordinates float32 steps by 3 cm in x and 25 cm in y: positions travel as float64
    (the SDK asks for it beyond 1 km from the frame's origin, or ``cloud_dtype="float64"``)."""
    near = bed()
    hm = Heightmap(near.data, RES, SURVEY_ORIGIN)
    path = drag() + np.array([*SURVEY_ORIGIN, 0.0, 0.0, 0.0, 0.0])
    want_hm, want_cloud = direct(models_dir, hm, path), direct_cloud(models_dir, hm, path)
    for pred in (client.predict(hm, poses=path, cloud=True), client.predict(hm, poses=path, cloud=True, cloud_dtype="float64")):
        assert pred.raw.cloud.positions.dtype == "float64"
        assert pred.heightmap.origin == SURVEY_ORIGIN
        assert np.nanmax(np.abs(pred.heightmap.data - want_hm)) < 1e-3
        assert np.array_equal(np.isnan(pred.heightmap.data), np.isnan(want_hm))
        assert pred.cloud.positions.dtype == np.float64 and pred.cloud.positions.shape == want_cloud.shape
        assert np.abs(pred.cloud.positions - want_cloud).max() < 1e-3
        assert np.abs(pred.poses - path).max() < 1e-3


def test_survey_grid_scene_plans_like_the_origin_shifted(client):
    """A plan in a map frame (+500 km, +4,000 km) is the plan at the origin, shifted: the planner works next to
    the target's grid and moves the plan back (entry points are bounded by the terrain, not by +-10 km)."""
    near = bed()
    target = Heightmap(near.data - 0.01, RES)
    kw = dict(budget=30.0, batch_size=3, iterations=1, seed=4, motions="all")
    client.plan(near, target, **kw)  # the worker measures its step cost: both plans below size their batch alike
    here = client.plan(near, target, **kw)
    far = client.plan(Heightmap(near.data, RES, SURVEY_ORIGIN), Heightmap(target.data, RES, SURVEY_ORIGIN), **kw)
    assert far.verdict == here.verdict and far.rollouts == here.rollouts == 3
    a = here.params if here.params is not None else here.candidate.params
    b = far.params if far.params is not None else far.candidate.params
    assert abs(b["x"] - SURVEY_ORIGIN[0] - a["x"]) < 1e-3 and abs(b["y"] - SURVEY_ORIGIN[1] - a["y"]) < 1e-3
    assert far.predicted.origin == SURVEY_ORIGIN and abs(far.score - here.score) < 1e-4


def test_precision_is_chosen_per_request_and_recorded(client, url, models_dir):
    """bf16 runs the model's bf16 arithmetic (the library's answer in bf16, not fp32's) and says so;
    fp32 stays the default; an unknown precision is a 422 naming the field."""
    from lgbnd.model.checkpoint import load_checkpoint

    hm, path = bed(), drag()
    exact = client.predict(hm, poses=path, cloud=True)
    low = client.predict(hm, poses=path, cloud=True, precision="bf16")
    assert exact.raw.precision == "fp32" and low.raw.precision == "bf16"
    model = load_checkpoint(models_dir / "tiny").with_precision("bf16")
    store = TerrainStore(heightmap_to_particles(hm, 0.05, model.fill_density, seed=0).positions, history=model.history)
    res = rollout(model, store, [path])
    want = np.array(store.positions, np.float64)
    want[res.ids[0]] = res.positions[0]
    assert np.abs(low.cloud.positions - want).max() < 1e-5
    assert np.abs(low.cloud.positions - exact.cloud.positions).max() > 1e-7  # not the fp32 answer
    body = predict_request(hm, poses=path).model_dump(mode="json") | {"precision": "fp16"}
    r = httpx.post(url + "/v1/predict", json=body)
    assert r.status_code == 422 and r.json()["field"] == "precision", r.text


def test_predict_trajectory_cloud_list_encoding(client):
    hm = bed()
    cloud = heightmap_to_particles(hm, 0.04, 5e5, seed=3)
    params = TrajectoryParams.from_dict(
        "pds", dict(x=0.1, y=0.12, yaw=0.2, depth=0.01, attack=0.3, drag_length=0.02, drag_dz=0.0, curl=0.0, lift=0.0)
    )
    pred = client.predict(cloud, params, encoding="list", grid=(0.05, (0.0, 0.0), (5, 5)), cloud=True)
    assert pred.heightmap.shape == (5, 5) and pred.heightmap.resolution == 0.05
    assert isinstance(pred.cloud, ParticleCloud) and len(pred.cloud) == len(cloud)
    assert len(pred.roi_sizes) == len(pred.poses) - 1


def test_concurrent_predicts_are_batched(url, models_dir):
    hm = bed()
    paths = [drag(y=0.06 + 0.03 * i) for i in range(4)]
    before = metric(url, "lgbnd_batch_size_sum")
    calls = metric(url, "lgbnd_batch_size_count")

    async def go():
        async with AsyncClient(url) as c:
            return await asyncio.gather(*(c.predict(hm, poses=p) for p in paths))

    preds = asyncio.run(go())
    sizes = [p.timing["batch_size"] for p in preds]
    assert max(sizes) > 1, sizes
    assert metric(url, "lgbnd_batch_size_sum") - before == 4
    assert metric(url, "lgbnd_batch_size_count") - calls < 4
    # merging does not change the answers
    np.testing.assert_allclose(preds[2].heightmap.data, direct(models_dir, hm, paths[2]), atol=1e-5, equal_nan=True)


def test_plan_searches_the_trained_motions_by_default_and_says_so(client, url):
    """motions="trained" (the default) keeps MPPI inside the motions of the training episodes, "all"
    searches every valid motion; both are echoed; an unknown choice is a 422 naming the field."""
    from lgbnd.sim.episode import generator_motions

    hm = bed()
    target = Heightmap(hm.data - 0.01, RES)
    ws = (0.08, 0.16, 0.08, 0.16)
    every = client.plan(hm, target, budget=30.0, batch_size=3, iterations=1, seed=2, workspace=ws, motions="all")
    assert every.raw.motions == "all"
    plan = client.plan(hm, target, budget=30.0, batch_size=3, iterations=1, seed=2, workspace=ws)
    assert plan.raw.motions == "trained" and plan.rollouts > 0
    assert (plan.first_improving_s is None) == (plan.verdict != "improves")  # when the search first found one
    assert plan.first_improving_s is None or 0 < plan.first_improving_s <= plan.time_s
    shown = plan.params if plan.improves else plan.candidate.params
    for name, (lo, hi) in generator_motions(1)["pds"].items():
        assert lo - 1e-9 <= shown[name] <= hi + 1e-9, name
    body = plan_request(hm, target, iterations=1).model_dump(mode="json") | {"motions": "wide"}
    r = httpx.post(url + "/v1/plan", json=body)
    assert r.status_code == 422 and r.json()["field"] == "motions", r.text


def test_plan_round_trip_and_job(client, url):
    hm = bed()
    target = Heightmap(hm.data - 0.01, RES)
    mask = np.zeros(hm.shape, bool)
    mask[3:7, 3:7] = True
    ws = (0.08, 0.16, 0.08, 0.16)
    plan = client.plan(hm, target, mask, budget=30.0, batch_size=2, iterations=1, seed=1, workspace=ws)
    assert plan.family == "pds" and plan.iterations == 1 and plan.batch_sizes == [2] and len(plan.score_history) == 1
    assert plan.raw.precision == "fp32"
    low = client.plan(hm, target, mask, budget=30.0, batch_size=2, iterations=1, seed=1, workspace=ws, precision="bf16")
    assert low.raw.precision == "bf16" and low.rollouts == plan.rollouts
    assert plan.predicted.shape == hm.shape and plan.score <= plan.current_score  # never worse than doing nothing
    if plan.improves:
        assert plan.params.family == "pds" and plan.poses.shape[1] == 6 and plan.score < plan.current_score
    else:  # doing nothing: no trajectory; the rejected candidate (if any) says what was tried
        assert plan.params is None and plan.poses.shape == (0, 6) and plan.score == plan.current_score
        assert plan.verdict == ("no_improvement" if plan.rollouts else "not_evaluated")
        assert (plan.candidate is not None) == (plan.rollouts > 0)
    job = client.start_plan(hm, target, mask, budget=30.0, batch_size=2, iterations=1, seed=1, workspace=ws)
    assert job.state in ("queued", "running")
    result = client.wait_plan(job.id, poll=0.1)
    if plan.stopped_by == result.stopped_by == "iterations":
        assert result.params == plan.params and result.verdict == plan.verdict  # same seed, same answer
    final = client.plan_job(job.id)
    assert final.state == "done" and final.progress.iterations == 1
    with pytest.raises(NotFound):
        client.plan_job("0" * 32)
    assert metric(url, "lgbnd_plan_jobs_total", state="done") >= 2
    # a tool box: every point of the scoop stays inside it; one the scoop cannot fit in is a 422
    box = (0.0, 0.25, 0.0, 0.25)
    boxed = client.plan(hm, target, mask, budget=30.0, batch_size=2, iterations=1, seed=1, workspace=ws, tool_box=box)
    shown = boxed.poses if boxed.improves else boxed.candidate.poses
    corners = tool_particles(ScoopGeometry().corner_points(), shown).reshape(-1, 3)
    assert corners[:, :2].min() >= 0.0 and corners[:, :2].max() <= 0.25
    with pytest.raises(BadRequest, match="tool box"):
        client.plan(hm, target, mask, budget=30.0, batch_size=2, iterations=1, workspace=ws, tool_box=(0.1, 0.12, 0.1, 0.12))


def test_disconnected_request_is_dropped_unrun(url):
    hm = bed()
    before = metric(url, "lgbnd_dropped_total", reason="cancelled")
    calls = metric(url, "lgbnd_batch_size_sum")

    async def go():
        async with AsyncClient(url) as c:
            back_and_forth = drag(steps=60)
            back_and_forth[:, 0] = 0.08 + 0.01 * np.abs((np.arange(61) % 10) - 5)  # stays on the bed: slow
            back_and_forth[:, 2] = 0.035
            slow = asyncio.create_task(c.predict(hm, poses=back_and_forth))
            await asyncio.sleep(0.3)  # the slow one is running now
            with pytest.raises(httpx.TimeoutException):  # gone while the slow one still runs (~0.3 s more here)
                await c.request("POST", "/v1/predict", _body(hm, drag(steps=2)), timeout=0.1)
            await slow
            await c.predict(hm, poses=drag(steps=1))  # the queue moves on

    asyncio.run(go())
    assert metric(url, "lgbnd_dropped_total", reason="cancelled") == before + 1
    assert metric(url, "lgbnd_batch_size_sum") - calls == 2  # the dropped request never reached the model


def _body(hm, path, **kw) -> bytes:
    return predict_request(hm, poses=path, **kw).model_dump_json(exclude_none=True).encode()


# -- bad input ---------------------------------------------------------------------------
def _predict_dict(**kw) -> dict:
    return json.loads(_body(bed(), drag(), **kw))


def _plan_dict() -> dict:
    hm = bed()
    return json.loads(plan_request(hm, hm, budget=1.0, batch_size=2).model_dump_json(exclude_none=True))


def _b64(a) -> str:
    return base64.b64encode(np.asarray(a, "<f4").tobytes()).decode()


def _cloud(points) -> dict:
    p = np.asarray(points, np.float32)
    return {"cloud": {"positions": {"shape": list(p.shape), "b64": _b64(p)}}}


def _set(d: dict, path: str, value) -> dict:
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    node[keys[-1]] = value
    return d


BAD_PREDICT = {
    "wrong shape (1-D heightmap)": (lambda d: _set(d, "terrain.heightmap.data", {"shape": [4], "b64": _b64(np.zeros(4))}), 422, "terrain.heightmap.data"),
    "b64 size mismatch": (lambda d: _set(d, "terrain.heightmap.data", {"shape": [10, 10], "b64": _b64(np.zeros(5))}), 422, "terrain.heightmap.data.b64"),
    "not base64": (lambda d: _set(d, "terrain.heightmap.data", {"shape": [2, 2], "b64": "@@@@"}), 422, "terrain.heightmap.data.b64"),
    "inf in heightmap": (lambda d: _set(d, "terrain.heightmap.data", {"shape": [2, 2], "b64": _b64([1, np.inf, 0, 0])}), 422, "terrain.heightmap.data"),
    "all-NaN heightmap": (lambda d: _set(d, "terrain.heightmap.data", {"values": [[None, None], [None, None]]}), 422, "terrain.heightmap.data"),
    "ragged list": (lambda d: _set(d, "terrain.heightmap.data", {"values": [[1.0, 2.0], [1.0]]}), 422, "terrain.heightmap.data.values"),
    "heightmap over the cell limit": (lambda d: _set(d, "terrain.heightmap.data", {"shape": [100, 100], "b64": _b64(np.zeros((100, 100)))}), 422, "terrain.heightmap.data"),
    "too many particles from density": (lambda d: _set(d, "terrain.density", 9e6), 422, "terrain.density"),
    "NaN in cloud": (lambda d: {**d, "terrain": _cloud([[0, 0, 0], [np.nan, 0, 0]])}, 422, "terrain.cloud.positions"),
    "empty cloud": (lambda d: {**d, "terrain": _cloud(np.zeros((0, 3)))}, 422, "terrain.cloud.positions"),
    "cloud of wrong width": (lambda d: {**d, "terrain": _cloud(np.zeros((5, 2)))}, 422, "terrain.cloud.positions"),
    "cloud over the particle limit": (lambda d: {**d, "terrain": _cloud(np.zeros((20_001, 3)))}, 422, "terrain.cloud.positions"),
    "both heightmap and cloud": (lambda d: _set(d, "terrain.cloud", _cloud([[0, 0, 0]])["cloud"]), 422, "terrain"),
    "negative resolution": (lambda d: _set(d, "terrain.heightmap.resolution", -1), 422, "terrain.heightmap.resolution"),
    "unknown model": (lambda d: _set(d, "model", "nope"), 404, "model"),
    "model path traversal": (lambda d: _set(d, "model", "../tiny"), 422, "model"),
    "trajectory param out of range": (lambda d: {**{k: v for k, v in d.items() if k != "poses"}, "trajectory": {"family": "pds", "params": dict(x=0.1, y=0.1, yaw=0, depth=0.5, attack=0.3, drag_length=0.1, drag_dz=0, curl=0, lift=0)}}, 422, "trajectory.params"),
    "trajectory param missing": (lambda d: {**{k: v for k, v in d.items() if k != "poses"}, "trajectory": {"family": "pds", "params": {"x": 0.1}}}, 422, "trajectory.params"),
    "unknown family": (lambda d: {**{k: v for k, v in d.items() if k != "poses"}, "trajectory": {"family": "push", "params": {}}}, 422, "trajectory.family"),
    "both trajectory and poses": (lambda d: {**d, "trajectory": {"family": "dump", "params": {}}}, 422, "body"),
    "one pose only": (lambda d: _set(d, "poses", d["poses"][:1]), 422, "poses"),
    "too many steps": (lambda d: _set(d, "poses", d["poses"][:1] * 62), 422, "poses"),
    "per-step output too large": (lambda d: _set(_set(d, "output", {"per_step": True, "cloud": True}), "poses", d["poses"][:1] * 31), 422, "output.per_step"),
    "unknown field": (lambda d: {**d, "bogus": 1}, 422, "bogus"),
}


@pytest.mark.parametrize("case", list(BAD_PREDICT))
def test_bad_predict_input(url, case):
    mutate, status, field = BAD_PREDICT[case]
    r = httpx.post(url + "/v1/predict", json=mutate(_predict_dict()))
    assert r.status_code == status, r.text
    body = r.json()
    assert body["field"] is not None and body["field"].startswith(field), body
    assert field.split(".")[-1] in body["message"] or body["field"] in body["message"]


def test_nan_pose_and_malformed_json(url):
    d = _predict_dict()
    text = json.dumps(d).replace('"x": 0.08', '"x": NaN', 1)
    r = httpx.post(url + "/v1/predict", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"].startswith("poses.0.x"), r.text
    r = httpx.post(url + "/v1/predict", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_body_size_cap(url):
    r = httpx.post(url + "/v1/predict", content=b"x" * 1_000_001, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["message"]

    def chunks():
        for _ in range(11):
            yield b" " * 100_000

    r = httpx.post(url + "/v1/predict", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


BAD_PLAN = {
    "budget zero": (lambda d: _set(d, "budget_s", 0), "budget_s"),
    "budget over the limit": (lambda d: _set(d, "budget_s", 31), "budget_s"),
    "batch size zero": (lambda d: _set(d, "batch_size", 0), "batch_size"),
    "batch size over the limit": (lambda d: _set(d, "batch_size", 17), "batch_size"),
    "mask of wrong shape": (lambda d: _set(d, "mask", {"values": [[1, 0], [0, 1]]}), "mask"),
    "mask selects nothing": (lambda d: _set(d, "mask", {"shape": [10, 10], "b64": _b64(np.zeros((10, 10)))}), "mask"),
    "unknown scoop state": (lambda d: _set(d, "scoop", "full"), "scoop"),
    "target frame differs": (lambda d: _set(d, "target.frame_id", "map"), "target.frame_id"),
    "bad workspace": (lambda d: _set(d, "workspace", {"x_min": 1, "x_max": 0, "y_min": 0, "y_max": 1}), "workspace"),
    "bad tool box": (lambda d: _set(d, "tool_box", {"x_min": 0, "x_max": 1, "y_min": 1, "y_max": 0}), "tool_box"),
}


def test_plans_sharded_over_processes_answer_as_one_process(models_dir):
    """LGBND_PLAN_SHARDS=2: every MPPI batch is split over a worker process, started with the server."""
    hm = bed()
    target = Heightmap(hm.data - 0.01, RES)
    kw = dict(budget=30.0, batch_size=4, iterations=2, seed=5, workspace=(0.08, 0.16, 0.08, 0.16))
    plans = []
    for shards in (1, 2):  # fresh servers: both plans start with the same probe batch
        with running_server(settings(models_dir, plan_shards=shards)) as u, Client(u) as c:
            plans.append(c.plan(hm, target, **kw))
    one, two = plans
    assert (two.verdict, two.rollouts, two.batch_sizes, two.params) == (one.verdict, one.rollouts, one.batch_sizes,
                                                                       one.params)
    assert abs(two.score - one.score) < 1e-6 and two.stopped_by == one.stopped_by == "iterations"


@pytest.mark.parametrize("case", list(BAD_PLAN))
def test_bad_plan_input(url, case):
    mutate, field = BAD_PLAN[case]
    for path in ("/v1/plan", "/v1/plan/jobs"):
        r = httpx.post(url + path, json=mutate(_plan_dict()))
        assert r.status_code == 422, r.text
        assert r.json()["field"].startswith(field), r.json()


def test_sdk_raises_typed_errors(client):
    with pytest.raises(NotFound) as e:
        client.predict(bed(), poses=drag(), model="missing")
    assert e.value.field == "model"
    with pytest.raises(BadRequest) as e:
        client.predict(bed(), poses=drag(), grid=(0.001, (0.0, 0.0), (100, 100)))
    assert e.value.status == 422 and e.value.field.startswith("output.grid")


# -- auth and back-pressure -----------------------------------------------------------------
def test_auth_and_queue_full(models_dir, tmp_path):
    s = settings(models_dir, api_keys=("s3cret", "other"), queue_size=1, max_batch_size=1, max_wait_ms=0.0)
    with running_server(s) as u:
        assert httpx.get(u + "/healthz").status_code == 200  # probes stay open
        with Client(u) as anon:
            with pytest.raises(AuthError):
                anon.models()
        with Client(u, api_key="wrong") as bad:
            with pytest.raises(AuthError):
                bad.predict(bed(), poses=drag())
        r = httpx.get(u + "/v1/models", headers={"Authorization": "Bearer other"})
        assert r.status_code == 200
        with Client(u, api_key="s3cret") as ok:
            assert ok.models()[0]["name"] == "tiny"

        async def flood():
            async with AsyncClient(u, api_key="s3cret", retries=0) as c:
                return await asyncio.gather(*(c.predict(bed(), poses=drag(steps=4)) for _ in range(6)),
                                            return_exceptions=True)

        results = asyncio.run(flood())
        full = [r for r in results if isinstance(r, ServiceUnavailable)]
        assert full and all(r.retry_after == 1 for r in full), results
        assert all(not isinstance(r, Exception) or isinstance(r, ServiceUnavailable) for r in results)

        async def patient():  # with retries and backoff the same flood gets through
            async with AsyncClient(u, api_key="s3cret", retries=8, backoff=0.05) as c:
                return await asyncio.gather(*(c.predict(bed(), poses=drag(steps=2)) for _ in range(4)))

        assert len(asyncio.run(patient())) == 4


def test_tool_far_from_terrain_moves_nothing(client):
    hm = bed()
    pred = client.predict(hm, poses=drag(x=5.0))
    assert (pred.roi_sizes == 0).all()


def test_no_keys_means_auth_off(client):
    assert client.models()  # the module server has no keys configured


# -- torch-free model metadata ------------------------------------------------------------------
@pytest.mark.parametrize("roi", [RoIConfig(kind="geo", diameter=0.09), RoIConfig(kind="full"), RoIConfig(kind="learned", crop=0.3)],
                         ids=lambda r: r.kind)
def test_config_json_metadata_equals_the_loaded_model(roi, tmp_path):
    """What the API reads from config.json (no torch) is what the worker's loaded model says, for every proposer."""
    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd_service.models import ModelMeta, proposer_reach, read_model_config

    assert proposer_reach(roi.to_dict()) == build_proposer(roi).reach
    save_checkpoint(LGBND(roi=roi, terrain_density=TINY_DENSITY), tmp_path / "m")
    model = load_checkpoint(tmp_path / "m")
    from_config, loaded = ModelMeta.from_config("m", read_model_config(tmp_path / "m")), ModelMeta.of_model("m", model)
    assert from_config.reach == loaded.reach == model.proposer.reach
    assert (from_config.history, from_config.fill_density) == (loaded.history, loaded.fill_density)


# -- a models folder without checkpoints (issue 35 item 5) -----------------------------------------
def test_a_models_dir_without_checkpoints_is_refused_unless_random_init_is_asked_for(tmp_path, models_dir):
    from fastapi.testclient import TestClient

    from lgbnd_service.app import create_app

    for folder, says in ((tmp_path / "nonexistent", "no such folder"), (tmp_path, "holds no checkpoint")):
        with pytest.raises(FileNotFoundError) as refused:  # lgbnd serve: one line, exit 2
            create_app(settings(folder))
        line = str(refused.value)
        assert str(folder) in line and says in line and "allow_random_init" in line and "\n" not in line, line
    untrained = TestClient(create_app(settings(tmp_path / "nonexistent", allow_random_init=True)))  # no lifespan: cheap
    for path in ("/healthz", "/v1/families", "/v1/nosuch"):  # every response, errors included, says so
        assert "untrained" in untrained.get(path).headers.get("X-LGBND-Untrained", ""), path
    assert [m["source"] for m in untrained.get("/v1/models").json()["models"]] == ["random-init"]
    trained = TestClient(create_app(settings(models_dir)))
    assert "X-LGBND-Untrained" not in trained.get("/healthz").headers


# -- the device the models run on (issue 34) ------------------------------------------------------------------
def test_readyz_says_the_device(client):
    from lgbnd.model.machine import cpu_name

    ready = client.ready()
    assert (ready["device"], ready["device_name"]) == ("cpu", cpu_name()), ready  # Settings' default: cpu


def test_cuda_where_there_is_none_refuses_the_start_in_one_line(models_dir, monkeypatch):
    """LGBND_DEVICE=cuda on a machine without CUDA: the service does not start (no quiet CPU); a malformed
    value is refused when the settings are read; both in one line naming LGBND_DEVICE."""
    from lgbnd.model.machine import DeviceUnavailable
    from lgbnd_service.app import create_app

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv("LGBND_MODELS_DIR", str(models_dir))
    for value in ("cuda", "cuda:1"):
        monkeypatch.setenv("LGBND_DEVICE", value)
        with pytest.raises(DeviceUnavailable) as refused:
            create_app(Settings.from_env())
        line = str(refused.value)
        assert line.startswith(f"LGBND_DEVICE={value}: CUDA is not available here") and "\n" not in line, line
    monkeypatch.setenv("LGBND_DEVICE", "auto")  # auto without CUDA is the CPU
    assert create_app(Settings.from_env()).state.service.device_info["device"] == "cpu"
    monkeypatch.setenv("LGBND_DEVICE", "gpu")
    with pytest.raises(ValueError) as refused:
        Settings.from_env()
    assert str(refused.value) == "LGBND_DEVICE: expected auto, cpu, cuda or cuda:N, got 'gpu'"


def test_plan_shards_beyond_the_cores_refuse_the_start(models_dir, monkeypatch):
    """LGBND_PLAN_SHARDS above the cores this process may use is refused in one line naming it (as lgbnd plan
    --shards is), not a service whose plan processes take turns on the cores."""
    import lgbnd.model.machine as machine
    from lgbnd_service.app import create_app

    monkeypatch.setattr(machine, "usable_cores", lambda: 2)
    with pytest.raises(ValueError, match=r"^LGBND_PLAN_SHARDS=3: give 1 to 2, the CPU cores this process may use"):
        create_app(settings(models_dir, plan_shards=3))
    assert create_app(settings(models_dir, plan_shards=2)).state.service.in_process  # no lifespan: nothing starts

def test_a_gpu_service_plans_in_one_process(models_dir, monkeypatch):
    """plan_shards splits plans over CPU processes: with a GPU device the start is refused in one line."""
    from lgbnd_service.app import create_app

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda index=None: "Test GPU")
    with pytest.raises(ValueError, match=r"^LGBND_PLAN_SHARDS=2 splits plans over CPU processes: give 1 with "
                                         r"LGBND_DEVICE=cuda$"):
        create_app(settings(models_dir, device="cuda", plan_shards=2))
    service = create_app(settings(models_dir, device="cuda")).state.service  # no lifespan: nothing loads
    assert service.device_info == {"device": "cuda:0", "device_name": "Test GPU"}
    assert service.registry.device == torch.device("cuda", 0)


@pytest.mark.parametrize("resolution", [0.01, 0.0125, 0.025])
def test_a_terrain_planned_against_itself_scores_zero_through_the_api(client, resolution):
    """Like with like through /v1/plan: a heightmap terrain scores exactly as given (not through its particles'
    rendering, a particle radius lower), so an identical target is 0 and a raised one its offset."""
    from lgbnd.sim.beds import bumpy_bed

    hm = bumpy_bed(3, side=0.16, resolution=resolution)
    for target, want in ((hm, 0.0), (Heightmap(hm.data + 0.004, hm.resolution, hm.origin), 0.004)):
        plan = client.plan(hm, target, budget=30.0, batch_size=2, iterations=1, seed=0)
        assert plan.current_score == pytest.approx(want, abs=1e-7), plan.current_score


def test_a_plan_without_a_budget_gets_the_servers_default(models_dir):
    """The SDK and API send no budget by default: the server's LGBND_PLAN_BUDGET_S applies (1 s on a CPU
    often evaluated nothing); a default above the limit refuses the start, naming both settings."""
    from pydantic import ValidationError

    hm = bed()
    with running_server(settings(models_dir, plan_budget_s=2.0)) as u, Client(u) as c:
        plan = c.plan(hm, Heightmap(hm.data - 0.01, RES), batch_size=2, seed=1)
        assert plan.stopped_by == "budget" and 1.5 < plan.time_s < 3.0
        assert plan.screened > 0  # the screen is on by default, as in the library; screen=1 turns it off
        assert c.plan(hm, Heightmap(hm.data - 0.01, RES), batch_size=2, seed=1, screen=1).screened == 0
    from lgbnd.plan.mppi import SCREEN
    from lgbnd_client.wire import PlanRequest

    assert PlanRequest.model_fields["screen"].default == SCREEN
    with pytest.raises(ValidationError, match="plan_budget_s 40 s is more than max_plan_budget_s 30 s"):
        settings(models_dir, plan_budget_s=40.0)
