"""On-disk format of the simulated dataset: shards, sidecars, manifest, and a lazy window reader.

Layout of a dataset directory (one per split, e.g. ``$LGBND_DATA_DIR/train``)::

    dataset.json              split, seed offset and the full SimConfig (fixed for the directory)
    shards/bed_0000042.npz    one bed = ``episodes_per_bed`` episodes, np.savez_compressed
    shards/bed_0000042.json   sidecar: provenance and per-episode stats; written last, so its
                              presence marks the shard as finished (resume skips it)
    manifest.json             all sidecars merged, plus totals and quality-filter counts

Arrays of episode ``k`` inside a shard (T+1 frames at 0.1 s, N tracked cubes):

    e{k}_positions   (T+1, N, 3) float32  tracked cube centres (m, world frame, floor z = 0)
    e{k}_tool_poses  (T+1, 6)   float64   scoop tip pose [x, y, z, yaw, pitch, roll]
    e{k}_params      (P,)       float64   trajectory parameters in family order
    e{k}_tracked_idx (N,)       int32     which cubes are tracked (farthest-point sampling)
    e{k}_heightmaps  (T+1, ny, nx) float32  max-z of cube centres per cell (NaN = empty), optional
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import Counter
from pathlib import Path
from typing import Iterator

import numpy as np

from lgbnd.model.terrain import surface_density
from lgbnd.model.tool import PlateCollision

FORMAT = "lgbnd-sim-dataset/1"
# observed point clouds imported from recordings (lgbnd.learn.observed): no correspondences, read by fine-tuning only
OBSERVED_FORMAT = "lgbnd-observed-dataset/1"
HELDOUT_SEED_OFFSET = 1_000_000  # training beds use seeds below this, held-out beds at or above it


def default_data_dir() -> Path:
    """``$LGBND_DATA_DIR`` if set, else the user's cache dir (``$XDG_CACHE_HOME`` or ``~/.cache``)/lgbnd/data."""
    env = os.environ.get("LGBND_DATA_DIR")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "lgbnd" / "data"


def shard_stem(seed: int) -> str:
    return f"bed_{int(seed):07d}"


def episode_id(split: str, seed: int, k: int) -> str:
    return f"{split}-{int(seed):07d}-{k}"


def _atomic_write_bytes(path: Path, writer) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            writer(f)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj) -> None:
    _atomic_write_bytes(Path(path), lambda f: f.write(json.dumps(obj, indent=1, sort_keys=True).encode()))


def shard_done(out_dir: Path, seed: int) -> bool:
    d = Path(out_dir) / "shards"
    return (d / f"{shard_stem(seed)}.json").exists() and (d / f"{shard_stem(seed)}.npz").exists()


def write_shard(out_dir: Path, split: str, bed_info: dict, episodes: list[dict]) -> dict:
    """Write one bed's shard and sidecar; returns the sidecar dict."""
    out_dir = Path(out_dir)
    seed = bed_info["seed"]
    stem = shard_stem(seed)
    arrays: dict[str, np.ndarray] = {}
    ep_meta = []
    for e in episodes:
        k = e["index"]
        arrays[f"e{k}_positions"] = e["positions"]
        arrays[f"e{k}_tool_poses"] = e["tool_poses"]
        arrays[f"e{k}_params"] = e["params_values"]
        arrays[f"e{k}_tracked_idx"] = e["tracked_idx"]
        if e.get("heightmaps") is not None:
            arrays[f"e{k}_heightmaps"] = e["heightmaps"]
        ep_meta.append({
            "id": episode_id(split, seed, k),
            "index": k,
            "mode": e["mode"],
            "family": e["family"],
            "params": e["params"],
            "surface_z": e["surface_z"],
            "n_frames": int(e["positions"].shape[0]),
            "n_tracked": int(e["positions"].shape[1]),
            "has_heightmaps": e.get("heightmaps") is not None,
            **e["stats"],
        })
    npz_path = out_dir / "shards" / f"{stem}.npz"
    _atomic_write_bytes(npz_path, lambda f: np.savez_compressed(f, **arrays))
    sidecar = {
        "format": FORMAT,
        "file": f"shards/{stem}.npz",
        "bytes": npz_path.stat().st_size,
        "split": split,
        "bed": bed_info,
        "episodes": ep_meta,
    }
    write_json(out_dir / "shards" / f"{stem}.json", sidecar)
    return sidecar


def read_sidecars(out_dir: Path) -> list[dict]:
    d = Path(out_dir) / "shards"
    out = []
    for p in sorted(d.glob("bed_*.json")):
        if (d / (p.stem + ".npz")).exists():
            out.append(json.loads(p.read_text()))
    return out


