"""The service wired to its scale-out parts, with real processes and a real Redis (no mocks).

* MCAP session logs written by the API (in-process backend), read back with the official
  ``mcap`` reader, and replayed by ``lgbnd replay``;
* ``queue_backend="redis"`` with two ``lgbnd worker`` processes (own key prefix per test):
  ``/readyz`` before / after the workers announce themselves, predict through the SDK;
* Redis going away and coming back (a private ``redis-server`` on a free port);
* ``lgbnd serve --queue redis`` (a subprocess behind a torch-import tripwire) with two workers: plans
  run on a worker, report progress, survive a SIGKILL of that worker; answers equal the in-process backend's.

Without Redis (or ``redis-server``) the Redis tests skip, except under CI=true where they fail.
"""

from __future__ import annotations

import ast
import asyncio
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from conftest import redis_key_prefix, require, start_private_redis, stop_process

from lgbnd_client import AsyncClient, BadRequest, Client, ServiceUnavailable
from lgbnd_client.wire import PlanResult, PredictResponse
from lgbnd_service.server import free_port, running_server
from lgbnd_types import Heightmap, TrajectoryParams
from test_service import RES, bed, direct, drag, models_dir, settings  # noqa: F401 (models_dir: a fixture)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REDIS_URL = os.environ.get("LGBND_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
CI = os.environ.get("CI", "").lower() == "true"
PDS = dict(x=0.1, y=0.12, yaw=0.2, depth=0.01, attack=0.3, drag_length=0.02, drag_dz=0.0, curl=0.0, lift=0.0)


@pytest.fixture
def prefix():
    """A key prefix of its own on the shared Redis; its keys are deleted afterwards."""
    yield from redis_key_prefix(REDIS_URL, "lgbnd-scaleout")


