"""``lgbnd plan``: the next trajectory towards a target heightmap (MPPI with L-GBND, or the heuristic).

Exit status: 0 a trajectory predicted to improve on doing nothing; 1 no improving
trajectory found (the plan is to do nothing); 3 nothing evaluated within the budget
(do nothing); 2 bad input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

def _load_mask(path: str, shape: tuple[int, int]) -> np.ndarray:
    from lgbnd.cli.options import CLIError

    p = Path(path)
    if not p.is_file():
        raise CLIError(f"--mask {path}: no such file")
    try:
        if p.suffix == ".npy":
            mask = np.load(p, allow_pickle=False)
        else:
            with np.load(p, allow_pickle=False) as f:
                key = "mask" if "mask" in f else ("data" if "data" in f else None)
                if key is None:
                    raise CLIError(f"--mask {path}: expected a .npy array or an .npz with a 'mask' array")
                mask = f[key]
    except (ValueError, OSError) as e:
        raise CLIError(f"--mask {path}: unreadable ({e})") from None
    if mask.shape != tuple(shape):
        raise CLIError(f"--mask {path}: shape {mask.shape} does not match the target's {tuple(shape)}")
    if mask.dtype != bool:  # 0/1 numbers or a heightmap: known / non-zero cells count
        mask = np.isfinite(mask) & (mask != 0)
    return mask


def _read_heightmap(load, path: str, option: str):
    from lgbnd.cli.options import CLIError

    try:
        return load(path)
    except (TypeError, AttributeError) as e:  # e.g. a .npy array instead of a heightmap .npz
        raise CLIError(f"{option} {path}: not a heightmap .npz (needs data, resolution, origin, frame_id): {e}") from None


EXIT_STATUS = {"improves": 0, "no_improvement": 1, "not_evaluated": 3}
POSE_FIELDS = "X,Y,Z,YAW,PITCH,ROLL"


def tool_pose_spec(text: str) -> np.ndarray:
    """--tool-pose: six finite numbers (m, rad), checked when parsed so the error names the option."""
    import argparse
    import math

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {POSE_FIELDS} (6 finite numbers, m and rad), got {text!r}")
    return np.array(values, np.float64)


def cmd_plan(args) -> int:
    import torch

    from lgbnd.cli.options import CLIError, load_model
    from lgbnd.plan.heuristic import plan_heuristic
    from lgbnd.io import load_heightmap
    from lgbnd.model.machine import check_shards, describe_device, device_label, resolve_device
    from lgbnd.plan import EXCESS_SHARE, HEURISTIC_PROPOSALS, as_store, describe, motion_ranges, plan_mppi, planner_dynamics
    from lgbnd_types import boxes_overlap

    torch.set_num_threads(args.threads)
    if args.budget is not None and not args.budget >= 0:
        raise CLIError(f"--budget must be >= 0 seconds, got {args.budget}")
    if args.batch < 1:
        raise CLIError(f"--batch must be >= 1, got {args.batch}")
    if args.iterations is not None and args.iterations < 1:
        raise CLIError(f"--iterations must be >= 1, got {args.iterations}")
    if args.planner == "mppi" and args.budget is None and args.iterations is None:
        raise CLIError("give --budget SECONDS (and/or --iterations N)")
    if args.state == "holding" and args.tool_pose is None:  # else the plan is a dump of an empty scoop
        raise CLIError(f"--state holding needs --tool-pose {POSE_FIELDS}: where the scoop is now (the material "
                       "inside it is what it holds)")
    if args.state == "empty" and args.tool_pose is not None:
        raise CLIError("--tool-pose applies only with --state holding (an empty scoop holds nothing)")
    if args.shards > 1 and resolve_device(args.device).type != "cpu":  # shards are CPU processes; a GPU batches in one
        raise CLIError(f"--shards {args.shards} splits MPPI batches over CPU processes: give --shards 1 with "
                       f"--device {args.device}")
    check_shards(args.shards)
    terrain = _read_heightmap(load_heightmap, args.terrain, "--terrain")
    target = _read_heightmap(load_heightmap, args.target, "--target")
    if target.frame_id != terrain.frame_id:  # the rule of /v1/plan: coordinates in two frames cannot be compared
        raise CLIError(f"--target {args.target}: frame_id is {target.frame_id!r} but the terrain (--terrain) is in "
                       f"{terrain.frame_id!r}")
    mask = _load_mask(args.mask, target.shape) if args.mask else None
    tx0, tx1, ty0, ty1 = target.extent
    x0, x1, y0, y1 = terrain.extent
    if not boxes_overlap(target.extent, terrain.extent):
        raise CLIError(f"the target ({tx0:g}..{tx1:g}, {ty0:g}..{ty1:g} m) does not overlap the terrain "
                       f"({x0:g}..{x1:g}, {y0:g}..{y1:g} m)")
    # one fill (the model's density, the same seed) for both planners: the same input scores the same "now";
    # they get the heightmap itself, so they score like with like (lgbnd.plan.Scorer)
    model, path = load_model(args)
    fill = dict(depth=args.depth, density=args.density or model.fill_density)
    store = as_store(terrain, fill["depth"], fill["density"], history=model.history)
    if args.planner == "mppi":
        print(f"model: {path if path else 'random init (untrained)'} ({model.precision}) on "
              f"{device_label(describe_device(model.device))}; terrain {len(store)} particles"
              + (f"; batches sharded over {args.shards} processes" if args.shards > 1 else "")
              + ("; searching all motions, not only the trained ones" if args.motions == "all" else ""))
        dynamics = planner_dynamics(model, args.shards)  # workers start here, before the budget's clock
        try:
            result = plan_mppi(dynamics, terrain, target, mask=mask, state=args.state, budget=args.budget, **fill,
                               batch_size=args.batch, seed=args.seed, iterations=args.iterations, tool_pose=args.tool_pose,
                               temperature=args.temperature, heuristic_proposals=HEURISTIC_PROPOSALS,
                               excess_share=EXCESS_SHARE,
                               param_ranges=motion_ranges(args.motions, model.trained_motions))
        finally:
            dynamics.close()
    else:
        result = plan_heuristic(terrain, target, mask=mask, state=args.state, scoop=model.scoop, tool_pose=args.tool_pose,
                                **fill)
    for line in describe(result):
        print(line)
    if args.out:  # whatever the verdict: a rejected candidate is worth seeing too
        write_picture(args.out, result, store, target, mask, args.state, args.tool_pose, model.scoop)
    return EXIT_STATUS[result.verdict]


PICTURED = {"improves": "the terrain predicted after the plan", "no_improvement": "the rejected candidate (dashed)",
            "not_evaluated": "nothing evaluated"}


def write_picture(out: str, result, store, target, mask, state: str, tool_pose, scoop) -> None:
    """The plan's figure (``lgbnd.plan.picture.plan_figure``, as ``lgbnd demo`` draws it) into ``out``."""
    from lgbnd.plan import carried_particles, current_heightmap
    from lgbnd.plan.picture import plan_figure

    # the terrain now on the target's grid as the planners see it: held material left out
    now = current_heightmap(store, target.grid, carried_particles(store, state, tool_pose, scoop))
    fig = plan_figure(result, now, target, mask)
    fig.savefig(out, dpi=110)
    print(f"wrote {out} (the terrain now, the target, {PICTURED[result.verdict]}; heights in mm)")