def quality_counts(sidecars: list[dict]) -> dict:
    eps = [e for s in sidecars for e in s["episodes"]]
    reasons = Counter(r for e in eps for r in e["reasons"])
    return {
        "beds": len(sidecars),
        "episodes": len(eps),
        "ok": sum(e["ok"] for e in eps),
        "flagged": len(eps) - sum(e["ok"] for e in eps),
        "flagged_flung": reasons.get("flung", 0),
        "flagged_lost": reasons.get("lost", 0),
        "flagged_creep": reasons.get("creep", 0),
        "beds_creeping": sum(bool(s["bed"]["rest"]["creep"]) for s in sidecars),
        "by_mode": dict(sorted(Counter(e["mode"] for e in eps).items())),
        "frames": sum(e["n_frames"] for e in eps),
        "bytes": sum(s["bytes"] for s in sidecars),
        # a recorded closed-loop trial (``lgbnd eval plan --record``) times no bed
        "mean_wall_s_per_episode": (sum(s["bed"]["wall_s"] for s in timed) / sum(len(s["episodes"]) for s in timed)
                                    if (timed := [s for s in sidecars if "wall_s" in s["bed"] and s["episodes"]]) else None),
    }


def build_manifest(out_dir: Path) -> dict:
    """Merge every finished shard's sidecar into ``manifest.json`` (idempotent)."""
    out_dir = Path(out_dir)
    ds_path = out_dir / "dataset.json"
    ds = json.loads(ds_path.read_text()) if ds_path.exists() else {}
    sidecars = read_sidecars(out_dir)
    manifest = {
        "format": FORMAT,
        "split": ds.get("split"),
        "seed_offset": ds.get("seed_offset"),
        "config": ds.get("config"),
        "simulator": sidecars[0]["bed"]["simulator"] if sidecars else None,
        "totals": quality_counts(sidecars),
        "shards": [
            {"file": s["file"], "bytes": s["bytes"], "bed": s["bed"], "episodes": s["episodes"]} for s in sidecars
        ],
    }
    write_json(out_dir / "manifest.json", manifest)
    return manifest


def data_dirs(data: str | os.PathLike) -> list[Path]:
    """The dataset folders that ``data`` names: one folder, or several joined by ``os.pathsep``
    (``:`` on Linux, as in ``PATH``), read as one dataset; a folder named twice weighs twice. A folder
    that is no dataset itself (no ``dataset.json``) but holds some (``lgbnd eval plan --record``)
    stands for them, in name order."""
    parts = [p for p in str(data).split(os.pathsep) if p] if isinstance(data, str) else [data]
    if not parts:
        raise ValueError("no dataset folder given")
    out = []
    for folder in (Path(p).expanduser() for p in parts):
        inner = [] if (folder / "dataset.json").exists() else sorted(d.parent for d in folder.glob("*/dataset.json"))
        out += inner or [folder]
    return out


