"""The service's own session logs as training data: `lgbnd data import SESSION.mcap --out DIR` on a session
planned and reported through the service in-process (plan -> execute -> outcome), fine-tuning on what it
imports, and the files it refuses (fast: random-weight model, small beds, 2-step runs)."""

from __future__ import annotations

import json
from importlib.metadata import EntryPoint

import numpy as np
import pytest

pytest.importorskip("mcap_protobuf")
from lgbnd.cli import main  # noqa: E402
from lgbnd.learn.observed import ObservedReader  # noqa: E402
from lgbnd.model.tool import ScoopGeometry, carry, held_mask  # noqa: E402
from lgbnd_client import Client  # noqa: E402
from lgbnd_client.wire import CloudMsg, HeightmapMsg  # noqa: E402
from lgbnd_service.server import running_server  # noqa: E402
from lgbnd_service.session_import import REST  # noqa: E402
from lgbnd_service.session_log import SessionLog  # noqa: E402
from lgbnd_types import Grid, Heightmap, ParticleCloud  # noqa: E402
from test_outcomes import improving_plan  # noqa: E402
from test_service import TINY_DENSITY, bed, settings, tiny_models  # noqa: E402

# what pyproject.toml's [project.entry-points."lgbnd.importers"] names (the core's `lgbnd data import` asks it)
SESSION_LOGS = EntryPoint(name="session-log", value="lgbnd_service.session_import:SESSION_LOGS [service]",
                          group="lgbnd.importers")


@pytest.fixture(scope="module", autouse=True)
def session_importer():
    """The session-log importer, registered as its entry point does (patched in where the installed package
    metadata predates the entry point)."""
    import lgbnd.cli.data as data

    installed = list(data.entry_points(group=data.IMPORTER_GROUP))
    if any(ep.name == SESSION_LOGS.name for ep in installed):
        yield
        return
    real = data.entry_points
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(data, "entry_points", lambda group: [*installed, SESSION_LOGS] if group == data.IMPORTER_GROUP
                   else real(group=group))
        yield


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A session of the service: four plans answered with improves (and the plan to do nothing each one's
    target comes from), three executed and reported (a heightmap observed, a cloud observed, and one whose
    scoop ends holding material), one never reported."""
    root = tmp_path_factory.mktemp("session")
    models = tiny_models(root / "models")
    hm = bed()
    with running_server(settings(models, session_log_dir=root / "logs")) as url:
        with Client(url, session_id="site-import") as c:
            by_hm, _ = improving_plan(c, hm, seed=0)
            held, _ = improving_plan(c, hm, seed=1)
            by_cloud, _ = improving_plan(c, hm, seed=2)
            unreported, _ = improving_plan(c, hm, seed=3)
            assert [p.raw.state_after for p in (by_hm, held, by_cloud)] == ["empty", "holding", "empty"]
            observed_hm = c.predict(hm, poses=by_hm.poses).heightmap  # the robot executed it: the model stands in
            observed_cloud = c.predict(hm, poses=by_cloud.poses, cloud=True).cloud
            for plan, observed in ((by_hm, observed_hm), (held, observed_hm), (by_cloud, observed_cloud)):
                c.report_outcome(plan, observed)
    return {"log": root / "logs" / "site-import.mcap", "models": models, "hm": hm, "plans": (by_hm, by_cloud),
            "observed": (observed_hm, observed_cloud), "unreported": unreported, "root": root}


@pytest.fixture(scope="module")
def imported(session):
    """The session's dataset folder, and the line the import printed."""
    import contextlib
    import io

    out = session["root"] / "dataset"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["data", "import", str(session["log"]), "--out", str(out)]) == 0
    return out, printed.getvalue()


