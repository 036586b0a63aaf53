"""Model registry: checkpoints are loaded by name, only from the configured models directory.

What the API needs of a model (``ModelMeta``: fill density, tool reach, history, config, card)
comes from the checkpoint's ``config.json`` without importing torch, so an API process whose
models run on ``lgbnd worker`` processes never loads one (``ModelRegistry.meta``).
"""

from __future__ import annotations

import json
import math
import re
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from lgbnd.model.models_dir import MODELS_ENV, NoCheckpoint, default_name
from lgbnd.model.terrain import FALLBACK_DENSITY
from lgbnd_client.wire import NAME_PATTERN

RANDOM_INIT = "random-init"
UNTRAINED_HEADER = "X-LGBND-Untrained"  # on every response of a service that serves RANDOM_INIT (lgbnd_service.app)
CARD_FILES = ("model_card.md", "MODEL_CARD.md", "README.md", "card.md")
_NAME = re.compile(NAME_PATTERN)


class UnknownModel(LookupError):
    def __init__(self, name: str, known: list[str]):
        super().__init__(f"model: unknown model {name!r}; available: {known}")
        self.name = name
        self.known = list(known)


CONFIG_FILE = "config.json"


class ModelConfigError(ValueError):
    """A checkpoint's ``config.json`` that the API cannot read its metadata from."""


def proposer_reach(roi: dict) -> float | None:
    """The horizontal reach of the RoI proposer that ``lgbnd.model.roi.build_proposer`` makes of ``roi``
    (a ``RoIConfig`` as a dict): beyond it from the tip nothing is ever active (None: unbounded)."""
    kind = roi.get("kind", "learned")
    if kind == "full":
        return None
    if kind == "geo":
        return float(roi["diameter"]) / 2
    return float(roi["crop"]) / 2 * math.sqrt(2.0)  # the learned crop's half-diagonal


@dataclass
class ModelMeta:
    """What the API side knows of a model without loading it."""

    name: str
    history: int  # velocity frames the model needs (TerrainStore history)
    reach: float | None  # m, see proposer_reach
    fill_density: float  # particles per m^3 heightmaps are filled at by default
    config: dict = field(default_factory=dict)  # config.json without the normalisation statistics

    @classmethod
    def from_config(cls, name: str, config: dict) -> "ModelMeta":
        try:
            density = (config.get("terrain") or {}).get("density")
            if density is not None and not (isinstance(density, (int, float)) and math.isfinite(density) and density > 0):
                raise ValueError(f"terrain.density must be a positive number of particles per m^3, got {density!r}")
            return cls(name, int(config["gnn"]["history"]), proposer_reach(config["roi"]),
                       float(density) if density else FALLBACK_DENSITY,
                       {k: v for k, v in config.items() if k != "normalization"})
        except (KeyError, TypeError, ValueError) as e:
            raise ModelConfigError(f"model {name!r}: {CONFIG_FILE}: {type(e).__name__}: {e}") from None

    @classmethod
    def of_model(cls, name: str, model) -> "ModelMeta":
        """The metadata of a loaded ``lgbnd.model.dynamics.LGBND``."""
        config = {"gnn": model.gnn_config.to_dict(), "roi": model.roi_config.to_dict(), "scoop": model.scoop.to_dict(),
                  "terrain": {"density": model.terrain_density}}
        return cls(name, int(model.history), model.proposer.reach, float(model.fill_density), config)

    def to_dict(self) -> dict:
        return {"name": self.name, "history": self.history, "reach": self.reach, "fill_density": self.fill_density,
                "config": self.config}


def read_model_config(path: Path) -> dict:
    """A checkpoint folder's ``config.json`` (torch-free; the worker's load validates the weights)."""
    try:
        config = json.loads((path / CONFIG_FILE).read_text())
    except (OSError, ValueError) as e:
        raise ModelConfigError(f"{path / CONFIG_FILE}: {e}") from None
    if not isinstance(config, dict):
        raise ModelConfigError(f"{path / CONFIG_FILE}: not a JSON object")
    return config


@dataclass
class Entry:
    name: str
    source: str  # "checkpoint" | "random-init"
    path: Path | None
    model: object | None = None  # lgbnd.model.dynamics.LGBND once loaded
    meta: ModelMeta | None = None