class WindowReader:
    """Yields training windows of H history + n future frames, one shard in memory at a time.

    ``data_dir`` is one dataset folder or several (``data_dirs``).

    Each window is a dict: ``positions`` (H+n, N, 3) float32, ``tool_poses`` (H+n, 6)
    float64, ``heightmaps`` (H+n, ny, nx) when present and requested, ``history`` H,
    ``episode`` id, ``start`` frame index, ``family`` and ``mode``. Flagged episodes
    (flung / lost / creep) are skipped unless ``include_flagged``.
    """

    def __init__(self, data_dir: str | os.PathLike, history: int = 3, future: int = 1, stride: int = 1,
                 include_flagged: bool = False, heightmaps: bool = False, shuffle: bool = False, seed: int = 0):
        if history < 1 or future < 1 or stride < 1:
            raise ValueError(f"history, future and stride must be >= 1, got {history}, {future}, {stride}")
        self.data_dir = data_dir
        self.shards = []  # (folder, manifest entry), every folder's shards in order
        for folder in data_dirs(data_dir):
            mpath = folder / "manifest.json"
            if not mpath.exists():
                raise FileNotFoundError(f"no manifest.json in {folder} (run `lgbnd simulate --out {folder}` first)")
            manifest = json.loads(mpath.read_text())
            if manifest.get("format") == OBSERVED_FORMAT:
                raise ValueError(f"{folder} holds observed point clouds without particle correspondences (lgbnd data "
                                 "import): fine-tune on them with `lgbnd train finetune`; this needs simulated episodes")
            self.shards += [(folder, shard) for shard in manifest["shards"]]
        self.history, self.future, self.stride = history, future, stride
        self.include_flagged, self.heightmaps = include_flagged, heightmaps
        self.shuffle, self.seed = shuffle, seed
        self._epoch = 0

    def _episodes(self, shard: dict) -> list[dict]:
        return [e for e in shard["episodes"] if self.include_flagged or e["ok"]]

    def _starts(self, n_frames: int) -> range:
        return range(0, n_frames - (self.history + self.future) + 1, self.stride)

    def __len__(self) -> int:
        return sum(len(self._starts(e["n_frames"])) for _, s in self.shards for e in self._episodes(s))

    def episodes(self) -> Iterator[tuple[dict, dict[str, np.ndarray]]]:
        """(episode metadata, arrays) for every kept episode, shard by shard."""
        shards = list(self.shards)
        rng = np.random.default_rng([self.seed, self._epoch])
        if self.shuffle:
            shards = [shards[i] for i in rng.permutation(len(shards))]
            self._epoch += 1
        for folder, shard in shards:
            eps = self._episodes(shard)
            if not eps:
                continue
            with np.load(folder / shard["file"]) as z:
                for e in eps:
                    k = e["index"]
                    arrays = {"positions": z[f"e{k}_positions"], "tool_poses": z[f"e{k}_tool_poses"]}
                    if self.heightmaps and f"e{k}_heightmaps" in z.files:
                        arrays["heightmaps"] = z[f"e{k}_heightmaps"]
                    yield e, arrays

    def __iter__(self) -> Iterator[dict]:
        w = self.history + self.future
        for e, a in self.episodes():
            starts = list(self._starts(e["n_frames"]))
            for s in starts:
                out = {
                    "positions": a["positions"][s:s + w],
                    "tool_poses": a["tool_poses"][s:s + w],
                    "history": self.history,
                    "episode": e["id"],
                    "start": s,
                    "family": e["family"],
                    "mode": e["mode"],
                }
                if "heightmaps" in a:
                    out["heightmaps"] = a["heightmaps"][s:s + w]
                yield out


def dataset_density(data_dir: str | os.PathLike, max_episodes: int = 50) -> float:
    """Median particle density (per m^3, ``surface_density``) of the first frame of up to ``max_episodes`` episodes."""
    reader = WindowReader(data_dir, include_flagged=True)
    values = []
    for _, arrays in reader.episodes():
        values.append(surface_density(arrays["positions"][0].astype(np.float64)))
        if len(values) >= max_episodes:
            break
    if not values:
        raise ValueError(f"{data_dir}: no episodes to measure the particle density on")
    return float(np.median(values))


def dataset_plate_collision(data_dir: str | os.PathLike) -> PlateCollision | None:
    """The simulator's scoop plates as a dynamics model should treat them: ``SimConfig``'s plate
    thickness and half its cube edge as the clearance, from ``dataset.json``; None where the
    dataset does not record them."""
    try:
        found = set()
        for folder in data_dirs(data_dir):
            config = json.loads((folder / "dataset.json").read_text())["config"]
            found.add(PlateCollision(float(config["plate_thickness"]), float(config["material"]["cube_size"]) / 2))
    except (OSError, KeyError, TypeError, ValueError):
        return None
    if len(found) > 1:
        raise ValueError(f"{data_dir}: the datasets were simulated with different scoop plates or cubes: {sorted(map(str, found))}")
    return found.pop()


def dataset_motions(data_dir: str | os.PathLike) -> dict[str, dict[str, tuple[float, float]]] | None:
    """The box of trajectory parameters the episodes under ``data_dir`` span, per family: each shard's
    generator's box (``episode.MOTIONS_OF_GENERATOR``), their hull over several generators or
    folders; None where no shard names a known generator."""
    from lgbnd.sim.episode import generator_motions

    versions = {((s.get("bed") or {}).get("simulator") or {}).get("generator")
                for folder in data_dirs(data_dir) for s in read_sidecars(folder)}
    return motion_hull(*(generator_motions(v) for v in sorted(filter(None, versions))))


def motion_hull(*boxes: dict | None) -> dict[str, dict[str, tuple[float, float]]] | None:
    """The smallest box holding every given box (None: nothing known, skipped). A parameter missing from
    one box spans its whole range there, so the hull leaves it out."""
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    hull = {}
    for family in set.intersection(*(set(b) for b in boxes)):
        names = set.intersection(*(set(b[family]) for b in boxes))
        hull[family] = {n: (min(b[family][n][0] for b in boxes), max(b[family][n][1] for b in boxes))
                        for n in sorted(names)}
    return hull
