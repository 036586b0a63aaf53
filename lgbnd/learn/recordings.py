"""ROS 2 recordings (MCAP) -> observed episodes: terrain clouds and tool poses on the model's 0.1 s step.

A recording holds ``sensor_msgs/msg/PointCloud2`` messages of the terrain in some sensor frame and the
robot's transforms on ``/tf`` and ``/tf_static`` (``tf2_msgs/msg/TFMessage``). They are decoded with the
MCAP project's ROS 2 support (``mcap-ros2-support``) from the message definitions the file embeds, so no
ROS install is needed. The import:

1. builds the transform tree (chains of any depth; moving links interpolated, rotations by slerp);
2. samples the tool's pose every ``step`` seconds, from the first cloud on, and gives each frame the cloud
   nearest in time;
3. puts each cloud a frame takes into the world frame at its own stamp, crops it to the workspace, removes
   the points on the scoop's plates (the sensor sees the tool too) and voxel-downsamples it;
4. marks the frames where the scoop touches the terrain and cuts episodes around them.

Every problem that makes a recording unusable is a :class:`RecordingError` with one line naming it, raised
before anything is written. mcap is imported inside the functions: the core imports without it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lgbnd.model.tool import HEAP_MARGIN, ScoopGeometry, inside_bucket, rotation_matrices, to_tool_frame

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
POINT_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField.datatype

# the two message definitions as rosbag2 embeds them (the message, then each type it uses after a '=' line):
# the reader takes them from the recording; writers of recordings (bench/material_finetune.py, tests) use these
_MSGDEF_SEPARATOR = "\n" + "=" * 80 + "\n"
_HEADER_MSGDEF = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_TIME_MSGDEF = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
POINTCLOUD2_MSGDEF = _MSGDEF_SEPARATOR.join([
    "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\n"
    "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
    _HEADER_MSGDEF, _TIME_MSGDEF,
    "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\n"
    "uint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count",
])
TFMESSAGE_MSGDEF = _MSGDEF_SEPARATOR.join([
    "geometry_msgs/TransformStamped[] transforms",
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform",
    _HEADER_MSGDEF, _TIME_MSGDEF,
    "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
    "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
    "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
])


class RecordingError(ValueError):
    """A recording that cannot be imported; the message is one line naming the problem."""


@dataclass(frozen=True)
class ImportSettings:
    cloud_topic: str
    tool_frame: str
    world_frame: str
    step: float = 0.1  # s, the model's time step
    max_gap: float = 0.12  # s, longest allowed gap between clouds or moving transforms (the step plus jitter)
    # world-frame box (x_min, x_max, y_min, y_max, z_min, z_max); None: the tool's x-y path +- workspace_margin
    workspace: tuple[float, ...] | None = None
    workspace_margin: float = 0.2  # m
    tool_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # the scoop tip's pose in --tool-frame
    voxel: float = 0.005  # m, voxel-grid downsampling of each cloud (0: keep every point)
    tool_clearance: float = 0.005  # m, points this close to a plate of the scoop are the scoop itself
    contact_margin: float = 0.005  # m, a scoop particle this far above the terrain's surface touches it
    contact_radius: float = 0.015  # m, x-y radius of the terrain surface under a scoop particle
    pad: float = 0.5  # s, frames kept before the first and after the last contact frame of an episode
    merge: float = 1.0  # s, contact runs closer than this form one episode
    scoop: dict = field(default_factory=lambda: ScoopGeometry().to_dict())

    def __post_init__(self) -> None:
        if self.workspace is not None:
            ws = tuple(float(v) for v in self.workspace)
            if len(ws) != 6 or not all(map(math.isfinite, ws)) or not (ws[0] < ws[1] and ws[2] < ws[3] and ws[4] < ws[5]):
                raise RecordingError(f"--workspace must be XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX with each min < max, got {self.workspace}")
            object.__setattr__(self, "workspace", ws)
        if len(self.tool_offset) != 6 or not all(map(math.isfinite, self.tool_offset)):
            raise RecordingError(f"--tool-offset must be 6 numbers x,y,z,yaw,pitch,roll, got {self.tool_offset}")
        if self.max_gap < self.step:
            raise RecordingError(f"--max-gap {self.max_gap:g} s is shorter than the step {self.step:g} s")


@dataclass
class ObservedEpisode:
    """One episode: T+1 frames ``step`` apart."""

    times: np.ndarray  # (T+1,) s since the recording's first message
    cloud_times: np.ndarray  # (T+1,) s, the stamp of each frame's cloud
    tool_poses: np.ndarray  # (T+1, 6) [x, y, z, yaw, pitch, roll] of the scoop tip, world frame
    clouds: list[np.ndarray]  # T+1 arrays (n_i, 3) float32, world frame
    contact: np.ndarray  # (T+1,) bool, the scoop touches the terrain


@dataclass
class ImportedRecording:
    source: dict  # file name, size, sha256, topics, frames, time span
    settings: ImportSettings
    episodes: list[ObservedEpisode]
    frames: int  # frames sampled over the whole recording


# -- rigid transforms ----------------------------------------------------------------------------
def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions x, y, z, w (ROS order; normalised here) -> (..., 3, 3) rotations."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
    return np.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))


def homogeneous(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rotation, translation, 1.0
    return out


def invert(t: np.ndarray) -> np.ndarray:
    rot_t = np.swapaxes(t[..., :3, :3], -1, -2)
    return homogeneous(rot_t, -(rot_t @ t[..., :3, 3:4])[..., 0])


def pose_matrix(pose) -> np.ndarray:
    """A 6-vector pose [x, y, z, yaw, pitch, roll] -> 4 x 4 (R = Rz(yaw) Ry(pitch) Rx(roll), lgbnd.model.tool)."""
    p = np.asarray(pose, np.float64)
    return homogeneous(rotation_matrices(p[..., 3], p[..., 4], p[..., 5]), p[..., :3])


def matrix_pose(t: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) [x, y, z, yaw, pitch, roll], the inverse of ``pose_matrix``."""
    r = t[..., :3, :3]
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.concatenate([t[..., :3, 3], np.stack([yaw, pitch, roll], -1)], -1)


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical interpolation of (n, 4) unit quaternions at fractions (n,) in [0, 1]."""
    q0, q1 = q0 / np.linalg.norm(q0, axis=1, keepdims=True), q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = (q0 * q1).sum(1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - f, np.sin((1 - f) * theta) / s)
    w1 = np.where(small, f, np.sin(f * theta) / s)
    return w0[:, None] * q0 + w1[:, None] * q1


@dataclass
class _Link:
    parent: str
    times: np.ndarray  # (n,) s; empty for a static link
    translations: np.ndarray  # (n, 3) or (1, 3)
    rotations: np.ndarray  # (n, 4) xyzw or (1, 4)

    @property
    def static(self) -> bool:
        return self.times.size == 0

    def at(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 4, 4) parent <- child at times t (inside [times[0], times[-1]] for a moving link)."""
        if self.static:
            one = homogeneous(quaternion_matrices(self.rotations[0]), self.translations[0])
            return np.broadcast_to(one, (len(t), 4, 4))
        if len(self.times) == 1:
            i = np.zeros(len(t), int)
            f = np.zeros(len(t))
            j = i
        else:
            i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
            j = i + 1
            f = np.clip((t - self.times[i]) / np.maximum(self.times[j] - self.times[i], 1e-12), 0.0, 1.0)
        trans = self.translations[i] + f[:, None] * (self.translations[j] - self.translations[i])
        return homogeneous(quaternion_matrices(slerp(self.rotations[i], self.rotations[j], f)), trans)


