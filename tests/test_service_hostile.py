"""Hostile input against a live server: no 5xx, every error is the JSON envelope naming its field,
and no request costs more than its declared size (limits are checked before anything is allocated).

Also: plan jobs are owned by the key that made them, session logs stay within their limits under
a loop of anonymous requests, and /docs needs no network.
"""

from __future__ import annotations

import base64
import json
import socket
import time
import tracemalloc
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from lgbnd_client.client import plan_request, predict_request
from lgbnd_service.server import running_server
from lgbnd_service.session_log import read_messages
from test_service import bed, drag, models_dir, settings  # noqa: F401 (models_dir: a fixture)

KEY_A, KEY_B = "key-a", "key-b"
A = {"X-API-Key": KEY_A}
B = {"X-API-Key": KEY_B}


def hostile_settings(models_dir, **kw):
    base = dict(api_keys=(KEY_A, KEY_B), max_body_bytes=8_000_000, max_heightmap_cells=1_000_000,
                max_output_values=2_000_000, max_plan_budget_s=2.0)
    base.update(kw)
    return settings(models_dir, **base)


@pytest.fixture(scope="module")
def url(models_dir):
    with running_server(hostile_settings(models_dir)) as u:
        yield u


def b64(a) -> str:
    return base64.b64encode(np.asarray(a, "<f4").tobytes()).decode()


def predict_dict() -> dict:
    return json.loads(predict_request(bed(), poses=drag()).model_dump_json(exclude_none=True))


def plan_dict(**kw) -> dict:
    hm = bed()
    return json.loads(plan_request(hm, hm, budget=0.5, batch_size=2, iterations=1, **kw).model_dump_json(exclude_none=True))


def outlier_cloud(far: float = 10_000.0) -> dict:
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([0, 0, 0], [0.2, 0.2, 0.05], (500, 3)), [[far, far, 0.0]]]).astype(np.float32)
    return {"cloud": {"positions": {"shape": list(pts.shape), "b64": b64(pts)}}}


def corner_heightmap() -> dict:
    """1000 x 1000 cells of 10 m, only two corners known: 10 km of extent, two cells of terrain."""
    data = np.full((1000, 1000), np.nan, np.float32)
    data[0, 0] = data[-1, -1] = 0.05
    return {"heightmap": {"data": {"shape": [1000, 1000], "b64": b64(data)}, "resolution": 10.0}}


def with_(d: dict, path: str, value) -> dict:
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    node[keys[-1]] = value
    return d


def assert_envelope(r: httpx.Response, status: int | None = None, field: str | None = None) -> dict:
    """A 4xx in the error envelope whose field is named (and starts with ``field``, if given)."""
    assert r.status_code < 500, r.text[:400]
    if status is not None:
        assert r.status_code == status, r.text[:400]
    assert r.headers["content-type"].startswith("application/json"), r.headers
    body = r.json()
    assert {"error", "message", "field"} <= set(body), body
    assert isinstance(body["field"], str) and body["field"], body
    if field is not None:
        assert body["field"].startswith(field), body
    return body


