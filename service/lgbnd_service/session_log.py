"""MCAP session logs: one file per session, viewable in Foxglove and replayable.

Topics (ROS style; JSON channels carry a JSON schema, the others foxglove protobuf schemas):

==============================  ========================  =====================================
``/lgbnd/<endpoint>/request``   JSON ``lgbnd.Request``    ``{request_id, session_id, endpoint,
                                                          model, body}``: the decoded request body
``/lgbnd/<endpoint>/response``  JSON ``lgbnd.Response``   ``{request_id, status, body}``
``/terrain/<which>/grid``       ``foxglove.Grid``         which = before | after | target; the
                                                          pose is the grid *corner* (= our
                                                          Heightmap origin); one FLOAT32 field
                                                          ``height``, NaN = unknown
``/terrain/<which>/points``     ``foxglove.PointCloud``   terrain particles or surface points
``/tool/path``                  ``foxglove.PosesInFrame`` the tool poses of a request / response
``/tf``                         ``foxglove.FrameTransform`` ``<frame_id> -> tool`` at the first and
                                                          last pose of a path
``/lgbnd/outcome``              JSON ``lgbnd.Outcome``    a reported plan outcome: ``{session_id,
                                                          plan_id, outcome, terrain}`` (the terrain
                                                          message as the client sent it)
``/terrain/observed/grid``      ``foxglove.Grid``         that terrain rendered on the plan's
                                                          target grid (and ``/points``)
==============================  ========================  =====================================

Files are chunked and zstd-compressed. ``log_exchange`` flushes the chunk in progress after
each request/response pair, so a server killed without ``close()`` loses at most the pair
being written; ``read_messages`` recovers every complete chunk of such a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from lgbnd_types import euler_to_quaternion

SESSION_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
PROFILE = "lgbnd"
TOOL_FRAME = "tool"
MAX_CLOUD_POINTS = 2_000_000

_REQUEST_SCHEMA = {
    "type": "object",
    "title": "lgbnd.Request",
    "properties": {
        "request_id": {"type": "string"},
        "session_id": {"type": "string"},
        "endpoint": {"type": "string"},
        "model": {"type": ["string", "null"]},
        "body": {"type": "object", "description": "the decoded request body, as the client sent it"},
    },
    "required": ["request_id", "endpoint", "body"],
}
_RESPONSE_SCHEMA = {
    "type": "object",
    "title": "lgbnd.Response",
    "properties": {
        "request_id": {"type": "string"},
        "status": {"type": "integer"},
        "body": {"type": ["object", "array", "null"]},
    },
    "required": ["request_id", "status"],
}


OUTCOME_TOPIC = "/lgbnd/outcome"


def exchange_topic(endpoint: str, kind: str) -> str:
    """The topic of an endpoint's logged requests (``kind`` "request") or responses ("response")."""
    return f"/lgbnd/{endpoint}/{kind}"

_OUTCOME_SCHEMA = {
    "type": "object",
    "title": "lgbnd.Outcome",
    "properties": {
        "session_id": {"type": "string"},
        "plan_id": {"type": "string", "description": "the plan's id: the request_id of its /lgbnd/plan* exchange"},
        "outcome": {
            "type": "object",
            "description": "the answer of POST /v1/sessions/{session_id}/outcome (metres of L1 on the plan's scored cells)",
            "properties": {
                "plan_id": {"type": "string"},
                "model": {"type": "string"},
                "predicted_gain": {"type": "number"},
                "observed_gain": {"type": "number"},
                "prediction_error": {"type": "number"},
                "made_worse": {"type": "boolean"},
                "current_score": {"type": "number"},
                "predicted_score": {"type": "number"},
                "observed_score": {"type": "number"},
                "cells": {"type": "integer"},
            },
            "required": ["plan_id", "predicted_gain", "observed_gain", "prediction_error", "made_worse"],
        },
        "terrain": {"type": "object", "description": "the observed terrain message, as the client sent it"},
    },
    "required": ["session_id", "plan_id", "outcome"],
}


