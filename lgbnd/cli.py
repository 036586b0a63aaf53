"""The ``lgbnd`` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from pathlib import Path

# numpy, torch and the model load lazily inside the subcommands: `lgbnd --help` stays fast
from lgbnd_types import DENSITY_RANGE, FAMILIES, PRECISIONS, TerrainError, TrajectoryError, TrajectoryParams

SUBCOMMAND_MODULES = (
    "lgbnd.sim.cli_simulate",  # simulate
    "lgbnd.train_cli",  # train, eval
    "lgbnd.plan_cli",  # plan
    "lgbnd.serve_cli",  # serve, demo
    "lgbnd.worker_cli",  # worker
    "lgbnd.log_cli",  # replay, log
    "lgbnd.ship_cli",  # ship
    "lgbnd.terrain_cli",  # terrain
)


# top-level modules an optional extra provides -> the extra (the core never imports them at module level)
EXTRA_OF_MODULE = {
    **dict.fromkeys(("lgbnd_service", "fastapi", "starlette", "uvicorn", "swagger_ui_bundle", "prometheus_client",
                     "redis", "mcap", "mcap_protobuf", "foxglove_schemas_protobuf"), "service"),
    "sapien": "sim",
    "open3d": "pointcloud",
}

PLAUSIBLE_DEPTH = 0.08  # m, the deepest entry of the pds family (its `depth` range)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


# -- option checking: every bad option is one line and exit status 2, before any work ----------
# numeric options for which 0 is meaningful (eval: 0 skips that part; no heuristic proposals)
ZERO_OK = {"--seed", "--seed-offset", "--shard-index", "--z-shift", "--budget", "--max-wait-ms", "--batch-window-ms",
           "--friction", "--horizon", "--episodes", "--heuristic-proposals", "--excess-share", "--min-gain"}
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


def writable_file(text: str) -> str:
    """--out: its folder must exist now, not after minutes of work."""
    folder = Path(text).expanduser().parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"folder {str(folder)!r} does not exist")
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


def _load_model(args):
    from lgbnd.checkpoint import load_checkpoint, random_init_model
    from lgbnd.models_dir import default_checkpoint
    from lgbnd.roi import RoIConfig

    path = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if path is None:
        print("note: no trained checkpoint in models/ yet; using a randomly initialised (untrained) model", file=sys.stderr)
        model = random_init_model(args.seed)
    else:
        model = load_checkpoint(path)
    if args.roi:  # checked by roi_spec when parsed
        model = model.with_proposer(RoIConfig.from_spec(args.roi))
    model.precision = getattr(args, "precision", "fp32")
    return model.eval(), path


def default_params(family: str, extent: tuple[float, float, float, float]) -> dict[str, float]:
    """A sensible motion of ``family`` in the middle of a terrain of ``extent``: a 12 cm scoop, or a dump."""
    x0, x1, y0, y1 = extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    if family == "dump":
        return dict(x=cx, y=cy, height=0.08, yaw=0.0, pre_pitch=-0.3, post_pitch=1.2)
    return dict(x=cx - 0.08, y=cy, yaw=0.0, depth=0.03, attack=0.3, drag_length=0.12, drag_dz=0.0, curl=0.8, lift=0.03)


def _parse_params(family: str, text: str, defaults: dict[str, float] | None = None) -> TrajectoryParams:
    """``name=value,...`` over ``defaults``: each given value overrides one default."""
    values = dict(defaults or {})
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        if not sep:
            raise CLIError(f"--params: expected name=value, got {item!r}")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise CLIError(f"--params: {name.strip()!r} is not a number: {value!r}") from None
    try:
        return TrajectoryParams.from_dict(family, values)
    except TrajectoryError as e:
        raise CLIError(f"--params: {e}") from None


def cmd_families(args) -> None:
    for family, specs in FAMILIES.items():
        print(f"{family} ({len(specs)} parameters)")
        for s in specs:  # x, y are only bounded by the terrain (the planner's workspace)
            limits = "workspace" if s.name in ("x", "y") else f"[{s.low:g}, {s.high:g}]"
            print(f"  {s.name:<12} {limits:<14} {s.unit:<4} {s.doc}")


def cmd_info(args) -> None:
    model, path = _load_model(args)
    n_params = sum(p.numel() for p in model.parameters())
    print(json.dumps({
        "checkpoint": str(path) if path else None,
        "parameters": n_params,
        "terrain_density": model.fill_density,  # particles per m^3 heightmaps are filled at
        "precision": model.precision,
        "gnn": model.gnn_config.to_dict(),
        "roi": model.roi_config.to_dict(),
        "scoop": model.scoop.to_dict(),
    }, indent=2))


def cmd_predict(args) -> None:
    import torch

    import numpy as np

    from lgbnd.beds import default_bed
    from lgbnd.io import load_cloud, load_heightmap, save_heightmap
    from lgbnd.rollout import rollout
    from lgbnd.terrain import TerrainStore
    from lgbnd.trajectory import trajectory_poses
    from lgbnd_types import cloud_heightmap

    torch.set_num_threads(args.threads)
    model, _ = _load_model(args)
    if args.terrain and Path(args.terrain).suffix in (".npy", ".ply", ".pcd"):  # a particle cloud, used as is
        cloud = load_cloud(args.terrain)
        store = TerrainStore(cloud.positions, history=model.history, frame_id=cloud.frame_id)
        hm = cloud_heightmap(cloud, 0.025)
    else:
        hm = load_heightmap(args.terrain) if args.terrain else default_bed()
        store = TerrainStore.from_heightmap(hm, depth=args.depth, density=args.density or model.fill_density,
                                            history=model.history)
    params = _parse_params(args.family, args.params or "", default_params(args.family, hm.extent))
    p = params.as_dict()
    surface = store.surface_height(p["x"], p["y"])
    if not np.isfinite(surface):
        raise CLIError(f"no terrain under the entry point ({p['x']:g}, {p['y']:g})")
    path = trajectory_poses(params, surface)
    t0 = time.perf_counter()
    result = rollout(model, store, [path])
    elapsed = time.perf_counter() - t0
    after = result.heightmap(store, 0, hm.resolution, hm.origin, hm.shape)
    moved = np.linalg.norm(result.positions[0] - store.positions[result.ids[0]], axis=1)
    diff = np.nan_to_num(after.data - hm.data)
    counts = result.active_counts[0]
    print(f"terrain: {len(store)} particles, heightmap {hm.shape[1]}x{hm.shape[0]} at {hm.resolution * 100:g} cm")
    print(f"trajectory: {params.family} {json.dumps({k: round(v, 4) for k, v in p.items()})}")
    print(f"steps: {len(path) - 1} ({(len(path) - 1) * 0.1:.1f} s of motion), predicted in {elapsed:.2f} s")
    print(f"RoI size per step: mean {counts.mean():.0f}, max {counts.max()} (of {len(result.ids[0])} in reach)")
    change = float(np.abs(diff).max())
    print(f"particles moved > 1 cm: {(moved > 0.01).sum()}; max height change {change * 100:.2f} cm")
    reach = PLAUSIBLE_DEPTH + model.scoop.wall_height  # the deepest cut plus a scoop full of material
    if change > reach:
        print(f"warning: a height change of {change * 100:.1f} cm is more than one motion can make (~{reach * 100:.0f} cm); "
              "the model is untrained or far from its training data", file=sys.stderr)
    if args.out:
        save_heightmap(after, args.out)
        print(f"wrote {args.out}")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lgbnd", description="Localized graph-based neural dynamics for terrain")
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("families", help="list the trajectory families and their parameters").set_defaults(func=cmd_families)

    def model_options(p):
        p.add_argument("--checkpoint", help="checkpoint folder (default: the one shipped in models/)")
        p.add_argument("--roi", type=roi_spec, help="override the RoI proposer: learned | full | geo:DIAMETER_CM")
        p.add_argument("--seed", type=int, default=0, help="seed for an untrained model")
        p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                       help="GNN arithmetic: fp32 (exact) or bf16 (AMX tiles / autocast; faster where the CPU has "
                            "AMX or AVX-512 BF16, much slower where it has neither; rollouts drift; see bench/RESULTS.md)")

    info = sub.add_parser("info", help="describe a checkpoint")
    model_options(info)
    info.set_defaults(func=cmd_info)

    pred = sub.add_parser("predict", help="predict the terrain after one trajectory")
    model_options(pred)
    pred.add_argument("--terrain", help="heightmap .npz, or a particle cloud .npy/.ply/.pcd (default: a synthetic 0.5 m bed)")
    pred.add_argument("--family", default="pds", choices=sorted(FAMILIES))
    pred.add_argument("--params", help="comma-separated name=value, each overriding one default (see `lgbnd families`)")
    pred.add_argument("--depth", type=float, default=0.05, help="fill depth below the surface, m")
    pred.add_argument("--density", type=float,
                      help="particles per m^3 to fill a heightmap with (default: the model's training density)")
    pred.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    pred.add_argument("--out", type=writable_file, help="write the predicted heightmap (.npz)")
    pred.set_defaults(func=cmd_predict)

    for module in SUBCOMMAND_MODULES:  # each adds its own subcommands; imports stay lazy inside them
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        status = args.func(args)  # a command may return its exit status (lgbnd plan: the verdict)
    except (CLIError, TerrainError, TrajectoryError, ValueError, FileNotFoundError, FloatingPointError) as e:
        print(f"lgbnd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        extra = EXTRA_OF_MODULE.get((e.name or "").partition(".")[0])
        if extra is None:
            raise
        hint = f"pip install 'lgbnd[{extra}]'"
        print(f"lgbnd {args.command}: error: needs the {extra!r} extra (no module {e.name!r}): {hint}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head`
        sys.stderr.close()
        return 0
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