def test_each_reported_plan_is_one_episode(session, imported):
    out, printed = imported
    plans = session["plans"]
    longest = max(len(p.poses) - 1 for p in plans)
    assert "2 episodes from plan outcomes" in printed, printed
    assert ("plans skipped: 1 without an outcome, 4 to do nothing, 1 ending with material in the scoop" in printed
            and f"fine-tune with --horizon {longest + REST}" in printed), printed
    source = json.loads((out / "dataset.json").read_text())["source"]
    assert source["kind"] == "session-log" and source["session_id"] == "site-import" and source["outcomes"] == 3
    assert [e["plan_id"] for e in source["episodes"]] == [p.plan_id for p in plans]
    assert [e["terrain_after"] for e in source["episodes"]] == ["heightmap", "cloud"]
    assert source["horizon"] == longest + REST and source["world_frame"] == "world"

    episodes = list(ObservedReader(out).episodes())
    assert len(episodes) == 2
    hm = session["hm"]
    for (meta, ep), plan, observed in zip(episodes, plans, session["observed"]):
        t = len(plan.poses) - 1
        assert meta["n_frames"] == 2 * REST + longest + 1 == len(ep["clouds"]) == len(ep["tool_poses"])
        poses = ep["tool_poses"]
        np.testing.assert_array_equal(poses[REST:REST + t + 1], plan.poses)  # the executed poses, as planned
        assert (poses[:REST] == plan.poses[0]).all() and (poses[REST + t:] == plan.poses[-1]).all()  # at rest
        clouds = ep["clouds"]
        for f in range(REST + 1):  # before: the request's terrain, its surface rendering back to the heightmap
            np.testing.assert_array_equal(Grid.of(hm).render(clouds[f]), hm.data)
        after = [REST + t, *range(REST + longest + 1, len(clouds))]
        assert all(len(clouds[f]) == 0 for f in range(len(clouds)) if f > REST and f not in after)  # not observed
        for f in after:  # after: the terrain the client reported
            if isinstance(observed, Heightmap):
                np.testing.assert_array_equal(Grid.of(observed).render(clouds[f]), observed.data)
            else:
                np.testing.assert_array_equal(clouds[f], observed.positions.astype(np.float32))
        # and within a fill layer (a particle spacing, 1.5 cm) of what the plan predicted: the model stood in
        cells = Grid.of(plan.predicted).render(clouds[-1])
        assert np.nanmax(np.abs(cells - plan.predicted.data)) < TINY_DENSITY ** (-1 / 3)