class SessionLogError(ValueError):
    pass


ANONYMOUS_PREFIX = "anon-"  # ids the server gives clients without X-Session-Id; reserved


def new_session_id() -> str:
    return time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:8]


def anonymous_session_id(api_key: str | None, client_host: str | None) -> str:
    """One session per anonymous client (API key and address), not one file per request."""
    digest = hashlib.sha256(f"{api_key or ''}|{client_host or ''}".encode()).hexdigest()[:16]
    return ANONYMOUS_PREFIX + digest


def check_session_id(session_id: str) -> str:
    if not SESSION_PATTERN.match(session_id) or ".." in session_id:
        raise SessionLogError(f"session id {session_id!r} must match {SESSION_PATTERN.pattern}")
    return session_id


class _Foxglove:
    """The foxglove protobuf message classes (imported once)."""

    def __init__(self):
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.Grid_pb2 import Grid
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
        from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

        self.Grid, self.PointCloud, self.PosesInFrame = Grid, PointCloud, PosesInFrame
        self.FrameTransform, self.Field = FrameTransform, PackedElementField


def _stamp(msg, t_ns: int) -> None:
    msg.timestamp.seconds = t_ns // 1_000_000_000
    msg.timestamp.nanos = t_ns % 1_000_000_000


def _set_pose(p, xyz, quat) -> None:
    p.position.x, p.position.y, p.position.z = (float(v) for v in xyz)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in quat)