PREDICT = {  # name -> (mutation of a valid predict body, expected status, field)
    "density underflows the fill count": (lambda d: with_(d, "terrain.density", 5e-324), 422, "terrain.density"),
    "density gives inf spacing": (lambda d: with_(d, "terrain.density", 1e-300), 422, "terrain.density"),
    "density of 100 per m^3": (lambda d: with_(d, "terrain.density", 100.0), 422, "terrain.density"),
    "density far too high": (lambda d: with_(d, "terrain.density", 1e12), 422, "terrain.density"),
    "origin at 1e300": (lambda d: with_(d, "terrain.heightmap.origin", {"x": 1e300, "y": 1e300}), 422, "terrain.heightmap.origin"),
    "heights of 1e30": (lambda d: with_(d, "terrain.heightmap.data", {"shape": [2, 2], "b64": b64(np.full(4, 1e30))}), 422, "terrain.heightmap.data"),
    "cloud at 1e300": (lambda d: {**d, "terrain": {"cloud": {"positions": {"values": [[1e300, 0, 0]]}}}}, 422, "terrain.cloud.positions"),
    "resolution true": (lambda d: with_(d, "terrain.heightmap.resolution", True), 422, "terrain.heightmap.resolution"),
    "resolution as a string": (lambda d: with_(d, "terrain.heightmap.resolution", "0.025"), 422, "terrain.heightmap.resolution"),
    "resolution 5e-324": (lambda d: with_(d, "terrain.heightmap.resolution", 5e-324), 422, "terrain.heightmap.resolution"),
    "output grid of 5e-324 m": (lambda d: with_(d, "output", {"grid": {"resolution": 5e-324, "shape": [8, 8]}}), 422, "output.grid.resolution"),
    "pose at 1e300": (lambda d: with_(d, "poses.0.x", 1e300), 422, "poses.0.x"),
    "per_step as 1": (lambda d: with_(d, "output", {"per_step": 1}), 422, "output.per_step"),
    "seed as a float": (lambda d: with_(d, "terrain.seed", 1.5), 422, "terrain.seed"),
    "shape of floats": (lambda d: with_(d, "terrain.heightmap.data", {"shape": [10.0, 10.0], "b64": b64(np.zeros(100))}), 422, "terrain.heightmap.data.shape"),
    "trajectory param true": (lambda d: {**{k: v for k, v in d.items() if k != "poses"}, "trajectory": {"family": "pds", "params": {"x": True}}}, 422, "trajectory.params"),
}


@pytest.mark.parametrize("case", list(PREDICT))
def test_hostile_predict(url, case):
    mutate, status, field = PREDICT[case]
    body = assert_envelope(httpx.post(url + "/v1/predict", json=mutate(predict_dict()), headers=A, timeout=60), status, field)
    assert body["field"] in body["message"] or field.split(".")[-1] in body["message"], body


PLAN = {
    "target 100 m from the terrain": (lambda d: with_(d, "target.origin", {"x": 100.0, "y": 100.0}), 422, "target.origin"),
    "workspace of +-1e300": (lambda d: with_(d, "workspace", {"x_min": -1e300, "x_max": 1e300, "y_min": -1e300, "y_max": 1e300}), 422, "workspace"),
    "workspace away from the terrain": (lambda d: with_(d, "workspace", {"x_min": 50, "x_max": 51, "y_min": 50, "y_max": 51}), 422, "workspace"),
    "batch_size as a string": (lambda d: with_(d, "batch_size", "2"), 422, "batch_size"),
    "impossible 1 mm tool box": (lambda d: with_(d, "tool_box", {"x_min": 0.1, "x_max": 0.101, "y_min": 0.1, "y_max": 0.101}), 422, "tool_box"),
    "batch x target cells over the limit": (
        lambda d: with_(with_(d, "target", {"data": {"shape": [400, 400], "b64": b64(np.full((400, 400), 0.05))}, "resolution": 0.001}),
                        "batch_size", 16), 422, "batch_size"),
}


@pytest.mark.parametrize("case", list(PLAN))
def test_hostile_plan(url, case):
    mutate, status, field = PLAN[case]
    for path in ("/v1/plan", "/v1/plan/jobs"):
        r = httpx.post(url + path, json=mutate(plan_dict()), headers=A, timeout=60)
        if path == "/v1/plan/jobs" and r.status_code == 202:  # the planner itself refuses: the job fails naming the field
            job = r.json()["id"]
            for _ in range(200):
                view = httpx.get(f"{url}/v1/plan/jobs/{job}", headers=A).json()
                if view["state"] not in ("queued", "running"):
                    break
                time.sleep(0.05)
            assert view["state"] == "failed" and field in view["error"], view
            continue
        assert_envelope(r, status, field)


