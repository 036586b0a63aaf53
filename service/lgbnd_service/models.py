"""Model registry: checkpoints are loaded by name, only from the configured models directory."""

from __future__ import annotations

import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from lgbnd.terrain import FALLBACK_DENSITY
from lgbnd_client.wire import NAME_PATTERN

RANDOM_INIT = "random-init"
CARD_FILES = ("model_card.md", "MODEL_CARD.md", "README.md", "card.md")
_NAME = re.compile(NAME_PATTERN)


class UnknownModel(LookupError):
    def __init__(self, name: str, known: list[str]):
        super().__init__(f"model: unknown model {name!r}; available: {known}")
        self.name = name


@dataclass
class Entry:
    name: str
    source: str  # "checkpoint" | "random-init"
    path: Path | None
    model: object | None = None  # lgbnd.dynamics.LGBND once loaded


class ModelRegistry:
    """Maps names to checkpoint folders directly inside ``models_dir``; loads lazily, caches."""

    def __init__(self, models_dir: Path, default: str | None = None, allow_random_init: bool = True, seed: int = 0):
        self.models_dir = Path(models_dir).resolve()
        self._lock = threading.Lock()
        self._entries: dict[str, Entry] = {}
        if self.models_dir.is_dir():
            for d in sorted(self.models_dir.iterdir()):
                if d.is_dir() and not d.is_symlink() and _NAME.match(d.name) and (d / "config.json").is_file():
                    self._entries[d.name] = Entry(d.name, "checkpoint", d)
        if not self._entries:
            if not allow_random_init:
                raise FileNotFoundError(f"no checkpoint folder (with config.json) in {self.models_dir}")
            print(
                f"note: no trained checkpoint in {self.models_dir}; serving a randomly initialised "
                f"(untrained) model as {RANDOM_INIT!r}",
                file=sys.stderr,
            )
            self._entries[RANDOM_INIT] = Entry(RANDOM_INIT, "random-init", None)
        self.seed = seed
        if default is not None:
            self.validate_name(default)
            if default not in self._entries:
                raise UnknownModel(default, self.names())
        self.default = default or next(iter(self._entries))

    def names(self) -> list[str]:
        return list(self._entries)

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
        """The loaded model (lgbnd.dynamics.LGBND) for ``name``; loads it on first use."""
        name = self.resolve(name)
        entry = self._entries[name]
        with self._lock:
            if entry.model is None:
                from lgbnd.checkpoint import load_checkpoint, random_init_model

                if entry.path is None:
                    entry.model = random_init_model(self.seed)
                else:
                    entry.model = load_checkpoint(entry.path)
            return entry.model

    def info(self, name: str) -> dict:
        entry = self._entries[name]
        config: dict = {}
        card = None
        density = None
        if entry.path is not None:
            from lgbnd.checkpoint import CheckpointError, read_config, terrain_density

            try:
                config = read_config(entry.path)
                density = terrain_density(config)
            except (CheckpointError, ValueError) as e:
                config = {"error": str(e)}
            config.pop("normalization", None)  # numeric statistics; not useful on the wire
            for f in CARD_FILES:
                if (entry.path / f).is_file():
                    card = (entry.path / f).read_text()[:65536]
                    break
        else:
            model = self.get(name)
            config = {
                "gnn": model.gnn_config.to_dict(),
                "roi": model.roi_config.to_dict(),
                "scoop": model.scoop.to_dict(),
            }
            card = "Randomly initialised, untrained L-GBND model (no checkpoint shipped in models/)."
        return {
            "name": name,
            "default": name == self.default,
            "loaded": entry.model is not None,
            "source": entry.source,
            "config": config,
            "fill_density": density or FALLBACK_DENSITY,
            "card": card,
        }