class SessionLog:
    """One session's MCAP file. Thread-safe; every ``log_*`` takes wall-clock nanoseconds."""

    def __init__(self, path: str | Path, session_id: str | None = None, chunk_size: int = 1 << 20, compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer

        self.session_id = check_session_id(session_id) if session_id else new_session_id()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._w.start(profile=PROFILE, library="lgbnd-session-log")
        self._w.add_metadata("lgbnd.session", {"session_id": self.session_id, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._fg = _Foxglove()
        self.closed = False
        self.last_write = time.monotonic()
        self.counts: dict[str, int] = {}

    # -- channels -----------------------------------------------------------------------
    def _json_channel(self, topic: str, title: str, schema: dict) -> int:
        if topic not in self._channels:
            if title not in self._schemas:
                self._schemas[title] = self._w.register_schema(title, "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", self._schemas[title])
        return self._channels[topic]

    def _proto_channel(self, topic: str, cls) -> int:
        if topic not in self._channels:
            name = cls.DESCRIPTOR.full_name
            if name not in self._schemas:
                from mcap_protobuf.schema import build_file_descriptor_set

                self._schemas[name] = self._w.register_schema(name, "protobuf", build_file_descriptor_set(cls).SerializeToString())
            self._channels[topic] = self._w.register_channel(topic, "protobuf", self._schemas[name])
        return self._channels[topic]

    def _add(self, channel: int, topic: str, data: bytes, t_ns: int) -> None:
        if self.closed:
            raise SessionLogError(f"session log {self.path} is closed")
        self._w.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.last_write = time.monotonic()

    # -- JSON -----------------------------------------------------------------------------
    def log_request(self, endpoint: str, body: dict, request_id: str, model: str | None = None, t_ns: int | None = None) -> None:
        topic = exchange_topic(endpoint, "request")
        msg = {"request_id": request_id, "session_id": self.session_id, "endpoint": endpoint, "model": model, "body": body}
        with self._lock:
            ch = self._json_channel(topic, "lgbnd.Request", _REQUEST_SCHEMA)
            self._add(ch, topic, _dumps(msg), t_ns or time.time_ns())

    def log_response(self, endpoint: str, body: Any, request_id: str, status: int = 200, t_ns: int | None = None) -> None:
        topic = exchange_topic(endpoint, "response")
        with self._lock:
            ch = self._json_channel(topic, "lgbnd.Response", _RESPONSE_SCHEMA)
            self._add(ch, topic, _dumps({"request_id": request_id, "status": int(status), "body": body}), t_ns or time.time_ns())

    # -- foxglove ----------------------------------------------------------------------------
    def log_grid(self, which: str, data: np.ndarray, resolution: float, origin, frame_id: str, t_ns: int) -> None:
        """A heightmap (``data[iy][ix]``, rows along y) as a foxglove.Grid with its corner pose."""
        fg = self._fg
        g = fg.Grid()
        _stamp(g, t_ns)
        g.frame_id = frame_id
        _set_pose(g.pose, (origin[0], origin[1], 0.0), (0.0, 0.0, 0.0, 1.0))
        a = np.ascontiguousarray(data, dtype="<f4")
        g.column_count = a.shape[1]
        g.cell_size.x = g.cell_size.y = float(resolution)
        g.row_stride = 4 * a.shape[1]
        g.cell_stride = 4
        g.fields.add(name="height", offset=0, type=fg.Field.FLOAT32)
        g.data = a.tobytes()
        topic = f"/terrain/{which}/grid"
        with self._lock:
            self._add(self._proto_channel(topic, fg.Grid), topic, g.SerializeToString(), t_ns)

    def log_points(self, which: str, points: np.ndarray, frame_id: str, t_ns: int) -> None:
        fg = self._fg
        pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3)[:MAX_CLOUD_POINTS])
        pc = fg.PointCloud()
        _stamp(pc, t_ns)
        pc.frame_id = frame_id
        _set_pose(pc.pose, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        pc.point_stride = 12
        for i, name in enumerate("xyz"):
            pc.fields.add(name=name, offset=4 * i, type=fg.Field.FLOAT32)
        pc.data = pts.tobytes()
        topic = f"/terrain/{which}/points"
        with self._lock:
            self._add(self._proto_channel(topic, fg.PointCloud), topic, pc.SerializeToString(), t_ns)

    def log_heightmap(self, which: str, hm, t_ns: int) -> None:
        """A ``lgbnd_types.Heightmap`` as a Grid plus its surface points (cell centres, NaN skipped)."""
        self.log_grid(which, hm.data, hm.resolution, hm.origin, hm.frame_id, t_ns)
        ny, nx = hm.data.shape
        xs = hm.origin[0] + (np.arange(nx) + 0.5) * hm.resolution
        ys = hm.origin[1] + (np.arange(ny) + 0.5) * hm.resolution
        X, Y = np.meshgrid(xs, ys)
        ok = np.isfinite(hm.data)
        self.log_points(which, np.stack([X[ok], Y[ok], hm.data[ok]], 1), hm.frame_id, t_ns)

    def log_path(self, poses: np.ndarray, frame_id: str, t_ns: int, topic: str = "/tool/path") -> None:
        """Tool poses (T+1, 6: x, y, z, yaw, pitch, roll) as PosesInFrame, plus /tf at both ends."""
        fg = self._fg
        poses = np.asarray(poses, np.float64).reshape(-1, 6)
        msg = fg.PosesInFrame()
        _stamp(msg, t_ns)
        msg.frame_id = frame_id
        for p in poses:
            _set_pose(msg.poses.add(), p[:3], euler_to_quaternion(*p[3:6]).xyzw)
        with self._lock:
            self._add(self._proto_channel(topic, fg.PosesInFrame), topic, msg.SerializeToString(), t_ns)
        if len(poses):
            self.log_transform(frame_id, TOOL_FRAME, poses[0], t_ns)
            if len(poses) > 1:
                self.log_transform(frame_id, TOOL_FRAME, poses[-1], t_ns + 1)

    def log_transform(self, parent: str, child: str, pose6, t_ns: int) -> None:
        fg = self._fg
        tf = fg.FrameTransform()
        _stamp(tf, t_ns)
        tf.parent_frame_id, tf.child_frame_id = parent, child
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in pose6[:3])
        q = euler_to_quaternion(*[float(v) for v in pose6[3:6]]).xyzw
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        with self._lock:
            self._add(self._proto_channel("/tf", fg.FrameTransform), "/tf", tf.SerializeToString(), t_ns)

    # -- one request/response pair ------------------------------------------------------------
    def log_exchange(
        self,
        endpoint: str,
        request: dict,
        response: Any,
        status: int = 200,
        request_id: str | None = None,
        t_request_ns: int | None = None,
        t_response_ns: int | None = None,
        model: str | None = None,
    ) -> str:
        """Log a request body and its response body (both decoded JSON), the terrains they carry
        (before / target from the request, after from the response) and the tool path; then
        flush, so the pair survives a crash. Returns the request id."""
        request_id = request_id or uuid.uuid4().hex
        t0 = t_request_ns or time.time_ns()
        t1 = max(t_response_ns or time.time_ns(), t0 + 2)
        self.log_request(endpoint, request, request_id, model or request.get("model"), t0)
        for which, key in (("before", "terrain"), ("target", "target")):
            self._log_terrain_msg(which, request.get(key), t0)
        if isinstance(request.get("poses"), list):
            self._log_poses(request["poses"], _frame(request.get("terrain")), t0)
        self.log_response(endpoint, response, request_id, status, t1)
        if isinstance(response, dict) and status < 400:
            self._log_terrain_msg("after", response, t1)
            if isinstance(response.get("poses"), list):
                self._log_poses(response["poses"], _frame(response) or _frame(request.get("terrain")), t1)
        self.flush()
        return request_id

    def _log_terrain_msg(self, which: str, msg, t_ns: int) -> None:
        """A TerrainMsg-like dict ({heightmap | cloud}) or a bare HeightmapMsg dict."""
        if not isinstance(msg, dict):
            return
        from lgbnd_client.wire import CloudMsg, HeightmapMsg

        try:
            if isinstance(msg.get("heightmap"), dict):
                self.log_heightmap(which, HeightmapMsg.model_validate(msg["heightmap"]).to_heightmap(), t_ns)
            elif "data" in msg and "resolution" in msg:
                self.log_heightmap(which, HeightmapMsg.model_validate(msg).to_heightmap(), t_ns)
            if isinstance(msg.get("cloud"), dict):
                cloud = CloudMsg.model_validate(msg["cloud"]).to_cloud()
                self.log_points(which, cloud.positions, cloud.frame_id, t_ns)
        except Exception:  # noqa: BLE001 - an invalid terrain is still logged as JSON; skip the visual
            pass

    def _log_poses(self, poses: list, frame_id: str | None, t_ns: int) -> None:
        try:
            arr = np.array([[p["x"], p["y"], p["z"], p.get("yaw", 0.0), p.get("pitch", 0.0), p.get("roll", 0.0)] for p in poses])
        except (KeyError, TypeError):
            return
        self.log_path(arr, frame_id or "world", t_ns)

    def log_outcome(self, outcome: dict, observed, terrain: dict | None = None, t_ns: int | None = None) -> None:
        """A reported plan outcome on ``/lgbnd/outcome`` and the observed terrain (a ``Heightmap`` on the
        plan's target grid) on ``/terrain/observed/*``; then flush, so it survives a crash."""
        t_ns = t_ns or time.time_ns()
        msg = {"session_id": self.session_id, "plan_id": outcome["plan_id"], "outcome": outcome, "terrain": terrain}
        with self._lock:
            ch = self._json_channel(OUTCOME_TOPIC, "lgbnd.Outcome", _OUTCOME_SCHEMA)
            self._add(ch, OUTCOME_TOPIC, _dumps(msg), t_ns)
        self.log_heightmap("observed", observed, t_ns)
        self.flush()

    # -- lifecycle ------------------------------------------------------------------------------
    def flush(self) -> None:
        with self._lock:
            if not self.closed:
                self._w.flush()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._w.finish()
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _frame(msg) -> str | None:
    if not isinstance(msg, dict):
        return None
    for k in ("heightmap", "cloud"):
        if isinstance(msg.get(k), dict) and msg[k].get("frame_id"):
            return msg[k]["frame_id"]
    return msg.get("frame_id")


def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default).encode()


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


