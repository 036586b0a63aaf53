"""The ``lgbnd`` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from lgbnd_types import FAMILIES, TerrainError, TrajectoryError, TrajectoryParams

REPO_MODELS = Path(__file__).resolve().parent.parent / "models"
SUBCOMMAND_MODULES = (
    "lgbnd.sim.cli_simulate",  # simulate
    "lgbnd.train_cli",  # train, eval
    "lgbnd.plan_cli",  # plan
    "lgbnd.serve_cli",  # serve, demo
    "lgbnd.worker_cli",  # worker
    "lgbnd.log_cli",  # replay, log
    "lgbnd.ship_cli",  # ship
)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def default_checkpoint() -> Path | None:
    """The shipped checkpoint: the first folder in models/ holding a config.json."""
    if REPO_MODELS.is_dir():
        for d in sorted(REPO_MODELS.iterdir()):
            if (d / "config.json").is_file():
                return d
    return None


def _load_model(args):
    import torch

    from lgbnd.checkpoint import load_checkpoint
    from lgbnd.dynamics import LGBND
    from lgbnd.roi import RoIConfig

    path = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if path is None:
        print("note: no trained checkpoint in models/ yet; using a randomly initialised (untrained) model", file=sys.stderr)
        torch.manual_seed(args.seed)
        model = LGBND()
    else:
        model = load_checkpoint(path)
    if args.roi:
        kind, _, diameter = args.roi.partition(":")
        roi = RoIConfig(kind=kind, diameter=float(diameter) / 100 if diameter else 0.12)
        model = model.with_proposer(roi)
    return model.eval(), path


def _parse_params(family: str, text: str) -> TrajectoryParams:
    values = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        if not sep:
            raise CLIError(f"--params: expected name=value, got {item!r}")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise CLIError(f"--params: {name.strip()!r} is not a number: {value!r}") from None
    return TrajectoryParams.from_dict(family, values)


def cmd_families(args) -> None:
    for family, specs in FAMILIES.items():
        print(f"{family} ({len(specs)} parameters)")
        for s in specs:
            print(f"  {s.name:<12} [{s.low:g}, {s.high:g}] {s.unit:<4} {s.doc}")


def cmd_info(args) -> None:
    model, path = _load_model(args)
    n_params = sum(p.numel() for p in model.parameters())
    print(json.dumps({
        "checkpoint": str(path) if path else None,
        "parameters": n_params,
        "gnn": model.gnn_config.to_dict(),
        "roi": model.roi_config.to_dict(),
        "scoop": model.scoop.to_dict(),
    }, indent=2))  # fmt: skip


def cmd_predict(args) -> None:
    import torch

    from lgbnd.io import load_cloud, load_heightmap, save_heightmap
    from lgbnd.rollout import rollout
    from lgbnd.terrain import TerrainStore
    from lgbnd.trajectory import trajectory_poses
    from lgbnd_types import Heightmap, cloud_heightmap

    torch.set_num_threads(args.threads)
    model, _ = _load_model(args)
    if args.terrain and Path(args.terrain).suffix in (".npy", ".ply", ".pcd"):  # a particle cloud, used as is
        cloud = load_cloud(args.terrain)
        store = TerrainStore(cloud.positions, history=model.history, frame_id=cloud.frame_id)
        hm = cloud_heightmap(cloud, 0.025)
    else:
        if args.terrain:
            hm = load_heightmap(args.terrain)
        else:  # a gently undulating 0.5 m x 0.5 m bed, 5 cm deep
            x = np.linspace(0, np.pi, 20)
            hm = Heightmap((0.05 + 0.01 * np.sin(2 * x)[None] * np.cos(x)[:, None]).astype(np.float32), 0.025)
        store = TerrainStore.from_heightmap(hm, depth=args.depth, density=args.density or model.fill_density,
                                            history=model.history)  # fmt: skip
    if args.params:
        params = _parse_params(args.family, args.params)
    else:
        x0, x1, y0, y1 = hm.extent
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        params = TrajectoryParams.from_dict(
            "pds",
            dict(x=cx - 0.08, y=cy, yaw=0.0, depth=0.03, attack=0.3, drag_length=0.12, drag_dz=0.0, curl=0.8, lift=0.03),
        )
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
    print(f"particles moved > 1 cm: {(moved > 0.01).sum()}; max height change {np.abs(diff).max() * 100:.2f} cm")
    if args.out:
        save_heightmap(after, args.out)
        print(f"wrote {args.out}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lgbnd", description="Localized graph-based neural dynamics for terrain")
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("families", help="list the trajectory families and their parameters").set_defaults(func=cmd_families)

    def model_options(p):
        p.add_argument("--checkpoint", help="checkpoint folder (default: the one shipped in models/)")
        p.add_argument("--roi", help="override the RoI proposer: learned | full | geo:DIAMETER_CM")
        p.add_argument("--seed", type=int, default=0, help="seed for an untrained model")

    info = sub.add_parser("info", help="describe a checkpoint")
    model_options(info)
    info.set_defaults(func=cmd_info)

    pred = sub.add_parser("predict", help="predict the terrain after one trajectory")
    model_options(pred)
    pred.add_argument("--terrain", help="heightmap .npz, or a particle cloud .npy/.ply/.pcd (default: a synthetic 0.5 m bed)")
    pred.add_argument("--family", default="pds", choices=sorted(FAMILIES))
    pred.add_argument("--params", help="comma-separated name=value (see `lgbnd families`)")
    pred.add_argument("--depth", type=float, default=0.05, help="fill depth below the surface, m")
    pred.add_argument("--density", type=float,
                      help="particles per m^3 to fill a heightmap with (default: the model's training density)")
    pred.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    pred.add_argument("--out", help="write the predicted heightmap (.npz)")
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
    except BrokenPipeError:  # output piped into `head`
        sys.stderr.close()
        return 0
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