def register(sub) -> None:
    from lgbnd.cli.options import device_option, picture_file, random_init_option, roi_spec
    from lgbnd_types import MOTIONS, PRECISIONS

    p = sub.add_parser("plan", help="plan the next trajectory towards a target heightmap",
                       description="Exit status: 0 improves, 1 no improving trajectory (do nothing), "
                       "3 nothing evaluated within the budget (do nothing), 2 bad input.")
    p.add_argument("--terrain", required=True, help="current terrain heightmap .npz")
    p.add_argument("--target", required=True, help="target heightmap .npz (NaN cells: don't care)")
    p.add_argument("--budget", type=float, default=None, help="time budget in seconds (mppi)")
    p.add_argument("--batch", type=int, default=64, help="samples per MPPI iteration (rolled out as one batch)")
    p.add_argument("--iterations", type=int, default=None, help="fixed number of MPPI iterations")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (and the seed of an untrained model)")
    p.add_argument("--checkpoint", help="checkpoint folder (default: the default one of LGBND_MODELS_DIR or models/)")
    random_init_option(p)
    p.add_argument("--roi", type=roi_spec, help="override the RoI proposer: learned | full | geo:DIAMETER_CM")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help="GNN arithmetic: fp32 (exact) or bf16")
    device_option(p)
    p.add_argument("--state", choices=("empty", "holding"), default="empty", help="scoop state now")
    p.add_argument("--tool-pose", type=tool_pose_spec, metavar=POSE_FIELDS,
                   help="where the scoop tip is now, in the terrain's frame (m, rad); needed with --state holding: "
                        "the material inside the scoop there is what it holds (a negative first number: --tool-pose=-0.1,...)")
    p.add_argument("--mask", help="cells that matter: .npy bool array or .npz with 'mask', target-shaped")
    p.add_argument("--planner", choices=("mppi", "heuristic"), default="mppi")
    p.add_argument("--motions", choices=MOTIONS, default="trained",
                   help="MPPI's search box: only the depths, drags, curls, lifts and dump heights of the simulator's "
                        "training episodes, where the model's predictions hold (trained, the default), or every "
                        "valid motion (all)")
    p.add_argument("--temperature", type=float, default=None,
                   help="MPPI lambda in metres of mean L1 (default: set per iteration from the batch's costs)")
    p.add_argument("--depth", type=float, default=0.05, help="fill depth below the surface, m")
    p.add_argument("--density", type=float, help="particles per m^3 (default: the model's training density)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--shards", type=int, default=1,
                   help="processes each MPPI batch is split over (this one + N-1 workers, one torch thread each); "
                        "1 to the CPU cores this process may use (more is refused: they would take turns)")
    p.add_argument("--out", type=picture_file,
                   help="write the plan's picture (.png/.pdf/.svg): the terrain now, the target, the prediction "
                        "(or the rejected candidate, its path dashed)")
    p.set_defaults(func=cmd_plan)