CONTINUATION = "~"  # <id>~<n>.mcap continues <id>.mcap; '~' is not allowed in a session id, so no client can collide


def session_files(directory: Path) -> list[Path]:
    return [p for p in directory.glob("*.mcap") if p.is_file()]


class SessionLogManager:
    """Open session logs by id under ``directory`` (``<session_id>.mcap``), within limits.

    ``get(None)`` starts a session with a generated id. Sessions idle for ``idle_close_s`` are
    finished by ``close_idle()`` (call it periodically); ``close_all()`` on shutdown. At most
    ``max_open`` files stay open (the least recently written is finished first); a session that
    comes back after its file was finished, or whose file grew past ``max_file_bytes``, continues
    in ``<session_id>~<n>.mcap``.

    Retention (checked whenever a file is started and by ``close_idle``): finished files older
    than ``max_age_s`` are deleted, then the oldest finished files until the folder holds at
    most ``max_files`` files and ``max_bytes`` bytes. ``None`` (or 0) turns a limit off.
    """

    def __init__(self, directory: str | Path, idle_close_s: float = 300.0, max_open: int = 64,
                 max_files: int | None = 1000, max_bytes: int | None = 1 << 30, max_age_s: float | None = 7 * 86400.0,
                 max_file_bytes: int | None = 64 << 20, **log_kwargs):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.idle_close_s = idle_close_s
        self.max_open = max(1, int(max_open))
        self.max_files = max_files or None
        self.max_bytes = max_bytes or None
        self.max_age_s = max_age_s or None
        self.max_file_bytes = max_file_bytes or None
        self.log_kwargs = log_kwargs
        self._open: dict[str, SessionLog] = {}
        self._lock = threading.Lock()
        self.deleted = 0  # files removed by the retention policy

    def get(self, session_id: str | None = None) -> SessionLog:
        sid = check_session_id(session_id) if session_id else new_session_id()
        with self._lock:
            log = self._open.get(sid)
            if log is not None:
                if self.max_file_bytes is None or _size(log.path) <= self.max_file_bytes:
                    return log
                self._open.pop(sid).close()  # too big: continue in the next part
            if len(self._open) >= self.max_open:
                oldest = min(self._open.values(), key=lambda s: s.last_write)
                self._open.pop(oldest.session_id).close()
            path = self.directory / f"{sid}.mcap"
            n = 1
            while path.exists():
                path = self.directory / f"{sid}{CONTINUATION}{n}.mcap"
                n += 1
            log = SessionLog(path, sid, **self.log_kwargs)
            self._open[sid] = log
            self._enforce_retention()
            return log

    def _enforce_retention(self) -> None:
        """Delete finished files beyond the age / count / size limits, oldest first (lock held)."""
        if self.max_files is None and self.max_bytes is None and self.max_age_s is None:
            return
        busy = {s.path.resolve() for s in self._open.values()}
        files = []
        for p in session_files(self.directory):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            files.append((st.st_mtime, st.st_size, p))
        files.sort()
        count, total = len(files), sum(f[1] for f in files)
        now = time.time()
        for mtime, size, p in files:
            too_old = self.max_age_s is not None and now - mtime > self.max_age_s
            too_many = self.max_files is not None and count > self.max_files
            too_big = self.max_bytes is not None and total > self.max_bytes
            if not (too_old or too_many or too_big):
                break
            if p.resolve() in busy:
                continue
            try:
                p.unlink()
            except FileNotFoundError:
                pass
            count, total = count - 1, total - size
            self.deleted += 1

    def close_idle(self) -> int:
        now = time.monotonic()
        with self._lock:
            idle = [s for s in self._open.values() if now - s.last_write > self.idle_close_s]
            for s in idle:
                self._open.pop(s.session_id).close()
            self._enforce_retention()
        return len(idle)

    def close_all(self) -> None:
        with self._lock:
            for s in self._open.values():
                s.close()
            self._open.clear()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return 0


