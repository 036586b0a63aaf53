"""MCAP session logs: topics and counts via the official reader, replay, cut-short files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("foxglove_schemas_protobuf")

from conftest import bumpy_heightmap, random_model  # noqa: E402
from lgbnd.model.checkpoint import save_checkpoint  # noqa: E402
from lgbnd_client.wire import HeightmapMsg, PredictRequest  # noqa: E402
from lgbnd_service.config import Settings  # noqa: E402
from lgbnd_service.engine import predict_response, prepare_predict, run_predict_batch  # noqa: E402
from lgbnd_service.replay import replay  # noqa: E402
from lgbnd_service.session_log import SessionLog, SessionLogManager, read_messages, summarize  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PDS = dict(x=0.12, y=0.2, yaw=0.0, depth=0.02, attack=0.3, drag_length=0.06, drag_dz=0.0, curl=0.5, lift=0.02)


def request_body(seed: int, cloud: bool = False) -> dict:
    hm = bumpy_heightmap(seed=seed)
    return {
        "terrain": {"heightmap": HeightmapMsg.from_heightmap(hm).model_dump(mode="json"), "fill_depth": 0.03, "seed": seed},
        "trajectory": {"family": "pds", "params": dict(PDS, y=0.15 + 0.05 * seed)},
        "output": {"heightmap": True, "cloud": cloud},
    }


def serve(model, body: dict) -> dict:
    """What the service answers: wire -> engine -> core rollout -> wire, one job per call."""
    req = PredictRequest.model_validate(body)
    job = prepare_predict(req, "ckpt", model, Settings())
    out = run_predict_batch(model, [job])[0]
    return predict_response(job, out, time.perf_counter()).model_dump(mode="json")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("session")
    model = random_model(seed=3)
    ckpt = save_checkpoint(model, tmp / "ckpt")
    from lgbnd.model.checkpoint import load_checkpoint

    model = load_checkpoint(ckpt).eval()
    manager = SessionLogManager(tmp / "logs")
    log = manager.get("site-7")
    bodies = [request_body(0), request_body(1, cloud=True)]
    responses = [serve(model, b) for b in bodies]
    for b, r in zip(bodies, responses):
        log.log_exchange("predict", b, r)
    bad = dict(bodies[0], trajectory={"family": "pds", "params": {"x": 0.1}})
    log.log_exchange("predict", bad, {"error": {"field": "trajectory.params", "message": "missing"}}, status=422)
    manager.close_all()
    return tmp, log.path, bodies, responses, ckpt


def test_topics_and_counts_with_official_reader(session):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    _, path, bodies, responses, _ = session
    counts: dict[str, int] = {}
    grids, tfs = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.chunk_count >= 3  # flushed per exchange
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        f.seek(0)
        for schema, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/terrain/before/grid", "/tf"]
        ):
            (grids if channel.topic.endswith("grid") else tfs).append(decoded)
    assert counts == {
        "/lgbnd/predict/request": 3, "/lgbnd/predict/response": 3,
        "/terrain/before/grid": 3, "/terrain/before/points": 3,
        "/terrain/after/grid": 2, "/terrain/after/points": 3,  # heightmap surface x2 + one cloud
        "/tool/path": 2, "/tf": 4,
    }
    assert schemas["/terrain/before/grid"] == "foxglove.Grid"
    assert schemas["/terrain/after/points"] == "foxglove.PointCloud"
    assert schemas["/tool/path"] == "foxglove.PosesInFrame" and schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/lgbnd/predict/request"] == "lgbnd.Request"
    hm = bumpy_heightmap(seed=0)
    g = grids[0]
    assert g.frame_id == "world" and g.column_count == hm.shape[1] and g.cell_size.x == pytest.approx(hm.resolution)
    assert (g.pose.position.x, g.pose.position.y) == hm.origin  # grid pose = corner = Heightmap origin
    data = np.frombuffer(g.data, "<f4").reshape(-1, g.column_count)
    assert np.array_equal(data, hm.data)
    assert tfs[0].child_frame_id == "tool" and tfs[0].parent_frame_id == "world"
    assert abs(tfs[0].rotation.w ** 2 + tfs[0].rotation.z ** 2 + tfs[0].rotation.y ** 2 + tfs[0].rotation.x ** 2 - 1) < 1e-9
    # the JSON request is the decoded body, the response what the service sent
    msgs = [m for t, _, m in read_messages(path) if t.startswith("/lgbnd/")]
    assert msgs[0]["body"] == bodies[0] and msgs[0]["session_id"] == "site-7"
    assert msgs[1]["body"] == responses[0] and msgs[1]["request_id"] == msgs[0]["request_id"]


def test_replay_reproduces_logged_responses(session, tmp_path):
    _, path, _, _, ckpt = session
    report = replay(path, checkpoint=ckpt)
    assert [i.status for i in report.items] == ["compared", "compared", "logged-error"]
    assert report.identical, report.to_dict()
    assert report.items[1].cloud_max_abs == 0.0 and report.items[0].heightmap_max_abs == 0.0
    other = save_checkpoint(random_model(seed=11), tmp_path / "other")
    diff = replay(path, checkpoint=other)
    assert not diff.identical and max(i.heightmap_max_abs for i in diff.items if i.status == "compared") > 0


def test_replay_finds_the_model_in_the_models_dir_of_the_environment(session, monkeypatch):
    tmp, path, _, _, _ = session
    monkeypatch.setenv("LGBND_MODELS_DIR", str(tmp))  # holds the folder "ckpt" the responses name
    report = replay(path)
    assert [i.model for i in report.items[:2]] == ["ckpt", "ckpt"] and report.identical, report.to_dict()


def test_cli_log_info_and_replay(session, capsys):
    from lgbnd.cli import main

    _, path, _, _, ckpt = session
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "finished" in out and "/terrain/before/grid" in out and "site-7" in out
    assert main(["replay", str(path), "--checkpoint", str(ckpt), "--strict"]) == 0
    assert "2 replayed, 2 identical" in capsys.readouterr().out


def test_log_info_prints_the_time_range(session, capsys):
    """`lgbnd log info` prints the log's time range (first and last message, UTC) as the docs say, and its length."""
    from datetime import datetime, timezone

    from lgbnd.cli import main

    _, path, _, _, _ = session
    info = summarize(path)
    assert main(["log", "info", str(path)]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("time: "))
    start, _, rest = line[len("time: "):].partition(" .. ")
    end, _, length = rest.partition(" (")
    for text, ns in ((start, info["start_ns"]), (end, info["end_ns"])):
        assert text.endswith("Z") and abs(datetime.fromisoformat(text[:-1]).replace(tzinfo=timezone.utc).timestamp()
                                          - ns / 1e9) < 1e-3, line
    assert length == f"{(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)", line