def _timed_peak(call):
    """Seconds and peak traced bytes (numpy allocations included) of ``call()``; the server runs in this process."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        r = call()
        return r, time.perf_counter() - t0, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


BOUNDED = {  # requests whose extent is huge but whose declared size is small: cheap, whatever the answer
    "outlier cloud + small output grid": ("/v1/predict", lambda: {**predict_dict(), "terrain": outlier_cloud(),
                                          "output": {"grid": {"resolution": 0.025, "shape": [8, 8]}}}),
    "outlier at 600 m": ("/v1/predict", lambda: {**predict_dict(), "terrain": outlier_cloud(600.0),
                         "output": {"grid": {"resolution": 0.025, "shape": [8, 8]}}}),
    "10 km heightmap with two known cells": ("/v1/predict", lambda: {**predict_dict(), "terrain": corner_heightmap(),
                                             "output": {"grid": {"resolution": 0.025, "shape": [8, 8]}}}),
    "plan over the outlier cloud": ("/v1/plan", lambda: {**plan_dict(), "terrain": outlier_cloud()}),
}


@pytest.mark.parametrize("case", list(BOUNDED))
def test_work_is_bounded_by_the_declared_size(url, case):
    path, body = BOUNDED[case]
    payload = json.dumps(body()).encode()
    r, seconds, peak = _timed_peak(lambda: httpx.post(url + path, content=payload, headers={**A, "content-type": "application/json"},
                                                      timeout=60))
    assert r.status_code < 500, r.text[:400]
    if r.status_code >= 400:
        assert_envelope(r)
    assert peak < 150e6, f"{case}: peak {peak / 1e6:.0f} MB traced"  # was 298 GiB / 1.7 GB before the sparse store
    assert seconds < 20, f"{case}: {seconds:.1f} s"


# -- malformed bodies, routing, HTTP framing -------------------------------------------------------
def test_malformed_bodies_name_the_body(url):
    post = lambda content: httpx.post(url + "/v1/predict", content=content, headers={**A, "content-type": "application/json"})  # noqa: E731
    assert_envelope(post(b"[" * 10_000 + b"]" * 10_000), field="body")  # 10,000 levels deep
    assert_envelope(post(b'{"terrain":"\xff\xfe\xfa"}'), field="body")  # invalid UTF-8
    assert_envelope(post(json.dumps(predict_dict()).encode()[:854]), 422, "body")  # truncated: not a byte offset
    assert_envelope(post(b""), 422, "body")


def test_routing_errors_are_envelopes(url):
    assert_envelope(httpx.get(url + "/v1/nothing-here", headers=A), 404, "path")
    assert_envelope(httpx.get(url + "/v1/predict", headers=A), 405, "path")
    assert_envelope(httpx.get(url + "/v1/plan/jobs/not-a-job-id", headers=A), 422, "path.job_id")
    assert_envelope(httpx.get(url + "/v1/plan/jobs/" + "0" * 32, headers=A), 404, "job_id")
    assert_envelope(httpx.get(url + "/v1/models"), 401, "authorization")


def _raw(url: str, request: bytes) -> tuple[int, dict, bytes]:
    u = urlsplit(url)
    with socket.create_connection((u.hostname, u.port), timeout=10) as s:
        s.sendall(request)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


@pytest.mark.parametrize("length", [b"abc", b"-5", b"1, 2"])
def test_bad_content_length_is_an_envelope(url, length):
    status, headers, body = _raw(url, b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nX-API-Key: key-a\r\n"
                                      b"Content-Type: application/json\r\nContent-Length: " + length + b"\r\n\r\n{}")
    assert status == 400 and headers["content-type"].startswith("application/json"), (status, headers, body)
    assert json.loads(body)["field"] == "header"


# -- schema ------------------------------------------------------------------------------------
def test_schema_states_exactly_one_of(url):
    schemas = httpx.get(url + "/openapi.json").json()["components"]["schemas"]
    for name, keys in (("TerrainMsg", [["heightmap"], ["cloud"]]), ("ArrayMsg", [["b64", "shape"], ["values"]]),
                       ("PredictRequest", [["trajectory"], ["poses"]])):
        assert [alt["required"] for alt in schemas[name]["oneOf"]] == keys, schemas[name]
    density = next(t for t in schemas["TerrainMsg"]["properties"]["density"]["anyOf"] if t.get("type") == "number")
    assert density["minimum"] >= 1e4 and density["maximum"] <= 1e7, density


# -- plan jobs are owned -------------------------------------------------------------------------
def test_key_b_cannot_see_or_cancel_key_a_job(url):
    r = httpx.post(url + "/v1/plan/jobs", json=plan_dict(), headers=A)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    assert_envelope(httpx.get(f"{url}/v1/plan/jobs/{job}", headers=B), 404, "job_id")
    assert_envelope(httpx.delete(f"{url}/v1/plan/jobs/{job}", headers=B), 404, "job_id")
    view = httpx.get(f"{url}/v1/plan/jobs/{job}", headers=A).json()
    assert view["id"] == job and view["state"] != "cancelled"
    r = httpx.get(f"{url}/v1/plan/jobs/{job}", headers={"Authorization": f"Bearer {KEY_A}"})  # same key, other header
    assert r.status_code == 200


# -- docs offline --------------------------------------------------------------------------------
def test_docs_need_no_network(url):
    html = httpx.get(url + "/docs").text
    assert "cdn" not in html and "https://" not in html, html
    for asset in ("/docs/assets/swagger-ui-bundle.js", "/docs/assets/swagger-ui.css"):
        assert asset in html
        r = httpx.get(url + asset)
        assert r.status_code == 200 and len(r.content) > 100_000, asset


def test_docs_behind_the_key(models_dir):
    with running_server(hostile_settings(models_dir, docs_require_key=True)) as u:
        for path in ("/docs", "/openapi.json"):
            assert_envelope(httpx.get(u + path), 401)
            assert httpx.get(u + path, headers=A).status_code == 200


# -- session logs stay within their limits ----------------------------------------------------------
def test_session_logs_stay_within_limits(models_dir, tmp_path):
    logs = tmp_path / "sessions"
    s = settings(models_dir, session_log_dir=logs, session_max_files=3, session_max_bytes=400_000,
                 session_max_file_bytes=30_000, session_max_open=2)
    body = predict_request(bed(), poses=drag()).model_dump_json(exclude_none=True)
    headers = {"content-type": "application/json"}
    with running_server(s) as u:
        ids = set()
        for _ in range(25):  # anonymous: one session per client, rolled over by size, pruned by count
            r = httpx.post(u + "/v1/predict", content=body, headers=headers)
            assert r.status_code == 200, r.text
            ids.add(r.headers["X-Session-Id"])
            files = list(logs.glob("*.mcap"))
            assert len(files) <= 3 and sum(f.stat().st_size for f in files) <= 400_000, files
        assert len(ids) == 1, ids
        for i in range(8):  # named sessions, round-robin past the open-file limit
            assert httpx.post(u + "/v1/predict", content=body, headers={**headers, "X-Session-Id": f"s{i % 4}"}).status_code == 200
            assert len(list(logs.glob("*.mcap"))) <= 3
        # reserved and ambiguous names
        r = httpx.post(u + "/v1/predict", content=body, headers={**headers, "X-Session-Id": "anon-0123"})  # another's id
        assert r.status_code == 200 and r.headers["X-Session-Id"] in ids, r.headers  # ... is replaced by its own
        assert_envelope(httpx.post(u + "/v1/predict", content=body, headers={**headers, "X-Session-Id": "s1~1"}), 422, "X-Session-Id")
    for f in logs.glob("*.mcap"):
        assert any(t.endswith("/response") for t, _, _ in read_messages(f)), f


def test_continuation_files_cannot_collide_with_a_session_name(models_dir, tmp_path):
    logs = tmp_path / "sessions"
    s = settings(models_dir, session_log_dir=logs, session_max_open=1)
    body = predict_request(bed(), poses=drag()).model_dump_json(exclude_none=True)
    with running_server(s) as u:
        for sid in ("good.session-1", "other", "good.session-1", "good.session-1.1"):  # 'other' finishes the first file
            r = httpx.post(u + "/v1/predict", content=body, headers={"content-type": "application/json", "X-Session-Id": sid})
            assert r.status_code == 200, r.text
    names = sorted(f.name for f in logs.glob("*.mcap"))
    assert names == ["good.session-1.1.mcap", "good.session-1.mcap", "good.session-1~1.mcap", "other.mcap"], names



def test_holding_without_a_tool_pose_names_tool_pose(url):
    """A dump plan needs to know what the scoop holds: scoop 'holding' without tool_pose is a 422 naming it."""
    for path in ("/v1/plan", "/v1/plan/jobs"):
        body = assert_envelope(httpx.post(url + path, json={**plan_dict(), "scoop": "holding"}, headers=A, timeout=60),
                               422, "tool_pose")
        assert "holding" in body["message"], body