class TransformTree:
    """The frames of ``/tf`` and ``/tf_static``: each child frame's link to its parent."""

    def __init__(self) -> None:
        self._static: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        self._moving: dict[str, list[tuple[float, str, np.ndarray, np.ndarray]]] = {}
        self.links: dict[str, _Link] = {}

    def add(self, parent: str, child: str, stamp: float, translation, rotation, static: bool) -> None:
        if static:
            self._static[child] = (parent, np.asarray(translation, float)[None], np.asarray(rotation, float)[None])
        else:
            self._moving.setdefault(child, []).append((stamp, parent, np.asarray(translation, float),
                                                       np.asarray(rotation, float)))

    def finish(self) -> None:
        for child, (parent, trans, rot) in self._static.items():
            self.links[child] = _Link(parent, np.empty(0), trans, rot)
        for child, samples in self._moving.items():
            parents = {s[1] for s in samples}
            if len(parents) > 1:
                raise RecordingError(f"frame {child!r} has several parents on /tf: {', '.join(sorted(parents))}")
            samples.sort(key=lambda s: s[0])
            times = np.array([s[0] for s in samples])
            keep = np.concatenate([[True], np.diff(times) > 0])  # one sample per stamp
            self.links[child] = _Link(samples[0][1], times[keep], np.stack([s[2] for s in samples])[keep],
                                      np.stack([s[3] for s in samples])[keep])

    @property
    def frames(self) -> set[str]:
        return set(self.links) | {link.parent for link in self.links.values()}

    def _ancestors(self, frame: str) -> list[str]:
        out = [frame]
        while out[-1] in self.links and self.links[out[-1]].parent not in out:
            out.append(self.links[out[-1]].parent)
        return out

    def chain(self, frame: str, world: str) -> tuple[list[str], list[str]] | None:
        """The child frames of the links from ``frame`` up to the common ancestor, and from ``world`` up to
        it; None where the two are not connected."""
        up, down = self._ancestors(frame), self._ancestors(world)
        common = next((f for f in up if f in down), None)
        if common is None:
            return None
        return up[: up.index(common)], down[: down.index(common)]

    def moving_links(self, frame: str, world: str) -> list[str]:
        up, down = self.chain(frame, world)
        return [c for c in up + down if not self.links[c].static]

    def span(self, frame: str, world: str) -> tuple[float, float]:
        """Times over which every moving link between ``frame`` and ``world`` has samples (+-inf: all static)."""
        lo, hi = -math.inf, math.inf
        for c in self.moving_links(frame, world):
            lo, hi = max(lo, self.links[c].times[0]), min(hi, self.links[c].times[-1])
        return lo, hi

    def lookup(self, frame: str, world: str, times: np.ndarray) -> np.ndarray:
        """(len(times), 4, 4): points in ``frame`` -> ``world`` at each time."""
        up, down = self.chain(frame, world)
        times = np.asarray(times, np.float64)

        def to_common(children: list[str]) -> np.ndarray:
            t = np.broadcast_to(np.eye(4), (len(times), 4, 4))
            for child in reversed(children):  # common <- ... <- child: the link nearest the common frame first
                t = t @ self.links[child].at(times)
            return t

        return invert(to_common(down)) @ to_common(up)


