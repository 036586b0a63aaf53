"""Session logs -> observed episodes: the plans a client executed and the terrain it observed after each.

``lgbnd data import SESSION.mcap --out DIR`` (the ``lgbnd.importers`` entry point ``session-log``: the
core's ``lgbnd data import`` knows no session log, it asks this module whether a file is one) writes the
dataset format of ROS 2 recordings (``lgbnd.learn.observed``), so ``lgbnd train finetune --data DIR``
reads it unchanged. A file is a session log when it is an MCAP file written with the service's profile
(``session_log.PROFILE``); the topics and the terrain messages are read as ``session_log`` writes them.

Each plan (``/lgbnd/plan`` or ``/lgbnd/plan_job`` exchange) with an outcome (``/lgbnd/outcome``, quoting
the plan's id) is one episode of ``2 REST + N + 1`` frames at the model's 0.1 s step, N being the longest
such plan's steps in the file::

    frames 0 .. REST            the tool at the plan's first pose; the cloud: the plan request's terrain
    frames REST+1 .. REST+T-1   the plan's poses (T steps); no cloud (none was observed)
    frame  REST+T               the plan's last pose; the cloud: the outcome's observed terrain
    frames .. REST+N            the tool at rest at its last pose; no cloud
    frames REST+N+1 .. 2REST+N  the tool at rest at its last pose; the observed terrain

The tool rests before the plan as the model's own rollouts assume (the first pose repeated as history)
and after it until the terrain is observed. Every episode has the same length, so ``lgbnd train finetune
--horizon N+REST`` (printed by the import) makes each window of a model with history H <= REST roll one
whole plan out, from the terrain it was planned on, and compare with the terrain observed after it. A
frame without a cloud is neither a window's start nor its end then (with other horizons, windows that
start or end on one are skipped). A heightmap terrain becomes its surface (points on a lattice of at most
5 mm at each cell's height); a cloud terrain is kept as sent. A dump's request carries what the scoop
holds inside the bucket at ``tool_pose``; those points are carried rigidly to the plan's first pose, as
the planner's rollouts carry them.

Skipped, and counted: plans without an outcome, plans to do nothing (and those the service answered with
an error), plans predicted to end with material in the scoop (``state_after`` "holding": an outcome's
terrain leaves out what the scoop holds, so the last cloud could not show it and fine-tuning would read it
as spilled), and outcomes logged without their terrain. A file that is no MCAP, a session log with no
outcome (or none that can be imported) and an outcome whose plan is not in the file are a
``SessionImportError`` with one line, raised before anything is written.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import mcap_protobuf.decoder  # noqa: F401 - read_messages' decoder: without the service extra this module does not load
import numpy as np
from mcap.reader import make_reader

from lgbnd_service.session_log import (
    MCAP_MAGIC,
    OUTCOME_TOPIC,
    PROFILE,
    TOOL_FRAME,
    check_mcap,
    exchange_topic,
    read_messages,
)

REST = 4  # frames the tool rests before and after a plan: models of history <= REST (the shipped ones: 3)
SURFACE_SPACING = 0.005  # m, the lattice a heightmap's surface is sampled on (the recordings' 5 mm voxels)
MAX_SURFACE_POINTS = 2_000_000  # a huge heightmap is sampled more coarsely (one point per cell at least)
PLAN_ENDPOINTS = ("plan", "plan_job")  # the exchanges of session_log.ENDPOINTS that answer plans
SKIPS = {  # reason -> the words the import prints
    "no_outcome": "without an outcome",
    "do_nothing": "to do nothing",
    "error": "answered with an error",
    "holding_after": "ending with material in the scoop",
    "no_terrain": "with an outcome logged without its terrain",
}


class SessionImportError(ValueError):
    """A session log that cannot be imported; the message is one line naming the problem."""


def is_session_log(path: str | Path) -> bool:
    """Whether ``path`` is an MCAP file written by the service's session log (its header's profile)."""
    try:
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return False
            f.seek(0)
            return make_reader(f).get_header().profile == PROFILE
    except Exception:  # noqa: BLE001 - unreadable: not a session log this importer takes
        return False


@dataclass
class _Plan:
    plan_id: str
    endpoint: str
    request: dict | None = None
    request_ns: int | None = None
    response: dict | None = None  # {request_id, status, body}
    response_ns: int | None = None
    outcomes: list = field(default_factory=list)  # (log time ns, message)


def read_session(path: Path) -> tuple[dict[str, _Plan], list[tuple[int, dict]], int, str | None]:
    """(plans by id in logged order, outcomes [(ns, message)], first log time ns, session id)."""
    check_mcap(path)
    topics = {exchange_topic(e, k): (e, k) for e in PLAN_ENDPOINTS for k in ("request", "response")}
    plans: dict[str, _Plan] = {}
    outcomes: list[tuple[int, dict]] = []
    first, session = None, None
    for topic, t, msg in read_messages(path, topics=[*topics, OUTCOME_TOPIC]):
        first = t if first is None else min(first, t)
        if not isinstance(msg, dict):
            continue
        session = session or msg.get("session_id")
        if topic == OUTCOME_TOPIC:
            outcomes.append((t, msg))
            continue
        endpoint, kind = topics[topic]
        rid = str(msg.get("request_id"))
        plan = plans.setdefault(rid, _Plan(rid, endpoint))
        if kind == "request":
            plan.request, plan.request_ns = msg.get("body"), t
        else:
            plan.response, plan.response_ns = msg, t
    return plans, outcomes, first or 0, session


# -- terrains --------------------------------------------------------------------------------------
def heightmap_surface(hm, spacing: float = SURFACE_SPACING, max_points: int = MAX_SURFACE_POINTS) -> np.ndarray:
    """(n, 3) points of a heightmap's surface: an n x n lattice inside each known cell (at most ``spacing``
    apart), each at its cell's height, so the max-z rendering on the heightmap's grid is the heightmap."""
    data = np.asarray(hm.data, np.float64)
    iy, ix = np.nonzero(np.isfinite(data))
    if iy.size == 0:
        return np.empty((0, 3))
    n = max(1, math.ceil(hm.resolution / spacing - 1e-9))
    n = max(1, min(n, int(math.sqrt(max_points / iy.size))))
    sub = (np.arange(n) + 0.5) / n * hm.resolution
    x = hm.origin[0] + ix[:, None, None] * hm.resolution + sub[None, None, :]
    y = hm.origin[1] + iy[:, None, None] * hm.resolution + sub[None, :, None]
    shape = (iy.size, n, n)
    z = np.broadcast_to(data[iy, ix][:, None, None], shape)
    return np.stack([np.broadcast_to(x, shape), np.broadcast_to(y, shape), z], -1).reshape(-1, 3)


def terrain_points(msg, what: str) -> tuple[np.ndarray, str, str]:
    """(points (n, 3) float64, frame id, "heightmap" | "cloud") of a logged terrain message."""
    from lgbnd_client.wire import TerrainMsg, WireError

    try:
        terrain = TerrainMsg.model_validate(msg)
        if terrain.heightmap is not None:
            hm = terrain.heightmap.to_heightmap(f"{what}.heightmap")
            return heightmap_surface(hm), hm.frame_id, "heightmap"
        cloud = terrain.cloud.to_cloud(f"{what}.cloud")
        return np.asarray(cloud.positions, np.float64), cloud.frame_id, "cloud"
    except WireError as e:
        raise SessionImportError(f"{what}: {e}") from None
    except ValueError as e:  # pydantic's ValidationError
        raise SessionImportError(f"{what} is no terrain message ({str(e).splitlines()[0]})") from None


def _poses(poses: list, what: str) -> np.ndarray:
    from lgbnd_client.wire import PoseMsg, poses_to_array

    try:
        return poses_to_array([PoseMsg.model_validate(p) for p in poses])
    except ValueError as e:
        raise SessionImportError(f"{what}: a pose that is no pose message ({str(e).splitlines()[0]})") from None


# -- the import ------------------------------------------------------------------------------------
@dataclass
class _Kept:
    plan: _Plan
    poses: np.ndarray  # (T+1, 6)
    before: np.ndarray
    after: np.ndarray
    frame_id: str
    kinds: tuple[str, str]
    outcome_ns: int
    outcome: dict


def _check_plan_ids(plans: dict[str, _Plan], outcomes: list[tuple[int, dict]], name: str) -> None:
    for k, (_, msg) in enumerate(outcomes):
        pid = msg.get("plan_id")
        plan = plans.get(str(pid))
        if plan is None or plan.request is None or plan.response is None:
            what = "no plan" if plan is None else "no plan request" if plan.request is None else "no plan answer"
            raise SessionImportError(
                f"{name}: the outcome reported for plan {pid} (outcome {k + 1} of {len(outcomes)}) has {what} with "
                f"that id in the file (a session continued in another part, <session>~N.mcap, keeps each plan in "
                "the part that answered it)")


def import_session(path: str | Path):
    """An ``ImportedRecording`` (``lgbnd.learn.recordings``) of a session log's plan outcomes, and the skip
    counts; every check before anything is written."""
    from lgbnd.learn.recordings import ImportedRecording, ImportSettings, ObservedEpisode, touches
    from lgbnd.model.tool import ScoopGeometry, carry, held_mask

    path = Path(path)
    plans, outcomes, first_ns, session = read_session(path)
    if not outcomes:
        raise SessionImportError(f"{path.name}: no plan outcome in this session log (a client reports one with "
                                 f"POST /v1/sessions/{{id}}/outcome after executing a plan), so no episode to import")
    _check_plan_ids(plans, outcomes, path.name)
    by_plan: dict[str, list] = {}
    for t, msg in outcomes:
        by_plan.setdefault(str(msg["plan_id"]), []).append((t, msg))
    scoop = ScoopGeometry()
    skipped = {k: 0 for k in SKIPS}
    kept: list[_Kept] = []
    for pid, plan in plans.items():
        if plan.request is None or plan.response is None:
            continue  # a request whose answer the log lost (a killed server): no plan, and no outcome quotes it
        body = plan.response.get("body")
        if int(plan.response.get("status", 200)) >= 400 or not isinstance(body, dict):
            skipped["error"] += 1
            continue
        if body.get("verdict") != "improves" or len(body.get("poses") or []) < 2:
            skipped["do_nothing"] += 1
            continue
        if pid not in by_plan:
            skipped["no_outcome"] += 1
            continue
        if body.get("state_after") == "holding":
            skipped["holding_after"] += 1
            continue
        outcome_ns, msg = by_plan[pid][0]  # the service takes one report per plan
        if not isinstance(msg.get("terrain"), dict):
            skipped["no_terrain"] += 1
            continue
        poses = _poses(body["poses"], f"plan {pid}")
        before, frame_id, kind_before = terrain_points(plan.request.get("terrain"), f"plan {pid}'s terrain")
        after, frame_after, kind_after = terrain_points(msg["terrain"], f"the outcome of plan {pid}")
        if frame_after != frame_id:
            raise SessionImportError(f"{path.name}: the outcome of plan {pid} is in frame {frame_after!r}, the plan "
                                     f"in {frame_id!r}")
        tool_pose = plan.request.get("tool_pose")
        if plan.request.get("scoop") == "holding" and isinstance(tool_pose, dict):  # a dump: what the scoop holds
            at = _poses([tool_pose], f"plan {pid}'s tool_pose")[0]
            held = held_mask(before, at, scoop)
            before = np.concatenate([before[~held], carry(before[held], at, poses[0])])
        kept.append(_Kept(plan, poses, before, after, frame_id, (kind_before, kind_after), outcome_ns, msg["outcome"]))
    if not kept:
        why = ", ".join(f"{n} {SKIPS[k]}" for k, n in skipped.items() if n)
        raise SessionImportError(f"{path.name}: none of its {len(outcomes)} plan outcomes can be imported "
                                 f"(plans {why})")
    steps = [len(k.poses) - 1 for k in kept]
    longest = max(steps)
    n_frames = 2 * REST + longest + 1
    frames = sorted({k.frame_id for k in kept})
    settings = ImportSettings(cloud_topic=OUTCOME_TOPIC, tool_frame=TOOL_FRAME, world_frame=", ".join(frames))
    empty = np.empty((0, 3), np.float32)
    episodes, described = [], []
    step = settings.step
    for k, t in zip(kept, steps):
        before, after = k.before.astype(np.float32), k.after.astype(np.float32)
        tail = REST + longest - t  # frames after the plan's last pose
        tool = np.concatenate([np.repeat(k.poses[:1], REST, 0), k.poses, np.repeat(k.poses[-1:], tail, 0)])
        after_frames = [REST + t] + list(range(REST + longest + 1, n_frames))
        clouds = [empty] * n_frames
        cloud_times = np.full(n_frames, np.nan)
        for f in range(REST + 1):
            clouds[f], cloud_times[f] = before, (k.plan.request_ns - first_ns) * 1e-9
        for f in after_frames:
            clouds[f], cloud_times[f] = after, (k.outcome_ns - first_ns) * 1e-9
        # contact: the scoop below the surface of the terrain before (the plan's poses) or after it (the rest after)
        contact = np.zeros(n_frames, bool)
        for f in range(REST + t + 1):
            contact[f] = touches(k.before, tool[f], scoop, settings)
        contact[REST + t:] = touches(k.after, tool[-1], scoop, settings)
        start = (k.plan.response_ns - first_ns) * 1e-9  # the plan was answered: it executes from here
        episodes.append(ObservedEpisode(times=start + step * (np.arange(n_frames) - REST), cloud_times=cloud_times,
                                        tool_poses=tool, clouds=clouds, contact=contact))
        body = k.plan.response["body"]
        described.append({"plan_id": k.plan.plan_id, "endpoint": k.plan.endpoint, "model": body.get("model"),
                          "family": body.get("family"), "steps": t, "frame_id": k.frame_id,
                          "terrain_before": k.kinds[0], "terrain_after": k.kinds[1],
                          "scoop": k.plan.request.get("scoop", "empty"), "outcome": k.outcome})
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    source = {"file": path.name, "bytes": path.stat().st_size, "sha256": digest.hexdigest(), "kind": "session-log",
              "session_id": session, "cloud_topic": f"{exchange_topic('plan', 'request')} + {OUTCOME_TOPIC}",
              "tool_frame": TOOL_FRAME, "world_frame": settings.world_frame, "plans": len(plans),
              "outcomes": len(outcomes), "skipped": {k: n for k, n in skipped.items() if n}, "rest_frames": REST,
              "longest_plan_steps": longest, "horizon": longest + REST, "episodes": described}
    return ImportedRecording(source=source, settings=settings, episodes=episodes, frames=n_frames * len(episodes)), skipped


def import_settings() -> dict:
    from lgbnd.model.tool import ScoopGeometry

    return {"kind": "session-log", "step": 0.1, "rest_frames": REST, "surface_spacing": SURFACE_SPACING,
            "scoop": ScoopGeometry().to_dict()}


class SessionLogImporter:
    """``lgbnd data import`` of a session log (the core's ``lgbnd.cli.data`` importer protocol)."""

    what = "a session log of the planning service"

    def claims(self, path) -> bool:
        return is_session_log(path)

    def run(self, path, out) -> str:
        from lgbnd.learn.observed import write_observed

        imported, skipped = import_session(path)
        write_observed(out, imported, import_settings())
        s = imported.source
        steps = [e["steps"] for e in s["episodes"]]
        skips = ", ".join(f"{n} {SKIPS[k]}" for k, n in skipped.items() if n) or "none"
        return (f"{path}: {len(steps)} episodes from plan outcomes (plans of {min(steps)}-{max(steps)} steps, "
                f"{imported.frames} frames at 0.1 s); plans skipped: {skips} -> {out}; fine-tune with "
                f"--horizon {s['horizon']}")


SESSION_LOGS = SessionLogImporter()