def start_worker(url: str, prefix: str, models_dir, worker_id: str) -> subprocess.Popen:
    """``lgbnd worker`` (its module entry point) holding every checkpoint of ``models_dir``."""
    cmd = [sys.executable, "-m", "lgbnd_service.commands.worker", "--redis", url, "--prefix", prefix, "--models-dir", str(models_dir),
           "--worker-id", worker_id, "--heartbeat-s", "0.2", "--batch-window-ms", "20", "--max-batch-size", "2"]
    env = dict(os.environ, PYTHONUNBUFFERED="1", LGBND_TORCH_THREADS="1")
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stop_worker(proc: subprocess.Popen) -> dict:
    """SIGTERM, wait, and return the stats the worker prints on the way out."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    m = re.search(r"stopped \((\{.*\})\)", err or "")
    return ast.literal_eval(m.group(1)) if m else {"stderr": err}


def wait_for(cond, timeout: float, what: str, procs=()):
    end = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"worker exited with {p.returncode}: {p.stderr.read()}")
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def readyz(url: str) -> httpx.Response:
    return httpx.get(url + "/readyz", timeout=10)


def ready_with(url: str, workers: int):
    r = readyz(url)
    return r.status_code == 200 and r.json().get("workers", {}).get("tiny") == workers and r.json()


# -- session logs through the API ------------------------------------------------------------------
def test_session_log_through_the_api_and_replay(models_dir, tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    logs = tmp_path / "sessions"
    hm, path = bed(), drag()
    target = Heightmap(hm.data - 0.01, RES)
    mask = np.zeros(hm.shape, bool)
    mask[3:7, 3:7] = True
    plan_kw = dict(budget=30.0, batch_size=2, iterations=1, seed=1, workspace=(0.08, 0.16, 0.08, 0.16))
    with running_server(settings(models_dir, session_log_dir=logs)) as url:
        with Client(url, session_id="site-7") as c:
            p1 = c.predict(hm, poses=path)
            p2 = c.predict(hm, TrajectoryParams.from_dict("pds", PDS), cloud=True, per_step=True)
            with pytest.raises(BadRequest) as bad:
                c.predict(hm, poses=drag(steps=61))  # over max_steps: a 422, logged with its status
            assert bad.value.status == 422 and bad.value.field == "poses"
            plan = c.plan(hm, target, mask, **plan_kw)
            job = c.start_plan(hm, target, mask, **plan_kw)
            job_plan = c.wait_plan(job.id, poll=0.1)
        # the header comes back; without one the server names the client's anonymous session (one per
        # key and address, so anonymous requests share a file) and says which
        body = json.loads(p1.raw.model_dump_json())
        generated = None
        for _ in range(2):
            r = httpx.post(url + "/v1/predict", json={"terrain": body_terrain(hm), "poses": body["poses"]}, timeout=60)
            assert r.status_code == 200
            assert generated in (None, r.headers["X-Session-Id"])
            generated = r.headers["X-Session-Id"]
        assert re.fullmatch(r"anon-[0-9a-f]{16}", generated), generated
        for evil in ("../escape", "a/b", "..", ".hidden", "x" * 200, "sp ace"):
            r = httpx.post(url + "/v1/predict", json={"terrain": body_terrain(hm), "poses": body["poses"]},
                           headers={"X-Session-Id": evil}, timeout=60)
            assert r.status_code == 422 and r.json()["field"] == "X-Session-Id", (evil, r.text)
            assert "X-Session-Id" not in r.headers
    # the server finished every file on shutdown; nothing was written outside the folder
    assert sorted(os.listdir(logs)) == sorted(["site-7.mcap", f"{generated}.mcap"])
    assert not any(p.suffix == ".mcap" for p in tmp_path.iterdir())
    log = logs / "site-7.mcap"

    counts: dict[str, int] = {}
    msgs: dict[str, list] = {}
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # finished: summary + index
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        protobuf = DecoderFactory()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                decoded = protobuf.decoder_for(channel.message_encoding, schema)(message.data)
            msgs.setdefault(channel.topic, []).append(decoded)
    assert counts == {
        "/lgbnd/predict/request": 3, "/lgbnd/predict/response": 3,
        "/lgbnd/plan/request": 1, "/lgbnd/plan/response": 1,
        "/lgbnd/plan_job/request": 1, "/lgbnd/plan_job/response": 1,
        "/terrain/before/grid": 5, "/terrain/before/points": 5,  # every request's terrain
        "/terrain/target/grid": 2, "/terrain/target/points": 2,  # the plan targets
        "/terrain/after/grid": 2, "/terrain/after/points": 3,  # the 200 predicts (+ p2's cloud)
        "/tool/path": 6,  # poses of p1 and the bad request; of p1's, p2's and the plans' answers
        # both ends of every path; a plan that does nothing (whatever the checkpoint predicts) has no poses
        "/tf": 8 + 2 * sum(len(p.poses) > 1 for p in (plan, job_plan)),
    }, counts
    assert schemas["/lgbnd/predict/request"] == "lgbnd.Request" and schemas["/terrain/after/grid"] == "foxglove.Grid"
    assert schemas["/tool/path"] == "foxglove.PosesInFrame" and schemas["/tf"] == "foxglove.FrameTransform"
    reqs, resps = msgs["/lgbnd/predict/request"], msgs["/lgbnd/predict/response"]
    assert {m["session_id"] for m in reqs} == {"site-7"}
    assert [m["request_id"] for m in reqs] == [m["request_id"] for m in resps]
    assert [m["status"] for m in resps] == [200, 200, 422]
    assert resps[2]["body"]["field"] == "poses" and len(reqs[2]["body"]["poses"]) == 62
    # the logged answers are exactly what the client received
    assert PredictResponse.model_validate(resps[0]["body"]) == p1.raw
    assert PredictResponse.model_validate(resps[1]["body"]) == p2.raw
    assert PlanResult.model_validate(msgs["/lgbnd/plan/response"][0]["body"]) == plan.raw
    assert msgs["/lgbnd/plan_job/response"][0]["request_id"] == job.id
    grid = msgs["/terrain/after/grid"][0]
    after = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
    np.testing.assert_array_equal(after, p1.heightmap.data.astype("<f4"))

    # `lgbnd replay` re-runs the logged predicts and the budgeted plan (from its seed and schedule) and
    # reproduces the logged answers exactly
    assert plan.raw.schedule and plan.raw.seed == 1
    out = subprocess.run(
        [sys.executable, "-m", "lgbnd.cli", "replay", str(log), "--checkpoint", str(models_dir / "tiny"), "--json", "--strict"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(out.stdout)
    assert [(i["endpoint"], i["status"]) for i in report["items"]] == [
        ("predict", "compared"), ("predict", "compared"), ("predict", "logged-error"), ("plan", "compared")]
    assert report["identical"] and all(i["identical"] for i in report["items"] if i["status"] == "compared")
    assert report["items"][3]["verdict_same"] and report["items"][3]["trajectory_same"] and report["skipped"] == {"plan_job": 1}


def body_terrain(hm: Heightmap) -> dict:
    from lgbnd_client.client import terrain_msg

    return json.loads(terrain_msg(hm).model_dump_json(exclude_none=True))


# -- Redis backend + two `lgbnd worker` processes ------------------------------------------------
def test_redis_backend_two_workers_through_the_sdk(models_dir, prefix, tmp_path):
    hm = bed()
    paths = [drag(y=0.06 + 0.02 * i) for i in range(6)]
    s = settings(models_dir, queue_backend="redis", redis_url=REDIS_URL, redis_prefix=prefix)
    with running_server(s) as url:
        # no worker yet: not ready, and predicts are refused with 503 + Retry-After
        r = wait_for(lambda: (lambda r: r.status_code == 503 and "no live worker" in r.json()["message"] and r)(readyz(url)),
                     10, "/readyz to say there is no worker")
        assert r.json()["queue_backend"] == "redis" and r.json()["workers"] == {} and int(r.headers["Retry-After"]) >= 1
        with Client(url, retries=0) as c, pytest.raises(ServiceUnavailable) as e:
            c.predict(hm, poses=paths[0])
        assert e.value.error == "unavailable" and e.value.retry_after >= 1 and "no live worker" in e.value.message

        workers = [start_worker(REDIS_URL, prefix, models_dir, f"{prefix}-w{i}") for i in range(2)]
        stats = []
        try:
            info = wait_for(lambda: ready_with(url, 2), 180, "two workers to announce themselves", workers)
            assert info["status"] == "ready" and info["model"] == "tiny"

            async def go():
                async with AsyncClient(url) as c:
                    preds = await asyncio.gather(*(c.predict(hm, poses=p) for p in paths))
                    stepped = await c.predict(hm, poses=paths[0], per_step=True, cloud=True)
                    return preds, stepped

            preds, stepped = asyncio.run(go())
        finally:
            stats = [stop_worker(w) for w in workers]
        # workers deregister on SIGTERM: not ready again
        wait_for(lambda: readyz(url).status_code == 503, 10, "/readyz to notice the workers left")
    for p, path in zip(preds, paths):
        assert p.model == "tiny" and len(p.roi_sizes) == len(path) - 1
        np.testing.assert_allclose(p.heightmap.data, direct(models_dir, hm, path), atol=1e-5, equal_nan=True)
    assert len(stepped.steps) == len(paths[0]) - 1 and len(stepped.cloud) == stepped.num_particles
    np.testing.assert_allclose(stepped.steps[-1][0].data, preds[0].heightmap.data, atol=1e-5, equal_nan=True)
    assert stepped.timing["queue_ms"] >= 0 and stepped.timing["total_ms"] >= stepped.timing["model_ms"]
    assert sum(st.get("jobs", 0) for st in stats) == len(paths) + 1, stats  # every job ran once, on the workers


# -- Redis goes away and comes back -------------------------------------------------------------
def test_redis_outage_is_503_and_recovers(models_dir):
    try:
        import redis  # noqa: F401
    except ImportError:
        require("the redis package is not installed")
    if shutil.which("redis-server") is None:
        require("redis-server is not installed")
    port = free_port()
    url_r = f"redis://127.0.0.1:{port}/0"
    hm, path = bed(), drag()
    s = settings(models_dir, queue_backend="redis", redis_url=url_r, redis_prefix="lgbnd-outage")
    server = worker = None
    with running_server(s) as url, Client(url, retries=0) as c:
        try:
            # Redis is not there: not ready, 503 + Retry-After
            r = readyz(url)
            assert r.status_code == 503 and "unavailable" in r.json()["message"] and "Retry-After" in r.headers
            with pytest.raises(ServiceUnavailable) as e:
                c.predict(hm, poses=path)
            assert e.value.error == "unavailable" and e.value.retry_after >= 1
            # Redis and a worker arrive: ready, predicts work
            server = start_private_redis(port)
            worker = start_worker(url_r, "lgbnd-outage", models_dir, "outage-w0")
            wait_for(lambda: ready_with(url, 1), 180, "the API to reconnect and see the worker", [worker])
            first = c.predict(hm, poses=path)
            # Redis dies: 503 again (not a 500, not a hang)
            stop_process(server)
            wait_for(lambda: readyz(url).status_code == 503, 10, "/readyz to notice Redis is gone")
            with pytest.raises(ServiceUnavailable) as e:
                c.predict(hm, poses=path)
            assert e.value.error == "unavailable" and e.value.retry_after >= 1
            # ... and comes back empty: the worker re-creates its group, the API reconnects
            server = start_private_redis(port)
            wait_for(lambda: ready_with(url, 1), 30, "recovery after the Redis restart", [worker])
            again = c.predict(hm, poses=path)
        finally:
            if worker is not None:
                stop_worker(worker)
            if server is not None:
                stop_process(server)
    np.testing.assert_array_equal(first.heightmap.data, again.heightmap.data)


# -- plans on the workers: progress, SIGKILL mid-plan, a torch-free API ---------------------------
# `lgbnd serve` as its console script runs it, behind a tripwire: the first attempt to import torch
# writes its stack to the file named by LGBND_TORCH_TRIPWIRE at once, so the test reads the verdict
# while the API is alive (an exit hook would never run if the API has to be SIGKILLed)
API_PROBE = """
import os, sys, traceback
record = os.environ["LGBND_TORCH_TRIPWIRE"]
assert "torch" not in sys.modules