# -- reading the file ----------------------------------------------------------------------------
def _stamp(header, log_time_ns: int) -> float:
    """A header's stamp in seconds; the log time where the recorder left it zero."""
    s = header.stamp.sec + header.stamp.nanosec * 1e-9
    return s if s > 0 else log_time_ns * 1e-9


def _frame(name: str) -> str:
    return name.lstrip("/")  # tf2 frame ids carry no leading slash; older recorders wrote one


def _short(type_name: str) -> str:
    """'sensor_msgs/msg/PointCloud2' and 'sensor_msgs/PointCloud2' alike -> 'sensor_msgs/PointCloud2'."""
    parts = type_name.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) >= 2 else type_name


def cloud_points(msg) -> np.ndarray:
    """(n, 3) float64 finite x, y, z of a decoded PointCloud2, in its header's frame."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise RecordingError(f"a cloud has no {', '.join(missing)} field (fields: {', '.join(fields) or 'none'})")
    names, formats, offsets = [], [], []
    for n in ("x", "y", "z"):
        kind = POINT_FIELD_DTYPES.get(fields[n].datatype)
        if kind is None:
            raise RecordingError(f"a cloud's {n} field has the unknown PointField datatype {fields[n].datatype}")
        names.append(n)
        formats.append((">" if msg.is_bigendian else "<") + kind)
        offsets.append(fields[n].offset)
    n_points = msg.width * msg.height
    if n_points == 0:
        return np.empty((0, 3))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    data = bytes(msg.data)
    if msg.row_step != msg.width * msg.point_step:  # padded rows: take each row's points
        if len(data) < msg.row_step * (msg.height - 1) + msg.width * msg.point_step:
            raise RecordingError(f"a cloud's data holds {len(data)} bytes, too few for {msg.height} rows of {msg.row_step}")
        data = b"".join(data[r * msg.row_step: r * msg.row_step + msg.width * msg.point_step] for r in range(msg.height))
    if len(data) < n_points * msg.point_step:
        raise RecordingError(f"a cloud's data holds {len(data)} bytes, too few for {n_points} points of {msg.point_step}")
    rec = np.frombuffer(data, dtype=dtype, count=n_points)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    return pts[np.isfinite(pts).all(1)]


def _open_reader(f):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    try:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
    except (McapError, ValueError, EOFError, OSError) as e:
        raise RecordingError(f"not a readable MCAP file ({type(e).__name__}: {e}); a recording cut short is "
                             "repaired by the MCAP CLI's `mcap recover`") from None
    return reader, summary


def check_readable(path: str | Path) -> None:
    """A ``RecordingError`` unless ``path`` opens as an MCAP file (what ``read_recording`` checks first)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no file {str(path)!r}")
    with path.open("rb") as f:
        _open_reader(f)