class ModelRegistry:
    """Maps names to checkpoint folders directly inside ``models_dir``; loads lazily, caches."""

    def __init__(self, models_dir: Path, default: str | None = None, allow_random_init: bool = False, seed: int = 0,
                 remote_meta: Callable[[str], ModelMeta | None] | None = None, device="cpu"):
        """A ``models_dir`` that is missing or holds no checkpoint is :class:`NoCheckpoint`, unless
        ``allow_random_init``: then it serves an untrained model named ``RANDOM_INIT``.
        ``remote_meta``: where a model without a config.json (random init) gets its metadata when
        this process does not load models (the workers publish theirs); None: load it here.
        ``device``: where every model loads (a ``torch.device`` or its name, resolved by the caller with
        ``lgbnd.model.machine.resolve_device``)."""
        self.remote_meta = remote_meta
        self.device = device
        self.models_dir = Path(models_dir).resolve()
        self._lock = threading.Lock()
        self._entries: dict[str, Entry] = {}
        if self.models_dir.is_dir():
            for d in sorted(self.models_dir.iterdir()):
                if d.is_dir() and not d.is_symlink() and _NAME.match(d.name) and (d / "config.json").is_file():
                    self._entries[d.name] = Entry(d.name, "checkpoint", d)
        if not self._entries:
            missing = ("no such folder" if not self.models_dir.is_dir()
                       else "holds no checkpoint folder (with config.json)")
            if not allow_random_init:  # random weights only when asked for: a wrong folder must not pass as a model
                raise NoCheckpoint(f"models_dir {models_dir}: {missing}; give a folder of checkpoints (--models-dir, "
                                   f"{MODELS_ENV}), or allow_random_init (--random-init, LGBND_ALLOW_RANDOM_INIT=1) "
                                   "for an untrained model")
            print(
                f"note: models_dir {models_dir}: {missing}; serving a randomly initialised (untrained) model as "
                f"{RANDOM_INIT!r} (allow_random_init); every response says so ({UNTRAINED_HEADER} header)",
                file=sys.stderr,
            )
            self._entries[RANDOM_INIT] = Entry(RANDOM_INIT, "random-init", None)
        self.seed = seed
        if default is not None:
            self.validate_name(default)
            if default not in self._entries:
                raise UnknownModel(default, self.names())
        self.default = default or default_name(self.models_dir, [n for n, e in self._entries.items() if e.path]) \
            or next(iter(self._entries))

    def names(self) -> list[str]:
        return list(self._entries)

    @property
    def untrained(self) -> bool:
        """It serves random weights (allow_random_init, no checkpoint in models_dir)."""
        return any(e.source == "random-init" for e in self._entries.values())

    def validate_name(self, name: str) -> str:
        if not _NAME.match(name) or ".." in name:
            raise UnknownModel(name, self.names())
        return name

    def resolve(self, name: str | None) -> str:
        name = self.default if name is None else self.validate_name(name)
        entry = self._entries.get(name)
        if entry is None:
            raise UnknownModel(name, self.names())
        if entry.path is not None:  # belt and braces: the folder must sit directly in models_dir
            real = entry.path.resolve()
            if real.parent != self.models_dir:
                raise UnknownModel(name, self.names())
        return name

    def get(self, name: str | None):
        """The loaded model (lgbnd.model.dynamics.LGBND) for ``name``; loads it on first use."""
        name = self.resolve(name)
        entry = self._entries[name]
        with self._lock:
            if entry.model is None:
                from lgbnd.model.checkpoint import load_checkpoint, random_init_model

                if entry.path is None:
                    entry.model = random_init_model(self.seed).to(self.device)
                else:
                    entry.model = load_checkpoint(entry.path, self.device)
            return entry.model

    def meta(self, name: str | None) -> ModelMeta:
        """The model's metadata, torch-free for a checkpoint (its config.json)."""
        name = self.resolve(name)
        entry = self._entries[name]
        if entry.meta is None:
            if entry.path is not None:
                entry.meta = ModelMeta.from_config(name, read_model_config(entry.path))
            elif self.remote_meta is not None:
                meta = self.remote_meta(name)
                if meta is None:
                    from lgbnd_service.batching import BackendUnavailable

                    raise BackendUnavailable(f"no live worker has announced model {name!r} yet")
                entry.meta = meta
            else:
                entry.meta = ModelMeta.of_model(name, self.get(name))
        return entry.meta

    def info(self, name: str) -> dict:
        entry = self._entries[name]
        card = None
        try:
            meta = self.meta(name)
            config, density = meta.config, meta.fill_density
        except ModelConfigError as e:
            config, density = {"error": str(e)}, FALLBACK_DENSITY
        if entry.path is not None:
            for f in CARD_FILES:
                if (entry.path / f).is_file():
                    card = (entry.path / f).read_text()[:65536]
                    break
        else:
            card = ("Randomly initialised, untrained L-GBND model "
                    f"(allow_random_init; no checkpoint in {self.models_dir}).")
        return {
            "name": name,
            "default": name == self.default,
            "loaded": entry.model is not None,
            "source": entry.source,
            "config": config,
            "fill_density": density,
            "card": card,
        }
