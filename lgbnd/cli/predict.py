"""``lgbnd families``, ``lgbnd info`` and ``lgbnd predict``: the trajectory families, a checkpoint, one prediction."""

from __future__ import annotations

import json
import sys
import time

from lgbnd.cli.options import CLIError, load_model, model_options, writable_file
from lgbnd_types import FAMILIES, TrajectoryError, TrajectoryParams

PLAUSIBLE_DEPTH = 0.08  # m, the deepest entry of the pds family (its `depth` range)


def default_params(family: str, extent: tuple[float, float, float, float]) -> dict[str, float]:
    """A sensible motion of ``family`` in the middle of a terrain of ``extent``: a 12 cm scoop, or a dump of
    what that scoop picked up. The dump is made as the simulator's training dumps are: beside the scoop's cut
    (more than 10 cm from its entry; over the cut, material it lifted still stands there), starting at the pitch
    the scoop ends at (attack - curl), 8 cm above the surface."""
    x0, x1, y0, y1 = extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    scoop = dict(x=cx - 0.08, y=cy, yaw=0.0, depth=0.03, attack=0.3, drag_length=0.12, drag_dz=0.0, curl=0.8, lift=0.03)
    if family == "dump":
        return dict(x=cx, y=cy + min(0.12, (y1 - y0) / 4), height=0.08, yaw=0.0,
                    pre_pitch=scoop["attack"] - scoop["curl"], post_pitch=1.2)
    return scoop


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
    from lgbnd.model.machine import describe_device

    model, path = load_model(args)
    n_params = sum(p.numel() for p in model.parameters())
    print(json.dumps({
        "checkpoint": str(path) if path else None,
        "random_init": path is None,  # untrained weights (--random-init)
        "parameters": n_params,
        "terrain_density": model.fill_density,  # particles per m^3 heightmaps are filled at
        "precision": model.precision,
        **describe_device(model.device),  # where --device put it: "device" and its "device_name"
        "gnn": model.gnn_config.to_dict(),
        "roi": model.roi_config.to_dict(),
        "scoop": model.scoop.to_dict(),
        # the scoop as a solid (its plates push particles out), as the checkpoint records it; null: off
        "plate_collision": None if model.plate_collision is None else model.plate_collision.to_dict(),
    }, indent=2))