def _topics(reader, summary) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, message encoding); the whole file is scanned where it was
    written without a summary."""
    out = {}
    if summary is not None and summary.channels:
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out[ch.topic] = (schema.name if schema else "", schema.encoding if schema else "", ch.message_encoding)
        return out
    for schema, ch, _ in reader.iter_messages():
        out.setdefault(ch.topic, (schema.name if schema else "", schema.encoding if schema else "", ch.message_encoding))
    return out


def _check_topic(topics: dict, topic: str, want: str) -> None:
    name, schema_encoding, message_encoding = topics[topic]
    if _short(name) != _short(want):
        raise RecordingError(f"topic {topic} carries {name or 'messages without a schema'}, not {want}")
    if message_encoding != "cdr" or schema_encoding != "ros2msg":
        raise RecordingError(f"topic {topic} is encoded as {message_encoding!r} with a {schema_encoding!r} schema; "
                             "only ROS 2 CDR with ros2msg definitions is read")


def _decoded(path: Path, topics: list[str]):
    """(channel, message, decoded) of ``topics`` in log-time order; a damaged file is one RecordingError."""
    from mcap.exceptions import McapError

    with path.open("rb") as f:
        reader, _ = _open_reader(f)
        try:
            for _, channel, message, msg in reader.iter_decoded_messages(topics=topics):
                yield channel, message, msg
        except (McapError, ValueError, EOFError, IndexError, KeyError, AttributeError) as e:
            raise RecordingError(f"cannot decode {path.name} ({type(e).__name__}: {e})") from None


def read_recording(path: Path, settings: ImportSettings):
    """(clouds [(stamp, frame)] in file order, TransformTree, first log time s, source dict) from an MCAP file.

    Only the clouds' stamps and frames are kept here: a depth camera's clouds (300,000 points at 30 Hz)
    do not fit in memory together, so ``cloud_messages`` reads the ones the frames use again."""
    from mcap.exceptions import McapError

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no file {str(path)!r}")
    with path.open("rb") as f:
        reader, summary = _open_reader(f)
        try:
            topics = _topics(reader, summary)
        except (McapError, ValueError, EOFError) as e:
            raise RecordingError(f"the MCAP file is damaged ({type(e).__name__}: {e})") from None
    if settings.cloud_topic not in topics:
        clouds = sorted(t for t, v in topics.items() if _short(v[0]) == _short(CLOUD_TYPE))
        raise RecordingError(f"no topic {settings.cloud_topic} in {path.name} (PointCloud2 topics: "
                             f"{', '.join(clouds) or 'none'})")
    _check_topic(topics, settings.cloud_topic, CLOUD_TYPE)
    tf_topics = [t for t in TF_TOPICS if t in topics]
    if not tf_topics:
        raise RecordingError(f"no /tf or /tf_static topic in {path.name}: the tool's and the sensor's "
                             "transforms are needed")
    for t in tf_topics:
        _check_topic(topics, t, TF_TYPE)
    tree, clouds, first = TransformTree(), [], None
    for channel, message, msg in _decoded(path, [settings.cloud_topic, *tf_topics]):
        first = message.log_time * 1e-9 if first is None else min(first, message.log_time * 1e-9)
        if channel.topic == settings.cloud_topic:
            clouds.append((_stamp(msg.header, message.log_time), _frame(msg.header.frame_id)))
            continue
        for tr in msg.transforms:
            q = tr.transform.rotation
            tree.add(_frame(tr.header.frame_id), _frame(tr.child_frame_id), _stamp(tr.header, message.log_time),
                     (tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z),
                     (q.x, q.y, q.z, q.w), static=channel.topic == "/tf_static")
    tree.finish()
    if not clouds:
        raise RecordingError(f"topic {settings.cloud_topic} holds no messages")
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    source = {"file": path.name, "bytes": path.stat().st_size, "sha256": digest.hexdigest(),
              "cloud_topic": settings.cloud_topic, "tf_topics": tf_topics, "tool_frame": settings.tool_frame,
              "world_frame": settings.world_frame, "clouds": len(clouds)}
    return clouds, tree, first, source


def cloud_messages(path: Path, topic: str, wanted: set[int]):
    """(index in file order, points (n, 3) in the sensor frame) of the clouds on ``topic`` listed in ``wanted``."""
    i = -1
    for _, _, msg in _decoded(Path(path), [topic]):
        i += 1
        if i in wanted:
            try:
                yield i, cloud_points(msg)
            except RecordingError as e:
                raise RecordingError(f"{topic}: {e}") from None


# -- clouds and contact --------------------------------------------------------------------------
def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """The mean point of each occupied ``voxel``-sized cube (0: the points as they are)."""
    if voxel <= 0 or len(points) == 0:
        return points
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(0)
    extent = cells.max(0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]  # one integer per voxel: a 1-D unique
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)], 1)
    return sums / counts[:, None]


def on_scoop(points: np.ndarray, pose: np.ndarray, scoop: ScoopGeometry, clearance: float) -> np.ndarray:
    """Mask of world points within ``clearance`` of one of the scoop's plates: the sensor seeing the tool."""
    p = to_tool_frame(points, np.asarray(pose, np.float64))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    w, length, h, c = scoop.width / 2, scoop.length, scoop.wall_height, clearance
    along_x = (x >= -length - c) & (x <= c)
    across = np.abs(y) <= w + c
    upright = (z >= -c) & (z <= h + c)
    bottom = (np.abs(z) <= c) & along_x & across
    back = (np.abs(x + length) <= c) & across & upright
    sides = (np.abs(np.abs(y) - w) <= c) & along_x & upright
    return bottom | back | sides


