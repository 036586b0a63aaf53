"""On-disk format of observed episodes (``lgbnd data import``): real point clouds beside simulated particles.

An observed cloud has no particle identities across frames and a different number of points in every frame,
so an episode stores its frames' clouds one after the other with their offsets. Layout of a dataset folder
(one per recording)::

    dataset.json              format, the recording (file, sha256, topics, frames, time span), import settings
    shards/recording.npz      the episodes, np.savez_compressed
    shards/recording.json     sidecar: per-episode frames, contact frames and points per frame
    manifest.json             the sidecar's episodes and totals, as the simulator's manifest has them

Arrays of episode ``k`` (T+1 frames at the model's 0.1 s step, world frame, metres):

    e{k}_points       (P, 3)   float32  every frame's cloud, concatenated in frame order
    e{k}_offsets      (T+2,)   int64    frame f's cloud is points[offsets[f]:offsets[f+1]]
    e{k}_tool_poses   (T+1, 6) float64  scoop tip pose [x, y, z, yaw, pitch, roll] (as the simulator's)
    e{k}_times        (T+1,)   float64  s since the recording's first message
    e{k}_cloud_times  (T+1,)   float64  s, the stamp of the cloud each frame took (the nearest one)
    e{k}_contact      (T+1,)   bool     the scoop touches the terrain

``lgbnd train finetune --data DIR`` reads these (and folders of them); training dynamics needs correspondences
and refuses them.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np

from lgbnd.sim.dataset import OBSERVED_FORMAT, _atomic_write_bytes, data_dirs, write_json

SHARD = "shards/recording"


def is_observed(data: str | os.PathLike) -> bool:
    """Whether the dataset folders ``data`` names hold observed clouds; a ValueError where they mix kinds."""
    kinds = set()
    for folder in data_dirs(data):
        try:
            kinds.add(json.loads((folder / "dataset.json").read_text()).get("format") == OBSERVED_FORMAT)
        except (OSError, ValueError):
            kinds.add(False)  # no dataset.json: a simulated folder's reader says what is missing
    if len(kinds) > 1:
        raise ValueError(f"{data}: mixes observed (lgbnd data import) and simulated datasets; fine-tune on one kind")
    return kinds.pop()


def _episode_meta(k: int, stem: str, ep) -> dict:
    counts = np.array([len(c) for c in ep.clouds])
    return {"id": f"{stem}-{k}", "index": k, "mode": "observed", "family": "observed", "ok": True, "reasons": [],
            "n_frames": len(ep.times), "contact_frames": int(ep.contact.sum()),
            "start_s": float(ep.times[0]), "end_s": float(ep.times[-1]),
            "points_per_frame": {"min": int(counts.min()), "median": float(np.median(counts)), "max": int(counts.max())}}


def write_observed(out: str | os.PathLike, imported, settings: dict) -> dict:
    """Write an imported recording as a dataset folder; returns its manifest.

    The folder is written next to ``out`` and moved there whole, so a failure leaves nothing half-written.
    ``out`` must be new, empty, or an earlier import (replaced)."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        try:
            earlier = json.loads((out / "dataset.json").read_text()).get("format")
        except (OSError, ValueError):
            earlier = None
        if earlier != OBSERVED_FORMAT:
            raise ValueError(f"--out {out} exists and holds something other than an imported recording; "
                             "give a new or empty folder")
    stem = Path(imported.source["file"]).stem
    staging = out.parent / f".{out.name}.importing"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        arrays, episodes = {}, []
        for k, ep in enumerate(imported.episodes):
            counts = np.array([len(c) for c in ep.clouds], np.int64)
            arrays[f"e{k}_points"] = np.concatenate(ep.clouds).astype(np.float32)
            arrays[f"e{k}_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            arrays[f"e{k}_tool_poses"] = ep.tool_poses.astype(np.float64)
            arrays[f"e{k}_times"] = ep.times.astype(np.float64)
            arrays[f"e{k}_cloud_times"] = ep.cloud_times.astype(np.float64)
            arrays[f"e{k}_contact"] = ep.contact.astype(bool)
            episodes.append(_episode_meta(k, stem, ep))
        npz = staging / f"{SHARD}.npz"
        _atomic_write_bytes(npz, lambda f: np.savez_compressed(f, **arrays))
        sidecar = {"format": OBSERVED_FORMAT, "file": f"{SHARD}.npz", "bytes": npz.stat().st_size,
                   "recording": imported.source, "episodes": episodes}
        write_json(staging / f"{SHARD}.json", sidecar)
        write_json(staging / "dataset.json", {"format": OBSERVED_FORMAT, "source": imported.source, "settings": settings})
        manifest = {
            "format": OBSERVED_FORMAT, "source": imported.source, "settings": settings,
            "totals": {"recordings": 1, "episodes": len(episodes), "ok": len(episodes), "flagged": 0,
                       "frames": sum(e["n_frames"] for e in episodes), "frames_sampled": imported.frames,
                       "contact_frames": sum(e["contact_frames"] for e in episodes),
                       "by_mode": {"observed": len(episodes)}, "bytes": sidecar["bytes"]},
            "shards": [{"file": sidecar["file"], "bytes": sidecar["bytes"], "recording": imported.source,
                        "episodes": episodes}],
        }
        write_json(staging / "manifest.json", manifest)
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return manifest


def recordings_of(data: str | os.PathLike) -> list[dict]:
    """The recording each observed dataset folder under ``data`` was imported from (its ``dataset.json`` source)."""
    return [json.loads((folder / "dataset.json").read_text())["source"] for folder in data_dirs(data)]


class ObservedReader:
    """Windows of H history + n future frames of observed episodes, one folder's shard in memory at a time.

    Each window is a dict: ``clouds`` (H+n arrays (n_i, 3) float32), ``tool_poses`` (H+n, 6) float64,
    ``history`` H, ``episode`` id and ``start`` frame."""

    def __init__(self, data: str | os.PathLike, history: int = 3, future: int = 1, stride: int = 1,
                 shuffle: bool = False, seed: int = 0):
        if history < 1 or future < 1 or stride < 1:
            raise ValueError(f"history, future and stride must be >= 1, got {history}, {future}, {stride}")
        self.data_dir = data
        self.shards = []
        for folder in data_dirs(data):
            mpath = folder / "manifest.json"
            if not mpath.exists():
                raise FileNotFoundError(f"no manifest.json in {folder} (import a recording with `lgbnd data import`)")
            manifest = json.loads(mpath.read_text())
            if manifest.get("format") != OBSERVED_FORMAT:
                raise ValueError(f"{folder} holds no observed clouds (format {manifest.get('format')!r})")
            self.shards += [(folder, s) for s in manifest["shards"]]
        self.history, self.future, self.stride = history, future, stride
        self.shuffle, self.seed, self._epoch = shuffle, seed, 0

    def _starts(self, n_frames: int) -> range:
        return range(0, n_frames - (self.history + self.future) + 1, self.stride)

    def __len__(self) -> int:
        return sum(len(self._starts(e["n_frames"])) for _, s in self.shards for e in s["episodes"])

    def episodes(self) -> Iterator[tuple[dict, dict]]:
        """(episode metadata, {"clouds": [...], "tool_poses", "times", "contact"}) for every episode."""
        shards = list(self.shards)
        if self.shuffle:
            rng = np.random.default_rng([self.seed, self._epoch])
            shards = [shards[i] for i in rng.permutation(len(shards))]
            self._epoch += 1
        for folder, shard in shards:
            with np.load(folder / shard["file"]) as z:
                for e in shard["episodes"]:
                    k = e["index"]
                    points, offsets = z[f"e{k}_points"], z[f"e{k}_offsets"]
                    yield e, {"clouds": [points[offsets[f]:offsets[f + 1]] for f in range(len(offsets) - 1)],
                              "tool_poses": z[f"e{k}_tool_poses"], "times": z[f"e{k}_times"],
                              "contact": z[f"e{k}_contact"]}

    def __iter__(self) -> Iterator[dict]:
        w = self.history + self.future
        for e, a in self.episodes():
            for s in self._starts(e["n_frames"]):
                yield {"clouds": a["clouds"][s:s + w], "tool_poses": a["tool_poses"][s:s + w],
                       "history": self.history, "episode": e["id"], "start": s}


def observed_windows(data, history: int, horizon: int, max_windows: int, stride: int = 5) -> list[dict]:
    """Up to ``max_windows`` windows of history + 1 + horizon frames, every ``stride`` frames."""
    out = []
    for w in ObservedReader(data, history=history + 1, future=horizon, stride=stride):
        out.append(w)
        if len(out) >= max_windows:
            break
    if not out:
        raise ValueError(f"{data}: no observed window of {history + 1 + horizon} frames (episodes too short)")
    return out