# -- reading ---------------------------------------------------------------------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"
ENDPOINTS = ("predict", "plan", "plan_job")  # the exchanges the service logs


def check_mcap(path: str | Path) -> Path:
    """``path`` if it starts like an MCAP file; else a ``SessionLogError`` that says so (not "crashed")."""
    path = Path(path)
    if not path.is_file():
        raise SessionLogError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise SessionLogError(f"{path}: not an MCAP file (a session log starts with the MCAP magic bytes)")
    return path


def read_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, message)`` in file order: JSON channels as dicts, protobuf
    channels as foxglove messages. A file whose writer was killed (no summary, a truncated last
    record) yields every message of its complete chunks and then stops."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with open(check_mcap(path), "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        it = reader.iter_messages(topics=topics, log_time_order=False)
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, struct.error):
                return  # the cut-off tail of a file whose writer died
            if channel.message_encoding == "json":
                yield channel.topic, message.log_time, json.loads(message.data)
            else:
                dec = decoders.get(channel.schema_id)
                if dec is None:
                    dec = decoders[channel.schema_id] = factory.decoder_for(channel.message_encoding, schema)
                yield channel.topic, message.log_time, dec(message.data)


def summarize(path: str | Path) -> dict:
    """Topics with schema and message counts, time range, session id, and whether the file was
    finished (has a summary) — what ``lgbnd log info`` prints."""
    from mcap.reader import make_reader

    info: dict = {"path": str(path), "bytes": os.path.getsize(check_mcap(path)), "finished": False}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                info["finished"] = True
                info["chunks"] = st.chunk_count
                info["topics"] = {
                    ch.topic: {
                        "encoding": ch.message_encoding,
                        "schema": summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else None,
                        "messages": st.channel_message_counts.get(cid, 0),
                    }
                    for cid, ch in sorted(summary.channels.items())
                }
                info["start_ns"], info["end_ns"] = st.message_start_time, st.message_end_time
                for m in reader.iter_metadata():
                    if m.name == "lgbnd.session":
                        info["session_id"] = m.metadata.get("session_id")
                if OUTCOME_TOPIC in info["topics"]:
                    info["outcomes"] = outcome_summary(m for _, _, m in read_messages(path, topics=[OUTCOME_TOPIC]))
                return info
    except Exception:  # noqa: BLE001 - an unfinished file: count what can be recovered
        pass
    topics: dict[str, dict] = {}
    t_min = t_max = None
    outcomes = []
    for topic, t, msg in read_messages(path):
        d = topics.setdefault(topic, {"messages": 0})
        d["messages"] += 1
        if topic == OUTCOME_TOPIC:
            outcomes.append(msg)
        t_min = t if t_min is None else min(t_min, t)
        t_max = t if t_max is None else max(t_max, t)
        if "session_id" not in info and isinstance(msg, dict) and msg.get("session_id"):
            info["session_id"] = msg["session_id"]
    info["topics"] = topics
    info["start_ns"], info["end_ns"] = t_min, t_max
    if outcomes:
        info["outcomes"] = outcome_summary(outcomes)
    return info


def outcome_summary(messages) -> dict:
    """What the ``/lgbnd/outcome`` messages of a log say: how many, the mean prediction error and the
    mean predicted and observed gains (m), and the plans that made the terrain worse."""
    rows = [m["outcome"] for m in messages if isinstance(m, dict) and isinstance(m.get("outcome"), dict)]

    def mean(key: str) -> float | None:
        values = [float(r[key]) for r in rows if isinstance(r.get(key), (int, float))]
        return sum(values) / len(values) if values else None

    return {"count": len(rows), "mean_prediction_error": mean("prediction_error"),
            "mean_predicted_gain": mean("predicted_gain"), "mean_observed_gain": mean("observed_gain"),
            "made_worse": [r.get("plan_id") for r in rows if r.get("made_worse")]}