def touches(cloud: np.ndarray, pose: np.ndarray, scoop: ScoopGeometry, settings: ImportSettings) -> bool:
    """Whether a scoop particle lies below the terrain's surface around it (plus the contact margin).

    What the scoop holds rides with it and is not the terrain it touches, so points inside the bucket
    are left out."""
    from scipy.spatial import cKDTree

    if len(cloud) == 0:
        return False
    local = to_tool_frame(cloud, np.asarray(pose, np.float64))
    ground = cloud[~inside_bucket(local, scoop, settings.tool_clearance, HEAP_MARGIN)]
    if len(ground) == 0:
        return False
    tool = (rotation_matrices(*pose[3:]) @ scoop.surface_points().T).T + pose[:3]
    near = cKDTree(ground[:, :2]).query_ball_point(tool[:, :2], settings.contact_radius)
    return any(idx and tool[i, 2] <= ground[idx, 2].max() + settings.contact_margin for i, idx in enumerate(near))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1))


def episode_spans(contact: np.ndarray, pad: int, merge: int) -> list[tuple[int, int]]:
    """Frame spans (first, last) of the episodes: runs of contact closer than ``merge`` frames joined, each
    padded by ``pad`` frames on both sides (within the recording), overlapping spans joined."""
    spans: list[list[int]] = []
    for a, b in _runs(contact):
        if spans and a - spans[-1][1] <= merge:
            spans[-1][1] = b
        else:
            spans.append([a, b])
    out: list[list[int]] = []
    for a, b in spans:
        a, b = max(0, a - pad), min(len(contact) - 1, b + pad)
        if out and a <= out[-1][1]:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


