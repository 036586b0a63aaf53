"""Checkpoints: safetensors weights + a JSON config (never pickle).

A checkpoint is a directory with ``model.safetensors`` and ``config.json``; the config
holds the format version, model/feature/RoI settings, tool geometry, normalisation
statistics and the training terrain's particle density (``terrain.density``, null when
unknown). Loading checks the version and every tensor's name and shape.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lgbnd.model.dynamics import LGBND
from lgbnd.model.features import Normalizer
from lgbnd.model.fused import cpu_kernels
from lgbnd.model.gnn import GNNConfig
from lgbnd.model.machine import keep_freed_memory
from lgbnd.model.roi import RoIConfig
from lgbnd.model.tool import PlateCollision, ScoopGeometry

FORMAT = "lgbnd-checkpoint"
VERSION = 1
WEIGHTS, CONFIG = "model.safetensors", "config.json"


class CheckpointError(ValueError):
    pass


def random_init_model(seed: int = 0) -> LGBND:
    """The fallback where no checkpoint is shipped: an untrained model, its weights drawn from ``seed``."""
    torch.manual_seed(seed)
    return LGBND().eval()


def save_checkpoint(model: LGBND, directory: str | Path, extra: dict | None = None) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = {
        "format": FORMAT,
        "version": VERSION,
        "gnn": model.gnn_config.to_dict(),
        "roi": model.roi_config.to_dict(),
        "scoop": model.scoop.to_dict(),
        "normalization": {k: v.to_dict() for k, v in model.normalizers.items()},
        "terrain": {"density": model.terrain_density},
        "extra": extra or {},
    }
    if model.plate_collision is not None:
        config["plate_collision"] = model.plate_collision.to_dict()
    if model.trained_motions is not None:
        config["motions"] = {f: {n: list(r) for n, r in box.items()} for f, box in model.trained_motions.items()}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    # each file lands whole (write, then rename) and the config last: a run killed mid-save leaves
    # either the previous checkpoint or an incomplete folder that resuming skips, never a torn one
    save_file(tensors, str(directory / (WEIGHTS + ".partial")))
    os.replace(directory / (WEIGHTS + ".partial"), directory / WEIGHTS)
    (directory / (CONFIG + ".partial")).write_text(json.dumps(config, indent=2))
    os.replace(directory / (CONFIG + ".partial"), directory / CONFIG)
    return directory


def read_config(directory: str | Path) -> dict:
    path = Path(directory) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{directory}: not a checkpoint (missing {CONFIG})")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: invalid JSON ({e})") from None
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format is {config.get('format')!r}, expected {FORMAT!r}")
    if config.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {config.get('version')!r} is not supported (this lgbnd reads version {VERSION})"
        )
    return config


def terrain_density(config: dict) -> float | None:
    """The recorded training density (particles per m^3), or None; anything else is an error."""
    value = (config.get("terrain") or {}).get("density")
    if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"terrain.density must be a positive number of particles per m^3, got {value!r}")
    return None if value is None else float(value)


def trained_motions(config: dict) -> dict[str, dict[str, tuple[float, float]]] | None:
    """The recorded box of training motions (family -> parameter -> (low, high)), or None; a malformed
    box is an error."""
    value = config.get("motions")
    if value is None:
        return None
    try:
        box = {str(f): {str(n): (float(lo), float(hi)) for n, (lo, hi) in ranges.items()} for f, ranges in value.items()}
    except (AttributeError, TypeError, ValueError):
        box = None
    if box is None or not all(math.isfinite(lo) and math.isfinite(hi) and lo <= hi
                              for ranges in box.values() for lo, hi in ranges.values()):
        raise ValueError(f"motions must map families to {{parameter: [low, high]}} with low <= high, got {value!r}")
    return box


def load_checkpoint(directory: str | Path, device: str | torch.device = "cpu") -> LGBND:
    keep_freed_memory()  # every process that runs a model loads one: the step's allocations stop page-faulting
    if torch.device(device).type == "cpu":
        cpu_kernels()  # built (once per machine, about a minute) or loaded here, not in the first step
    directory = Path(directory)
    config = read_config(directory)
    try:
        model = LGBND(
            GNNConfig(**config["gnn"]),
            RoIConfig(**config["roi"]),
            ScoopGeometry(**config["scoop"]),
            {k: Normalizer.from_dict(v) for k, v in config["normalization"].items()},
            terrain_density(config),
            PlateCollision(**config["plate_collision"]) if "plate_collision" in config else None,
            trained_motions(config),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{directory / CONFIG}: invalid settings ({e})") from None
    weights_path = directory / WEIGHTS
    if not weights_path.is_file():
        raise CheckpointError(f"{directory}: missing {WEIGHTS}")
    weights = load_file(str(weights_path))
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(weights)), sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{weights_path}: tensors missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, tensor in expected.items():
        if weights[name].shape != tensor.shape:
            raise CheckpointError(
                f"{weights_path}: tensor {name!r} has shape {tuple(weights[name].shape)}, "
                f"config implies {tuple(tensor.shape)}"
            )
    for name, norm in model.normalizers.items():
        dim = {"node": model.gnn_config.node_in, "edge": model.gnn_config.edge_in, "target": 3}.get(name)
        if dim is not None and (norm.mean.shape != (dim,) or norm.std.shape != (dim,)):
            raise CheckpointError(f"{directory / CONFIG}: normalization {name!r} must have {dim} entries")
    model.load_state_dict(weights)
    return model.to(device).eval()


CNN_FORMAT = "lgbnd-heightmap-cnn"


def save_cnn(model, directory: str | Path, extra: dict | None = None) -> Path:
    """The 2-D CNN baseline, in the same safetensors + JSON layout."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(directory / WEIGHTS))
    config = {"format": CNN_FORMAT, "version": VERSION, "cnn": model.config.to_dict(), "extra": extra or {}}
    (directory / CONFIG).write_text(json.dumps(config, indent=2))
    return directory


def load_cnn(directory: str | Path):
    from lgbnd.model.heightmap_cnn import CNNConfig, HeightmapCNN

    directory = Path(directory)
    path = directory / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{directory}: not a checkpoint (missing {CONFIG})")
    config = json.loads(path.read_text())
    if config.get("format") != CNN_FORMAT or config.get("version") != VERSION:
        raise CheckpointError(f"{path}: not a version-{VERSION} {CNN_FORMAT} checkpoint")
    model = HeightmapCNN(CNNConfig(**config["cnn"]))
    weights = load_file(str(directory / WEIGHTS))
    expected = model.state_dict()
    bad = [k for k in expected if k not in weights or weights[k].shape != expected[k].shape]
    if bad or set(weights) - set(expected):
        raise CheckpointError(f"{directory / WEIGHTS}: tensors do not match the config ({bad[:3]})")
    model.load_state_dict(weights)
    return model.eval()