def test_replay_table_names_the_model_it_ran_and_what_it_did_not_compare(session, capsys, tmp_path):
    """The predict table has the poses column the docs name; a request the service answered with an error is not
    re-run, so it reads same '-' (which --strict accepts), not 'no'; replayed against another checkpoint, every row
    names that model (the line above the table the logged one) and --strict exits 1."""
    from lgbnd.cli import main

    _, path, _, _, ckpt = session
    assert main(["replay", str(path), "--checkpoint", str(ckpt), "--strict"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(l for l in lines if l.startswith("request "))
    assert header.split()[-4:] == ["steps", "poses", "roi", "same"], header
    rows = [l.split() for l in lines if l[:1].isalnum() and l.split()[1:2] in (["compared"], ["logged-error"])]
    assert [r[1] for r in rows] == ["compared", "compared", "logged-error"]
    assert [r[2] for r in rows] == ["ckpt"] * 3
    assert [r[6:9] for r in rows[:2]] == [["0", "ok", "yes"]] * 2, rows  # poses, roi, same
    assert rows[2][6:9] == ["-", "-", "-"] and "logged HTTP 422, not re-run" in " ".join(rows[2]), rows[2]
    other = save_checkpoint(random_model(seed=11), tmp_path / "other")
    with pytest.raises(SystemExit) as failed:
        main(["replay", str(path), "--checkpoint", str(other), "--strict"])
    assert failed.value.code == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"replayed with --checkpoint {other}; the log names ckpt", lines[0]
    rows = [l.split() for l in lines if l.split()[1:2] in (["compared"], ["logged-error"])]
    assert [r[2] for r in rows] == ["other"] * 3 and [r[-1] for r in rows[:2]] == ["no", "no"], rows
    report = replay(path, checkpoint=other)
    assert [(i.model, i.logged_model) for i in report.items[:2]] == [("other", "ckpt")] * 2
    assert report.items[2].model == "other"  # the error's request named no model: the logged one is unknown
    assert [i.identical for i in report.items] == [False, False, None] and not report.strict_ok


def test_truncated_file_yields_complete_messages(session, tmp_path):
    from mcap.reader import make_reader

    _, path, _, _, _ = session
    full = list(read_messages(path))
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    raw = path.read_bytes()
    for i, c in enumerate(chunks[:-1]):
        nxt = chunks[i + 1]
        cut = tmp_path / f"cut{i}.mcap"
        cut.write_bytes(raw[: nxt.chunk_start_offset + nxt.chunk_length // 2])  # half of the next chunk
        got = list(read_messages(cut))
        expected = sum(c.message_index_length > 0 and 1 or 0 for c in chunks[: i + 1])
        assert expected and 0 < len(got) < len(full)
        assert [(t, ts) for t, ts, _ in got] == [(t, ts) for t, ts, _ in full[: len(got)]]
        assert summarize(cut)["finished"] is False
    # every complete chunk is recovered: cutting inside the last one keeps all earlier exchanges
    last = chunks[-1]
    got = list(read_messages_cut(raw[: last.chunk_start_offset + 10], tmp_path))
    assert len([m for t, _, m in got if t == "/lgbnd/predict/request"]) == 2


def read_messages_cut(data: bytes, tmp_path):
    p = tmp_path / "cut-last.mcap"
    p.write_bytes(data)
    return read_messages(p)


WRITER = r"""
import sys, time
from lgbnd_service.session_log import SessionLog
log = SessionLog(sys.argv[1], "killed")
hm = {"data": {"values": [[0.05, 0.06], [0.07, None]]}, "resolution": 0.1}
for i in range(1000):
    log.log_exchange("predict", {"terrain": {"heightmap": hm}, "i": i},
                     {"model": "m", "heightmap": hm, "poses": [{"x": 0, "y": 0, "z": 0.1}, {"x": 0.1, "y": 0, "z": 0.1}]})
    print(i, flush=True)
    time.sleep(0.01)
"""


def test_sigkilled_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(5):
            assert p.stdout.readline()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    reqs = [m for t, _, m in read_messages(path) if t == "/lgbnd/predict/request"]
    resps = [m for t, _, m in read_messages(path) if t == "/lgbnd/predict/response"]
    assert len(reqs) >= 5 and len(resps) >= 5
    assert [m["body"]["i"] for m in reqs] == list(range(len(reqs)))
    info = summarize(path)
    assert not info["finished"] and info["topics"]["/terrain/before/grid"]["messages"] >= 5
    assert info["session_id"] == "killed"


def test_session_ids_are_validated(tmp_path):
    from lgbnd_service.session_log import SessionLogError

    m = SessionLogManager(tmp_path)
    with pytest.raises(SessionLogError):
        m.get("../etc")
    a = m.get(None)
    assert m.get(a.session_id) is a
    m.close_all()
    again = m.get(a.session_id)  # a finished session continues in a new file
    assert again.path != a.path
    m.close_all()
    SessionLog(tmp_path / "x.mcap").close()
