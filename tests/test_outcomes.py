"""Plan outcomes: plan -> execute -> report through the SDK against a running server; the numbers checked
against the library's own scorer, the MCAP log read back with the official reader, /metrics, `lgbnd log
info`, and the refusals (404 / 409 / 422)."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys

import httpx
import numpy as np
import pytest

from lgbnd.model.terrain import TerrainStore
from lgbnd.plan.scene import GAIN_RESOLUTION, Scorer, heightmap_l1
from lgbnd_client import AsyncClient, BadRequest, Client, Conflict, NotFound
from lgbnd_client.client import plan_request
from lgbnd_client.wire import HeightmapMsg
from lgbnd_service.outcomes import WORSE_BY, KeptPlan, RecentPlans
from lgbnd_service.server import running_server
from lgbnd_types import Grid, Heightmap, ParticleCloud, heightmap_to_particles
from test_service import RES, TINY_DENSITY, bed, metric, models_dir, settings  # noqa: F401 (models_dir: a fixture)

WS = (0.08, 0.16, 0.08, 0.16)
# no screen: the second plan of improving_plan must judge the draws the first one did, whatever its target
PLAN_KW = dict(budget=30.0, batch_size=4, iterations=1, workspace=WS, screen=1)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("sessions")


@pytest.fixture(scope="module")
def url(models_dir, logs):
    with running_server(settings(models_dir, session_log_dir=logs)) as u:
        yield u


def mask_of(hm: Heightmap) -> np.ndarray:
    mask = np.zeros(hm.shape, bool)
    mask[3:7, 3:7] = True
    return mask


def improving_plan(c: Client, hm: Heightmap, seed: int = 0):
    """A plan the random-weights model answers with improves: its target is what a trajectory it rejected
    for another target is predicted to leave, so moving material the way that one does beats doing nothing."""
    kw = dict(PLAN_KW, seed=seed)
    rejected = c.plan(hm, Heightmap(hm.data - 0.01, RES), mask_of(hm), **kw).candidate
    target = Heightmap(rejected.predicted.data.copy(), RES)
    plan = c.plan(hm, target, mask_of(hm), **kw)
    assert plan.improves, plan.verdict
    return plan, target


def library_outcome(hm: Heightmap, target: Heightmap, mask, predicted: Heightmap, observed, current_score):
    """The library's scorer on the same terrains: (observed L1, prediction error, scored cells). The plan's
    terrain ``hm`` came as a heightmap, so it was scored like with like (``reference``); an ``observed``
    heightmap is then scored as given, an observed cloud (positions) by its rendering."""
    store = TerrainStore(heightmap_to_particles(hm, 0.05, TINY_DENSITY, seed=0).positions)  # as the server fills it
    scorer = Scorer.of(target, mask, store, reference=hm)
    assert scorer.now(store)[1] == pytest.approx(current_score, abs=1e-7)  # the plan's own L1 before
    if isinstance(observed, Heightmap):
        observed = target.grid.sample(observed)
    else:
        observed = Grid.of(target).render(observed)
    observed_l1 = float(scorer.l1(observed))
    floor = scorer.empty_height
    error = heightmap_l1(observed, np.where(np.isnan(predicted.data), floor, predicted.data), scorer.cells, floor)
    return observed_l1, float(error), int(scorer.cells.sum())


def test_plan_outcome_through_the_sdk_matches_the_library(url):
    hm = bed()
    outcomes0 = metric(url, "lgbnd_outcomes_total", model="tiny")
    errors0 = metric(url, "lgbnd_outcome_prediction_error_meters_count", model="tiny")
    gains0 = metric(url, "lgbnd_outcome_observed_gain_meters_sum", model="tiny")
    with Client(url, session_id="site-outcome") as c:
        plan, target = improving_plan(c, hm)
        assert plan.session_id == "site-outcome" and len(plan.plan_id) == 32
        # the robot executed it: the model's prediction of its poses stands in for the terrain observed
        executed = c.predict(hm, poses=plan.poses).heightmap
        outcome = c.report_outcome(plan, executed)
        observed_l1, error, cells = library_outcome(hm, target, mask_of(hm), plan.predicted, executed,
                                                    plan.current_score)
        assert outcome.plan_id == plan.plan_id and outcome.model == "tiny" and outcome.cells == cells > 0
        assert outcome.predicted_gain == pytest.approx(plan.gain, abs=1e-9) and plan.gain > 0
        assert outcome.observed_score == pytest.approx(observed_l1, abs=1e-7)
        assert outcome.observed_gain == pytest.approx(plan.current_score - observed_l1, abs=1e-7)
        assert outcome.prediction_error == pytest.approx(error, abs=1e-7)
        assert outcome.made_worse is (outcome.observed_gain <= -WORSE_BY)

        # a cloud observed, 5 cm above the target everywhere: further from it than before the plan (L1 ~1 cm)
        second, target2 = improving_plan(c, hm, seed=1)
        raised = heightmap_to_particles(Heightmap(target2.data + 0.05, RES), 0.05, TINY_DENSITY, seed=3).positions
        worse = c.report_outcome(second, ParticleCloud(raised))
        raised_l1, raised_error, _ = library_outcome(hm, target2, mask_of(hm), second.predicted, raised,
                                                     second.current_score)
        assert worse.observed_score == pytest.approx(raised_l1, abs=1e-7)
        assert worse.prediction_error == pytest.approx(raised_error, abs=1e-7)
        assert worse.observed_gain < 0 and worse.made_worse
        worse_count = 1 + int(outcome.made_worse)
    assert metric(url, "lgbnd_outcomes_total", model="tiny") == outcomes0 + 2
    assert metric(url, "lgbnd_outcome_prediction_error_meters_count", model="tiny") == errors0 + 2
    assert metric(url, "lgbnd_outcome_observed_gain_meters_sum", model="tiny") == pytest.approx(
        gains0 + outcome.observed_gain + worse.observed_gain, abs=1e-9)
    assert metric(url, "lgbnd_outcomes_made_worse_total", model="tiny") >= worse_count


def test_async_client_reports_an_outcome(url):
    hm = bed()
    with Client(url, session_id="site-async") as c:
        plan, _ = improving_plan(c, hm, seed=2)

    async def go():
        async with AsyncClient(url, session_id="site-async") as ac:
            return await ac.report_outcome(plan.plan_id, hm)

    outcome = asyncio.run(go())
    assert outcome.plan_id == plan.plan_id and outcome.predicted_gain == pytest.approx(plan.gain, abs=1e-9)
    # nothing happened: the terrain observed is the terrain planned on, so nothing was gained
    assert outcome.observed_gain == pytest.approx(0.0, abs=1e-9) and not outcome.made_worse


def test_a_plan_job_is_reported_by_its_job_id(url):
    hm = bed()
    with Client(url, session_id="site-jobs") as c:
        plan, target = improving_plan(c, hm, seed=5)
        r = httpx.post(url + "/v1/plan", content=plan_request(hm, target, mask_of(hm), **PLAN_KW, seed=5).model_dump_json(
            exclude_none=True), headers={"X-Session-Id": "site-jobs", "Content-Type": "application/json"}, timeout=60)
        assert r.status_code == 200 and re.fullmatch(r"[0-9a-f]{32}", r.headers["X-Plan-Id"])  # what the SDK reads
        job = c.start_plan(hm, target, mask_of(hm), **PLAN_KW, seed=5)
        done = c.wait_plan(job.id, poll=0.1)
        assert done.improves and done.plan_id == job.id and done.session_id == "site-jobs"
        outcome = c.report_outcome(done, hm)
        assert outcome.plan_id == job.id and outcome.predicted_gain == pytest.approx(done.gain, abs=1e-9)


def test_outcome_refusals_name_the_field(url):
    hm = bed()
    with Client(url, session_id="site-refusals") as c:
        plan, target = improving_plan(c, hm, seed=3)
        with Client(url, session_id="no-such-session") as stranger, pytest.raises(NotFound) as e:
            stranger.report_outcome(plan.plan_id, hm)
        assert e.value.field == "session_id" and "no-such-session" in e.value.message
        with pytest.raises(NotFound) as e:
            c.report_outcome("0" * 32, hm)
        assert e.value.field == "plan_id" and "0" * 32 in e.value.message
        nothing = c.plan(hm, Heightmap(hm.data - 0.01, RES), mask_of(hm), budget=30.0, batch_size=2, iterations=1,
                         seed=0, workspace=WS)
        assert not nothing.improves  # a plan to do nothing has no outcome to report
        with pytest.raises(NotFound) as e:
            c.report_outcome(nothing, hm)
        assert e.value.field == "plan_id"
        elsewhere = Heightmap(hm.data, RES, frame_id="odom")
        with pytest.raises(BadRequest) as e:
            c.report_outcome(plan, elsewhere)
        assert e.value.status == 422 and e.value.field == "terrain.heightmap.frame_id" and "'odom'" in e.value.message
        far = Heightmap(hm.data, RES, origin=(5.0, 5.0))
        with pytest.raises(BadRequest) as e:
            c.report_outcome(plan, far)
        assert e.value.status == 422 and e.value.field == "terrain.heightmap.origin"
        c.report_outcome(plan, hm)  # a refused report left the plan reportable
        with pytest.raises(Conflict) as e:
            c.report_outcome(plan, hm)
        assert e.value.status == 409 and e.value.field == "plan_id"
    # malformed: a plan id that cannot be one
    r = httpx.post(url + "/v1/sessions/site-refusals/outcome", json={"plan_id": "x", "terrain": {"heightmap": _hm_dict(hm)}})
    assert r.status_code == 422 and r.json()["field"] == "plan_id"


def _hm_dict(hm: Heightmap) -> dict:
    return {"data": {"values": hm.data.tolist()}, "resolution": hm.resolution, "origin": {"x": 0.0, "y": 0.0}}


def test_outcomes_in_the_mcap_log_and_log_info(models_dir, tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from lgbnd.cli import main

    logs = tmp_path / "sessions"
    hm = bed()
    with running_server(settings(models_dir, session_log_dir=logs)) as u:
        with Client(u, session_id="site-9") as c:
            plan, target = improving_plan(c, hm, seed=4)
            observed = Heightmap(target.data + 0.05, RES)
            outcome = c.report_outcome(plan, observed)
            assert outcome.made_worse  # 5 cm above the target: further from it than before the plan
    log = logs / "site-9.mcap"
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: (summary.schemas[ch.schema_id], ch) for ch in summary.channels.values()}
        schema, channel = topics["/lgbnd/outcome"]
        assert schema.name == "lgbnd.Outcome" and schema.encoding == "jsonschema" and channel.message_encoding == "json"
        assert "prediction_error" in json.loads(schema.data)["properties"]["outcome"]["properties"]
        assert topics["/terrain/observed/grid"][0].name == "foxglove.Grid"
        decode = DecoderFactory()
        messages: dict[str, list] = {}
        for s, ch, m in reader.iter_messages(topics=["/lgbnd/outcome", "/terrain/observed/grid"]):
            body = json.loads(m.data) if ch.message_encoding == "json" else decode.decoder_for(ch.message_encoding, s)(m.data)
            messages.setdefault(ch.topic, []).append(body)
    (logged,) = messages["/lgbnd/outcome"]
    assert logged["session_id"] == "site-9" and logged["plan_id"] == plan.plan_id
    assert logged["outcome"] == json.loads(outcome.raw.model_dump_json())
    assert np.array_equal(HeightmapMsg.model_validate(logged["terrain"]["heightmap"]).to_heightmap().data, observed.data)
    (grid,) = messages["/terrain/observed/grid"]
    assert grid.frame_id == "world" and grid.column_count == target.shape[1]
    as_given = target.grid.sample(observed)  # the plan's terrain was a heightmap too
    assert np.array_equal(np.frombuffer(grid.data, "<f4").reshape(target.shape), as_given, equal_nan=True)

    assert main(["log", "info", str(log)]) == 0
    out = capsys.readouterr().out
    assert "/lgbnd/outcome" in out
    mm = lambda v: f"{v * 1000:.2f} mm"  # noqa: E731
    assert (f"outcomes: 1 reported; mean prediction error {mm(outcome.prediction_error)}; mean gain predicted "
            f"{mm(outcome.predicted_gain)}, observed {mm(outcome.observed_gain)}") in out
    assert f"made the terrain worse: 1 ({plan.plan_id})" in out and outcome.made_worse
    assert main(["log", "info", str(log), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["outcomes"]["count"] == 1 and info["outcomes"]["made_worse"] == [plan.plan_id]
    assert info["outcomes"]["mean_prediction_error"] == pytest.approx(outcome.prediction_error)


def _kept(session: str, plan_id: str, cells: int = 100) -> KeptPlan:
    return KeptPlan(plan_id, session, None, "tiny", Grid(0.01, (0.0, 0.0), (10, 10)), np.arange(cells, dtype=np.int32),
                    np.zeros(cells, np.float32), np.zeros(cells, np.float32), 0.0, 0.01, 0.005)


def test_recent_plans_are_bounded_per_session_and_in_bytes():
    assert WORSE_BY == GAIN_RESOLUTION  # "made worse" reads gains as the planner does
    recent = RecentPlans(per_session=3, max_bytes=10 * 1200)  # a plan of 100 cells keeps 1200 bytes
    for i in range(5):
        recent.remember(_kept("a", f"{i:032x}"))
    assert len(recent) == 3  # the oldest two of the session are forgotten
    with pytest.raises(LookupError):
        recent.claim("a", f"{0:032x}", None)
    assert recent.claim("a", f"{4:032x}", None).plan_id == f"{4:032x}"
    for s in "bcd":
        for i in range(3):
            recent.remember(_kept(s, f"{i:032x}"))
    assert len(recent) == 10 and recent.nbytes <= 10 * 1200  # over the bytes: session a's oldest went first
    with pytest.raises(LookupError):
        recent.claim("a", f"{2:032x}", None)
    recent.claim("d", f"{0:032x}", None)
    with pytest.raises(LookupError):  # an API key is no other key's session
        recent.claim("d", f"{1:032x}", "someone-else")


def test_log_info_counts_the_outcomes_of_a_crashed_writer(tmp_path):
    from lgbnd_service.session_log import SessionLog, summarize

    observed = Heightmap(np.full((4, 4), 0.05, np.float32), RES)
    log = SessionLog(tmp_path / "s.mcap", "site-3")
    for i, worse in enumerate((False, True)):
        log.log_outcome({"plan_id": f"{i:032x}", "predicted_gain": 0.002, "observed_gain": -0.001 if worse else 0.003,
                         "prediction_error": 0.001 * (i + 1), "made_worse": worse}, observed)
    info = summarize(tmp_path / "s.mcap")  # never finished: recovered from its flushed chunks
    assert not info["finished"] and info["topics"]["/lgbnd/outcome"]["messages"] == 2
    assert info["topics"]["/terrain/observed/grid"]["messages"] == 2
    assert info["outcomes"] == {"count": 2, "mean_prediction_error": pytest.approx(0.0015),
                                "mean_predicted_gain": pytest.approx(0.002), "mean_observed_gain": pytest.approx(0.001),
                                "made_worse": [f"{1:032x}"]}
    log.close()
    assert summarize(tmp_path / "s.mcap")["outcomes"] == info["outcomes"]  # the finished file says the same


MEASURE_WITHOUT_TORCH = """
import sys
import numpy as np
import lgbnd_service.app
from lgbnd_client.wire import HeightmapMsg, TerrainMsg
from lgbnd_service.config import Settings
from lgbnd_service.outcomes import KeptPlan, measure_outcome
from lgbnd_types import Grid, Heightmap
plan = KeptPlan("0" * 32, "s", None, "m", Grid(0.025, (0.0, 0.0), (4, 4)), np.arange(16, dtype=np.int32),
                np.full(16, 0.04, np.float32), np.full(16, 0.045, np.float32), 0.0, 0.01, 0.005)
hm = Heightmap(np.full((4, 4), 0.05, np.float32), 0.025)
out = measure_outcome(plan, TerrainMsg(heightmap=HeightmapMsg.from_heightmap(hm)), Settings(), 3e5).result
# the filled particles' top lies up to about a particle spacing below the heightmap's 5 cm
assert 0.008 < out.observed_score <= 0.01 and abs(out.prediction_error - (out.observed_score - 0.005)) < 1e-6, out
assert "torch" not in sys.modules, "the outcome path imported torch"
"""


def test_an_outcome_is_measured_without_torch():
    """The API in front of Redis workers never imports torch; measuring an outcome keeps it so."""
    out = subprocess.run([sys.executable, "-c", MEASURE_WITHOUT_TORCH], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
