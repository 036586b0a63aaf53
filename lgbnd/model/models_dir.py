"""Where shipped checkpoints live: the one models-directory resolver (no torch, no service).

``LGBND_MODELS_DIR`` when set; else the ``models/`` folder of the source checkout this
package was imported from; else ``./models`` in the working directory (an installed wheel
has no checkout: a path relative to the package would point into site-packages).
A folder that is missing or holds no checkpoint is an error naming it
(:func:`shipped_checkpoint`, :func:`check_models_dir`), never a silent untrained model.
"""

from __future__ import annotations

import os
from pathlib import Path

MODELS_ENV = "LGBND_MODELS_DIR"
CONFIG_FILE = "config.json"  # what makes a folder a checkpoint (lgbnd.model.checkpoint.CONFIG; no torch here)
_CHECKOUT = Path(__file__).resolve().parents[2]  # the repository root when run from a checkout (lgbnd/model/ is 2 down)


def default_models_dir() -> Path:
    """``models/`` of the source checkout (it has a pyproject.toml beside the package), else ``./models``."""
    if (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "models").is_dir():
        return _CHECKOUT / "models"
    return Path.cwd() / "models"


def models_dir(environ: dict | None = None) -> Path:
    """``LGBND_MODELS_DIR`` (from ``environ``, default ``os.environ``) or :func:`default_models_dir`."""
    raw = (os.environ if environ is None else environ).get(MODELS_ENV)
    return Path(raw) if raw else default_models_dir()


def checkpoint_dirs(root: Path) -> list[Path]:
    """The checkpoint folders directly inside ``root`` (those holding a config.json), sorted by name; hidden
    ones (``lgbnd ship``'s staging folder) are not checkpoints yet."""
    root = Path(root)
    if not root.is_dir():
        return []
    return [d for d in sorted(root.iterdir())
            if d.is_dir() and not d.name.startswith(".") and (d / CONFIG_FILE).is_file()]


DEFAULT_FILE = "DEFAULT"  # models/DEFAULT: one line, the folder name of the default checkpoint


def default_name(root: Path, names: list[str]) -> str | None:
    """The default among ``names`` (checkpoint folders of ``root``): the one ``root/DEFAULT`` names,
    else the first; None when there are none. A DEFAULT naming no checkpoint is an error, not a guess."""
    marker = Path(root) / DEFAULT_FILE
    if marker.is_file():
        name = marker.read_text().strip()
        if name not in names:
            raise FileNotFoundError(f"{marker} names {name!r}, which is not a checkpoint folder there ({names})")
        return name
    return names[0] if names else None


class NoCheckpoint(FileNotFoundError):
    """A models folder that does not exist or holds no checkpoint folder."""


def check_models_dir(root: Path, what: str | None = None) -> list[Path]:
    """The checkpoint folders of ``root``; :class:`NoCheckpoint` naming ``what`` (default: the folder)
    when it does not exist or holds none."""
    root = Path(root)
    what = what or str(root)
    if not root.is_dir():
        raise NoCheckpoint(f"{what}: no such folder")
    found = checkpoint_dirs(root)
    if not found:
        raise NoCheckpoint(f"{what}: holds no checkpoint folder (a folder with {CONFIG_FILE})")
    return found


def models_dir_origin(environ: dict | None = None) -> str:
    """How :func:`models_dir` was chosen, for messages: ``LGBND_MODELS_DIR=...`` or the default folder."""
    raw = (os.environ if environ is None else environ).get(MODELS_ENV)
    return f"{MODELS_ENV}={raw}" if raw else f"the default models folder {default_models_dir()}"


def shipped_checkpoint(environ: dict | None = None) -> Path:
    """The default checkpoint of :func:`models_dir`; :class:`NoCheckpoint` naming the folder (and
    ``LGBND_MODELS_DIR`` when it chose it) when there is none."""
    root = models_dir(environ)
    check_models_dir(root, models_dir_origin(environ))
    return default_checkpoint(root)


def default_checkpoint(root: Path | None = None) -> Path | None:
    """The shipped checkpoint: the folder ``DEFAULT`` names in ``root`` (default :func:`models_dir`),
    else the first checkpoint folder there."""
    root = models_dir() if root is None else Path(root)
    name = default_name(root, [d.name for d in checkpoint_dirs(root)])
    return None if name is None else root / name