def cmd_predict(args) -> None:
    import torch

    import numpy as np

    from lgbnd.sim.beds import default_bed
    from lgbnd.io import is_cloud_file, load_cloud, load_heightmap, save_heightmap
    from lgbnd.model.machine import describe_device, device_label
    from lgbnd.model.rollout import execute, held_ids, rollout
    from lgbnd.model.terrain import TerrainStore
    from lgbnd.model.tool import held_mask
    from lgbnd.model.trajectory import trajectory_poses
    from lgbnd_types import cloud_heightmap

    torch.set_num_threads(args.threads)
    model, _ = load_model(args)
    if args.terrain and is_cloud_file(args.terrain):  # a particle cloud, used as is
        cloud = load_cloud(args.terrain)
        store = TerrainStore(cloud.positions, history=model.history, frame_id=cloud.frame_id)
        hm = cloud_heightmap(cloud, 0.025)
    else:
        hm = load_heightmap(args.terrain) if args.terrain else default_bed()
        store = TerrainStore.from_heightmap(hm, depth=args.depth, density=args.density or model.fill_density,
                                            history=model.history)
    params = _parse_params(args.family, args.params or "", default_params(args.family, hm.extent))
    p = params.as_dict()
    t0 = time.perf_counter()
    carried, loaded_by = None, None
    if params.family == "dump":  # an empty scoop dumps nothing: the default scoop fills it first
        loaded_by = TrajectoryParams.from_dict("pds", default_params("pds", hm.extent))
        load = loaded_by.as_dict()
        load_surface = store.surface_height(load["x"], load["y"])
        if not np.isfinite(load_surface):
            raise CLIError(f"no terrain under the entry point ({load['x']:g}, {load['y']:g}) of the default scoop "
                           "that loads the scoop for the dump")
        load_path = trajectory_poses(loaded_by, load_surface)
        execute(model, store, load_path)  # in place: the dump starts from the terrain the scoop left
        carried = (held_ids(store, load_path[-1], model.scoop), load_path[-1])
    surface = store.surface_height(p["x"], p["y"], exclude=None if carried is None else carried[0])
    if not np.isfinite(surface):
        raise CLIError(f"no terrain under the entry point ({p['x']:g}, {p['y']:g})")
    path = trajectory_poses(params, surface)
    result = rollout(model, store, [path], carried=carried)
    elapsed = time.perf_counter() - t0
    after = result.heightmap(store, 0, hm.resolution, hm.origin, hm.shape)
    moved = np.linalg.norm(result.positions[0] - store.positions[result.ids[0]], axis=1)
    diff = np.nan_to_num(after.data - hm.data)
    counts = result.active_counts[0]
    print(f"terrain: {len(store)} particles, heightmap {hm.shape[1]}x{hm.shape[0]} at {hm.resolution * 100:g} cm")
    if loaded_by is not None:
        print(f"loaded first by the default scoop: pds {json.dumps({k: round(v, 4) for k, v in loaded_by.as_dict().items()})}"
              f" ({len(load_path) - 1} steps), which holds {carried[0].size} particles; the heights below are "
              "after both motions")
        if carried[0].size == 0:
            print("warning: the default scoop holds nothing here, so the dump moves nothing", file=sys.stderr)
    print(f"trajectory: {params.family} {json.dumps({k: round(v, 4) for k, v in p.items()})}")
    print(f"steps: {len(path) - 1} ({(len(path) - 1) * 0.1:.1f} s of motion), predicted in {elapsed:.2f} s "
          f"on {device_label(describe_device(model.device))}")
    print(f"RoI size per step: mean {counts.mean():.0f}, max {counts.max()} (of {len(result.ids[0])} in reach)")
    change = float(np.abs(diff).max())
    print(f"particles moved > 1 cm: {(moved > 0.01).sum()}; max height change {change * 100:.2f} cm")
    if loaded_by is not None:
        print(f"scoop after the dump holds {int(held_mask(result.positions[0], path[-1], model.scoop).sum())} "
              f"of the {carried[0].size} particles")
    # what the scoop holds at the end rides up with it (a curl and a lift raise it well above the bed): the
    # plausibility check is of the terrain left behind, held material out of it
    held = held_mask(result.positions[0], path[-1], model.scoop)
    left = result.heightmap(store, 0, hm.resolution, hm.origin, hm.shape, drop=held)
    terrain_change = float(np.abs(np.nan_to_num(left.data - hm.data)).max())
    reach = PLAUSIBLE_DEPTH + model.scoop.wall_height  # the deepest cut plus a scoop full of material
    if terrain_change > reach:
        print(f"warning: a height change of the terrain of {terrain_change * 100:.1f} cm (held material left out) is "
              f"more than one motion can make (~{reach * 100:.0f} cm); "
              "the model is untrained or far from its training data", file=sys.stderr)
    if args.out:
        save_heightmap(after, args.out)
        print(f"wrote {args.out}")


def register(sub) -> None:
    sub.add_parser("families", help="list the trajectory families and their parameters").set_defaults(func=cmd_families)

    info = sub.add_parser("info", help="describe a checkpoint")
    model_options(info)
    info.set_defaults(func=cmd_info)

    pred = sub.add_parser("predict", help="predict the terrain after one trajectory")
    model_options(pred)
    pred.add_argument("--terrain", help="heightmap .npz, or a particle cloud .npy/.ply/.pcd (default: a synthetic 0.5 m bed)")
    pred.add_argument("--family", default="pds", choices=sorted(FAMILIES),
                      help="pds: a scoop or push; dump: the default scoop first, then a dump of what it holds")
    pred.add_argument("--params", help="comma-separated name=value, each overriding one default (see `lgbnd families`)")
    pred.add_argument("--depth", type=float, default=0.05, help="fill depth below the surface, m")
    pred.add_argument("--density", type=float,
                      help="particles per m^3 to fill a heightmap with (default: the model's training density)")
    pred.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    pred.add_argument("--out", type=writable_file, help="write the predicted heightmap (.npz)")
    pred.set_defaults(func=cmd_predict)