def test_finetune_reads_the_imported_session(session, imported, tmp_path, capsys):
    out, _ = imported
    source = json.loads((out / "dataset.json").read_text())["source"]
    horizon, history = source["horizon"], 3
    windows = list(ObservedReader(out, history=history + 1, future=horizon))
    assert len(windows) == 2 * (REST - history + 1)  # each window rolls one whole plan out
    assert all(len(w["clouds"][history]) and len(w["clouds"][-1]) for w in windows)

    base = session["models"] / "tiny"
    run = tmp_path / "ft"
    assert main(["train", "finetune", "--base", str(base), "--data", str(out), "--out", str(run), "--steps", "2",
                 "--batch", "2", "--horizon", str(horizon), "--max-windows", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"{horizon}-step error on 2 recorded windows" in printed, printed
    extra = json.loads((run / "final" / "config.json").read_text())["extra"]
    assert extra["finetune_data"][0]["recording"] == "site-import.mcap" and extra["steps_finetune"] == 2
    from safetensors.numpy import load_file

    a, b = load_file(str(base / "model.safetensors")), load_file(str(run / "final" / "model.safetensors"))
    assert any(not np.array_equal(a[k], b[k]) for k in a if k.startswith("gnn."))  # two steps of Adam moved it


# -- session logs written here, as SessionLog writes the service's -------------------------------------
def _hm_msg(hm: Heightmap) -> dict:
    return json.loads(HeightmapMsg.from_heightmap(hm).model_dump_json())


def _cloud_msg(points: np.ndarray) -> dict:
    return json.loads(CloudMsg.from_cloud(ParticleCloud(points), dtype="float64").model_dump_json())


def _poses(a: np.ndarray) -> list[dict]:
    return [dict(zip(("x", "y", "z", "yaw", "pitch", "roll"), map(float, p))) for p in a]


def _plan(log: SessionLog, plan_id: str, terrain: dict, poses: np.ndarray, state_after: str = "empty", **request):
    body = {"terrain": terrain, "target": terrain.get("heightmap") or _hm_msg(bed()), **request}
    answer = {"model": "tiny", "family": "dump" if request.get("scoop") == "holding" else "pds", "verdict": "improves",
              "poses": _poses(poses), "state_after": state_after}
    log.log_exchange("plan", body, answer, request_id=plan_id)


def _outcome(log: SessionLog, plan_id: str, terrain: dict) -> None:
    log.log_outcome({"plan_id": plan_id, "predicted_gain": 0.001, "observed_gain": 0.001, "prediction_error": 0.001,
                     "made_worse": False}, bed(), terrain)


PATH = np.array([0.1, 0.12, 0.07, 0.0, 0.3, 0.0]) + np.arange(6)[:, None] * np.array([0.01, 0, -0.002, 0, 0, 0])


def test_a_dump_carries_what_the_scoop_holds_to_its_first_pose(tmp_path):
    scoop = ScoopGeometry()
    ground = np.stack(np.meshgrid(np.arange(0.0, 0.25, 0.01), np.arange(0.0, 0.25, 0.01)), -1).reshape(-1, 2)
    ground = np.column_stack([ground, np.full(len(ground), 0.05)])
    tool_pose = np.array([0.3, 0.3, 0.2, 0.5, -0.4, 0.0])  # up in the air, tip raised: holding
    local = np.stack(np.meshgrid(np.linspace(-0.06, -0.01, 5), np.linspace(-0.03, 0.03, 5), [0.01, 0.02]), -1)
    held = carry(local.reshape(-1, 3), np.zeros(6), tool_pose)
    assert held_mask(held, tool_pose, scoop).all()
    log = SessionLog(tmp_path / "dump.mcap", "site-dump")
    _plan(log, "a" * 32, {"cloud": _cloud_msg(np.concatenate([ground, held]))}, PATH, scoop="holding",
          tool_pose=_poses(tool_pose[None])[0])
    _outcome(log, "a" * 32, {"cloud": _cloud_msg(ground)})
    log.close()
    out = tmp_path / "ds"
    assert main(["data", "import", str(tmp_path / "dump.mcap"), "--out", str(out)]) == 0
    ((_, ep),) = list(ObservedReader(out).episodes())
    before = ep["clouds"][REST].astype(np.float64)
    inside = held_mask(before, PATH[0], scoop)
    np.testing.assert_allclose(before[inside], carry(held, tool_pose, PATH[0]), atol=1e-6)  # carried, in order
    np.testing.assert_allclose(before[~inside], ground, atol=1e-6)


def _refused(args: list[str], capsys, out) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lgbnd data: error: "), err
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*"))
    return err[0]


def test_refusals_are_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    out = tmp_path / "out"
    terrain = {"heightmap": _hm_msg(bed())}

    notes = tmp_path / "notes.mcap"
    notes.write_text("not a session log")
    assert "not a readable MCAP file" in _refused(["data", "import", str(notes), "--out", str(out)], capsys, out)

    log = SessionLog(tmp_path / "no-outcome.mcap", "site-a")
    _plan(log, "b" * 32, terrain, PATH)
    log.close()
    line = _refused(["data", "import", str(log.path), "--out", str(out)], capsys, out)
    assert "no-outcome.mcap: no plan outcome in this session log" in line

    log = SessionLog(tmp_path / "lost-plan.mcap", "site-b")
    _plan(log, "c" * 32, terrain, PATH)
    _outcome(log, "c" * 32, terrain)
    _outcome(log, "d" * 32, terrain)  # its plan is in no part of this file
    log.close()
    line = _refused(["data", "import", str(log.path), "--out", str(out)], capsys, out)
    assert f"the outcome reported for plan {'d' * 32} (outcome 2 of 2) has no plan with that id" in line

    log = SessionLog(tmp_path / "held.mcap", "site-c")  # every outcome skipped: nothing to write
    _plan(log, "e" * 32, terrain, PATH, state_after="holding")
    _outcome(log, "e" * 32, terrain)
    log.close()
    line = _refused(["data", "import", str(log.path), "--out", str(out)], capsys, out)
    assert "none of its 1 plan outcomes can be imported (plans 1 ending with material in the scoop)" in line

    line = _refused(["data", "import", str(log.path), "--out", str(out), "--cloud-topic", "/x"], capsys, out)
    assert "held.mcap is a session log of the planning service: --cloud-topic is for ROS 2 recordings only" in line


def test_a_ros_recording_without_its_options_is_one_line(tmp_path, capsys):
    pytest.importorskip("mcap_ros2")
    from test_recordings import write_recording

    path = write_recording(tmp_path / "dig.mcap", duration=1.0)
    out = tmp_path / "out"
    line = _refused(["data", "import", str(path), "--out", str(out), "--tool-frame", "scoop"], capsys, out)
    assert ("dig.mcap: a ROS 2 recording needs --cloud-topic and --world-frame; nor is it a session log of the "
            "planning service") in line