# -- the import ----------------------------------------------------------------------------------
def _first_gap(times: np.ndarray, lo: float, hi: float, max_gap: float) -> tuple[float, float] | None:
    """(start, length) of the first gap longer than ``max_gap`` between samples covering [lo, hi]."""
    inside = times[(times >= lo) & (times <= hi)]
    before, after = times[times < lo], times[times > hi]
    t = np.concatenate([before[-1:], inside, after[:1]])
    gaps = np.diff(t)
    bad = np.nonzero(gaps > max_gap + 1e-9)[0]
    return (float(t[bad[0]]), float(gaps[bad[0]])) if bad.size else None


def import_recording(path: str | Path, settings: ImportSettings) -> ImportedRecording:
    clouds, tree, t_ref, source = read_recording(Path(path), settings)
    tool, world = settings.tool_frame, settings.world_frame
    frames = tree.frames
    for name, what in ((tool, "tool"), (world, "world")):
        if name not in frames:
            raise RecordingError(f"the {what} frame {name!r} appears in no transform on /tf or /tf_static (frames: "
                                 f"{', '.join(sorted(frames)) or 'none'})")
    if tree.chain(tool, world) is None:
        raise RecordingError(f"no transform from the tool frame {tool!r} to the world frame {world!r} "
                             "(they are in separate trees of /tf and /tf_static)")
    sensors = sorted({c[1] for c in clouds})
    for s in sensors:
        if s not in frames or tree.chain(s, world) is None:
            raise RecordingError(f"no transform from the cloud's frame {s!r} ({settings.cloud_topic}) to the world "
                                 f"frame {world!r}")
    tool_lo, tool_hi = tree.span(tool, world)
    # clouds whose sensor's and tool's transforms are known at their stamp, in time order: (stamp, frame, index)
    spans = {s: tree.span(s, world) for s in sensors}
    usable = sorted((stamp, frame, i) for i, (stamp, frame) in enumerate(clouds)
                    if spans[frame][0] <= stamp <= spans[frame][1] and tool_lo <= stamp <= tool_hi)
    if not usable:
        raise RecordingError(f"no cloud on {settings.cloud_topic} falls where the transform from {tool!r} to {world!r} "
                             f"is known ({_rel(tool_lo, t_ref)} to {_rel(tool_hi, t_ref)} s)")
    stamps = np.array([c[0] for c in usable])
    lo, hi = stamps[0], stamps[-1]
    gap = _first_gap(stamps, lo, hi, settings.max_gap)
    if gap:
        raise RecordingError(f"a gap of {gap[1]:.3f} s between clouds on {settings.cloud_topic} at {_rel(gap[0], t_ref)} s, "
                             f"longer than the {settings.step:g} s step (--max-gap {settings.max_gap:g})")
    for child in tree.moving_links(tool, world) + [c for s in sensors for c in tree.moving_links(s, world)]:
        link = tree.links[child]
        gap = _first_gap(link.times, lo, hi, settings.max_gap)
        if gap:
            raise RecordingError(f"a gap of {gap[1]:.3f} s in the transform {link.parent} -> {child} at "
                                 f"{_rel(gap[0], t_ref)} s, longer than the {settings.step:g} s step "
                                 f"(--max-gap {settings.max_gap:g})")
    n_frames = int(math.floor((hi - lo) / settings.step + 1e-6)) + 1
    times = lo + settings.step * np.arange(n_frames)
    offset = pose_matrix(settings.tool_offset)
    tool_poses = matrix_pose(tree.lookup(tool, world, times) @ offset)
    tool_poses[:, 3:] = np.unwrap(tool_poses[:, 3:], axis=0)  # no 2 pi jumps between steps
    nearest = np.abs(stamps[None, :] - times[:, None]).argmin(1)
    scoop = ScoopGeometry(**settings.scoop)
    workspace = settings.workspace
    if workspace is None:
        m = settings.workspace_margin
        (x0, y0), (x1, y1) = tool_poses[:, :2].min(0), tool_poses[:, :2].max(0)
        workspace = (x0 - m, x1 + m, y0 - m, y1 + m, -math.inf, math.inf)
    ws = np.asarray(workspace)
    world_clouds: dict[int, np.ndarray] = {}  # by position in ``usable``: world frame, cropped, without the scoop
    position = {index: k for k, (_, _, index) in enumerate(usable)}
    for index, pts in cloud_messages(path, settings.cloud_topic, {usable[i][2] for i in set(nearest.tolist())}):
        stamp, sensor, _ = usable[position[index]]
        t = tree.lookup(sensor, world, np.array([stamp]))[0]
        p = pts @ t[:3, :3].T + t[:3, 3]
        p = p[(p[:, 0] >= ws[0]) & (p[:, 0] <= ws[1]) & (p[:, 1] >= ws[2]) & (p[:, 1] <= ws[3])
              & (p[:, 2] >= ws[4]) & (p[:, 2] <= ws[5])]
        pose_then = matrix_pose(tree.lookup(tool, world, np.array([stamp]))[0] @ offset)  # the scoop as the sensor saw it
        p = p[~on_scoop(p, pose_then, scoop, settings.tool_clearance)]
        world_clouds[position[index]] = voxel_downsample(p, settings.voxel).astype(np.float32)
    contact = np.array([touches(world_clouds[i].astype(np.float64), tool_poses[k], scoop, settings)
                        for k, i in enumerate(nearest)])
    if not contact.any():
        raise RecordingError(f"no tool contact: the scoop at {tool!r} never touches the terrain seen on "
                             f"{settings.cloud_topic} ({n_frames} frames; check --tool-frame, --tool-offset and "
                             "--workspace)")
    pad, merge = (int(round(v / settings.step)) for v in (settings.pad, settings.merge))
    episodes = []
    for a, b in episode_spans(contact, pad, merge):
        sel = np.arange(a, b + 1)
        episodes.append(ObservedEpisode(times=times[sel] - t_ref, cloud_times=stamps[nearest[sel]] - t_ref,
                                        tool_poses=tool_poses[sel], clouds=[world_clouds[i] for i in nearest[sel]],
                                        contact=contact[sel]))
    source.update({"start_s": float(lo - t_ref), "end_s": float(hi - t_ref), "first_log_time_s": float(t_ref),
                   "sensor_frames": sensors, "workspace": [float(v) for v in workspace]})
    return ImportedRecording(source=source, settings=settings, episodes=episodes, frames=n_frames)


def _rel(t: float, t_ref: float) -> str:
    return f"{t - t_ref:.2f}" if math.isfinite(t) else ("-inf" if t < 0 else "inf")


def settings_dict(settings: ImportSettings) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()}
