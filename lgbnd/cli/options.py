"""What every subcommand shares: one-line errors, checked options, loading the model it names."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lgbnd_types import DENSITY_RANGE, PRECISIONS

class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


# -- option checking: every bad option is one line and exit status 2, before any work ----------
# numeric options for which 0 is meaningful (eval: 0 skips that part; no heuristic proposals)
ZERO_OK = {"--seed", "--seed-offset", "--shard-index", "--z-shift", "--budget", "--max-wait-ms", "--batch-window-ms",
           "--friction", "--horizon", "--episodes", "--heuristic-proposals", "--excess-share", "--min-gain",
           "--voxel", "--pad", "--contact-margin"}
RANGES = {"--density": DENSITY_RANGE, "--port": (1, 65535), "--excess-share": (0.0, 1.0)}


def checked_number(kind, option: str):
    """An argparse ``type`` for ``option``: a finite ``kind`` (int | float), >= 1 for counts and > 0
    for amounts unless 0 is meaningful for it (``ZERO_OK``), within ``RANGES`` where listed."""
    lo, hi = RANGES.get(option, (None, None))

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if lo is not None and not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo:g} and {hi:g}, got {text}")
        if lo is None and option in ZERO_OK and value < 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
        if lo is None and option not in ZERO_OK and not value > 0:
            raise argparse.ArgumentTypeError(f"must be {'>= 1' if kind is int else '> 0'}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


def roi_spec(text: str) -> str:
    """--roi: learned | full | geo:DIAMETER_CM (checked when parsed, so the error names the option)."""
    kind, sep, diameter = text.partition(":")
    if kind in ("learned", "full") and not sep:
        return text
    if kind == "geo":
        try:
            d = float(diameter) if diameter else 12.0
        except ValueError:
            d = float("nan")
        if math.isfinite(d) and d > 0:
            return text
        raise argparse.ArgumentTypeError(f"geo needs a diameter in cm > 0 (geo:12), got {text!r}")
    raise argparse.ArgumentTypeError(f"expected learned, full or geo:DIAMETER_CM, got {text!r}")


def device_spec(text: str) -> str:
    """--device: auto | cpu | cuda | cuda:N, checked when parsed (without torch); whether CUDA is there is
    asked when the model loads (``load_model``)."""
    from lgbnd.model.machine import parse_device

    try:
        return parse_device(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--device: ")) from None


DEVICE_HELP = ("where the model runs: cpu (default), cuda or cuda:N (a GPU; an error where CUDA is not available, "
               "never a quiet CPU), auto (the first GPU if there is one, else the CPU)")


def device_option(p: argparse.ArgumentParser, default: str | None = "cpu", help: str = DEVICE_HELP) -> None:
    p.add_argument("--device", type=device_spec, default=default, metavar="auto|cpu|cuda[:N]", help=help)


def writable_file(text: str) -> str:
    """--out: its folder must exist now, not after minutes of work."""
    folder = Path(text).expanduser().parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"folder {str(folder)!r} does not exist")
    return text


PICTURE_SUFFIXES = (".png", ".pdf", ".svg")  # formats matplotlib writes without extra packages


def picture_file(text: str) -> str:
    """--out of a figure: an existing folder (``writable_file``) and a format the figure can be saved in."""
    writable_file(text)
    if Path(text).suffix.lower() not in PICTURE_SUFFIXES:
        raise argparse.ArgumentTypeError(f"expected a {', '.join(PICTURE_SUFFIXES)} file, got {text!r}")
    return text


def existing_file(text: str) -> str:
    if not Path(text).expanduser().is_file():
        raise argparse.ArgumentTypeError(f"no file {text!r}")
    return text


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and checked numeric options (``checked_number``),
    for every subcommand's options, argument groups included."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")

    def parse_known_args(self, args=None, namespace=None):
        for action in self._actions:  # groups share this list
            if action.type in (int, float) and action.option_strings:
                action.type = checked_number(action.type, max(action.option_strings, key=len))
        return super().parse_known_args(args, namespace)


RANDOM_INIT_NOTE = ("note: --random-init: a randomly initialised, untrained model; its predictions and plans "
                    "say nothing about real terrain")


def checkpoint_folder(args) -> Path:
    """The checkpoint a command runs: --checkpoint, else the default one of the models folder. A folder
    that was asked for and is missing or holds no checkpoint is one error naming it."""
    from lgbnd.model.models_dir import CONFIG_FILE, NoCheckpoint, shipped_checkpoint

    if args.checkpoint:
        path = Path(args.checkpoint).expanduser()
        if not path.is_dir():
            raise CLIError(f"--checkpoint {args.checkpoint}: no such folder")
        if not (path / CONFIG_FILE).is_file():
            raise CLIError(f"--checkpoint {args.checkpoint}: not a checkpoint folder (no {CONFIG_FILE})")
        return path
    try:
        return shipped_checkpoint()
    except NoCheckpoint as e:
        raise CLIError(f"{e}; give --checkpoint DIR, or --random-init for an untrained model") from None


def load_model(args):
    """The model a command's --checkpoint / --random-init / --roi / --seed / --precision options name, and
    its folder (None: random init, only when --random-init asks for it, and then a note says so)."""
    from lgbnd.model.checkpoint import load_checkpoint, random_init_model
    from lgbnd.model.machine import resolve_device
    from lgbnd.model.roi import RoIConfig

    device = resolve_device(getattr(args, "device", "cpu"))  # CUDA asked for and missing: one line, before any load
    if getattr(args, "random_init", False):
        if args.checkpoint:
            raise CLIError("--random-init and --checkpoint name two models: give one")
        print(RANDOM_INIT_NOTE, file=sys.stderr)
        model, path = random_init_model(args.seed).to(device), None
    else:
        path = checkpoint_folder(args)
        model = load_checkpoint(path, device)
    if args.roi:  # checked by roi_spec when parsed
        model = model.with_proposer(RoIConfig.from_spec(args.roi))
    model.precision = getattr(args, "precision", "fp32")
    return model.eval(), path


def random_init_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--random-init", action="store_true",
                   help="run a randomly initialised, untrained model (seeded by --seed) instead of a checkpoint")


def model_options(p: argparse.ArgumentParser) -> None:
    """--checkpoint, --random-init, --roi, --seed, --precision and --device: the model a subcommand runs
    (``load_model``)."""
    p.add_argument("--checkpoint", help="checkpoint folder (default: the default one of LGBND_MODELS_DIR or models/)")
    random_init_option(p)
    p.add_argument("--roi", type=roi_spec, help="override the RoI proposer: learned | full | geo:DIAMETER_CM")
    p.add_argument("--seed", type=int, default=0, help="seed of an untrained model (--random-init)")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="GNN arithmetic: fp32 (exact) or bf16 (AMX tiles / autocast; faster where the CPU has "
                        "AMX or AVX-512 BF16, much slower where it has neither; rollouts drift; see docs/performance.md)")
    device_option(p)