class TorchTripwire:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "torch":
            with open(record, "a") as f:
                f.write(f"import {name}\\n" + "".join(traceback.format_stack()))
        return None  # a record, not a block: the API behaves as it would without the probe

sys.meta_path.insert(0, TorchTripwire())
from lgbnd.cli import main
sys.exit(main(sys.argv[1:]))
"""


def plan_body(hm: Heightmap, **kw) -> dict:
    from lgbnd_client.client import plan_request

    target = Heightmap(hm.data.copy(), hm.resolution, hm.origin)
    target.data[3:7, 3:7] -= 0.02  # dig a small hole
    return json.loads(plan_request(hm, target, encoding="list", **kw).model_dump_json(exclude_none=True))


# a dead worker's entry is reclaimed after this long without a heartbeat refresh (the default): on a
# loaded machine a live worker's heartbeat thread can wait seconds for the GIL, and a shorter time
# hands its running plan to the other worker too (harmless, first result wins, but not the test's story)
CLAIM_IDLE_S = 10.0


def start_plan_worker(url: str, prefix: str, models_dir, worker_id: str, log) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "lgbnd_service.commands.worker", "--redis", url, "--prefix", prefix, "--models-dir", str(models_dir),
           "--worker-id", worker_id, "--heartbeat-s", "0.2", "--claim-idle-s", str(CLAIM_IDLE_S), "--batch-window-ms", "5"]
    env = dict(os.environ, PYTHONUNBUFFERED="1", LGBND_TORCH_THREADS="1")
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log)


def plan_job(url: str, job_id: str) -> dict:
    return httpx.get(f"{url}/v1/plan/jobs/{job_id}", timeout=30).json()


def test_plans_run_on_workers_survive_sigkill_and_match_inprocess(models_dir, prefix, tmp_path):
    """`lgbnd serve --queue redis` (a subprocess that never imports torch) and two workers: a plan job runs on
    a worker (its log says so), reports progress while running, and still completes after that worker is
    SIGKILLed mid-plan. Predict and plan answers equal the in-process backend's for the same request."""
    hm = bed()
    port = free_port()
    tripwire = tmp_path / "torch-imports.txt"
    api_log = open(tmp_path / "api.log", "w")
    # the plans below end by their iteration count: their budgets are only a cap, generous because one
    # rollout takes a minute of wall time on a loaded 2-core machine (and well under a second on an idle one)
    api_env = dict(os.environ, PYTHONUNBUFFERED="1", LGBND_TORCH_TRIPWIRE=str(tripwire), LGBND_MAX_PLAN_BUDGET_S="600")
    api = subprocess.Popen([sys.executable, "-c", API_PROBE, "serve", "--queue", "redis", "--redis", REDIS_URL,
                            "--redis-prefix", prefix, "--models-dir", str(models_dir), "--port", str(port),
                            "--session-log-dir", "off", "--log-level", "warning"], cwd=tmp_path,
                           env=api_env, stdout=subprocess.DEVNULL, stderr=api_log)
    logs = [tmp_path / f"w{i}.log" for i in range(2)]
    workers = [start_plan_worker(REDIS_URL, prefix, models_dir, f"{prefix}-w{i}", open(logs[i], "w")) for i in range(2)]
    url = f"http://127.0.0.1:{port}"
    predict_body = {"terrain": {"heightmap": json.loads(hm_msg(hm))}, "poses": [dict(zip("x y z yaw pitch roll".split(), map(float, p)))
                    for p in drag()], "output": {"encoding": "list", "cloud": True}}
    # deterministic: one iteration of a fresh runner's probe batch (2), and a budget that never cuts it short
    same_plan = plan_body(hm, budget=300.0, batch_size=2, iterations=1, seed=3)
    try:
        wait_for(lambda: _get_ok(url) and ready_with(url, 2), 180, "the API and two workers", workers)
        redis_predict = httpx.post(url + "/v1/predict", json=predict_body, timeout=120).json()
        redis_plan = httpx.post(url + "/v1/plan", json=same_plan, timeout=400).json()

        # a plan job of three batched predictions, each reported: one worker starts it, the test SIGKILLs
        # that worker after its first report (two predictions left: a margin on a fast machine), and the other
        # worker reclaims and finishes it (within the budget left, which counts from when the API accepted it)
        r = httpx.post(url + "/v1/plan/jobs", json=plan_body(hm, budget=300.0, batch_size=1, iterations=3, seed=1), timeout=30)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        job = wait_for(lambda: (lambda j: (j["state"] != "queued" and j["progress"]["iterations"] >= 1 or j["state"]
                       not in ("queued", "running")) and j)(plan_job(url, job_id)), 300, "progress from a worker")
        first = f"plan job {job_id} for model tiny: running\n"
        (runner,) = wait_for(lambda: [i for i, p in enumerate(logs) if first in p.read_text()], 10, "the worker's log")
        workers[runner].kill()  # SIGKILL mid-plan: no goodbye, its entry stays pending
        workers[runner].wait()
        assert job["state"] == "running", job
        assert job["started_at"] >= job["created_at"] and job["progress"]["rollouts"] >= 1
        done = wait_for(lambda: (lambda j: j["state"] in ("done", "failed") and j)(plan_job(url, job_id)),
                        420, "the plan to finish on the other worker", [workers[1 - runner]])
        assert done["state"] == "done", done
        assert done["result"]["verdict"] in ("improves", "no_improvement", "not_evaluated")
        other = logs[1 - runner].read_text()
        assert f"plan job {job_id} for model tiny: running (delivery 2)" in other, other
        assert done["started_at"] >= job["started_at"]  # the job's clock shows the latest delivery's start
        assert _get_ok(url)  # the API is alive and has served everything without torch
        assert not tripwire.exists(), tripwire.read_text()
    finally:
        for w in workers:
            stop_process(w)
        stop_process(api)
        api_log.close()

    local_settings = settings(models_dir, max_plan_budget_s=600.0, request_timeout_s=600.0)
    with running_server(local_settings) as local:  # the in-process backend, same requests
        local_predict = httpx.post(local + "/v1/predict", json=predict_body, timeout=120).json()
        local_plan = httpx.post(local + "/v1/plan", json=same_plan, timeout=400).json()
    for key in ("heightmap", "cloud", "poses", "roi_sizes", "num_particles"):
        assert redis_predict[key] == local_predict[key], key
    for key in ("time_s",):
        redis_plan.pop(key), local_plan.pop(key)
    assert redis_plan == local_plan


def hm_msg(hm: Heightmap) -> str:
    from lgbnd_client.wire import HeightmapMsg

    return HeightmapMsg.from_heightmap(hm, "list").model_dump_json()


def _get_ok(url: str) -> bool:
    try:
        return httpx.get(url + "/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False
