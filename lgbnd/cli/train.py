"""``lgbnd train dynamics|roi`` and ``lgbnd eval``."""

from __future__ import annotations

import argparse
import copy
import json
from dataclasses import asdict
from pathlib import Path

from lgbnd.sim.dataset import default_data_dir


def _gnn_overrides(args) -> dict:
    out = {}
    for name in ("hidden", "rounds", "history", "k"):
        v = getattr(args, name, None)
        if v is not None:
            out[name] = v
    if getattr(args, "node_features", None):
        out["node_features"] = args.node_features
    if getattr(args, "carry_prior", None) is not None:
        out["carry_prior"] = args.carry_prior
    return out


def _recipe(args) -> dict:
    """The dynamics recipe options given on the command line (TrainConfig fields)."""
    names = ("noise", "region", "margin", "pushforward", "loss_weighting", "feature_floor")
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def cmd_train(args) -> None:
    import torch

    from lgbnd.learn.training import TrainConfig, train_cnn, train_dynamics, train_roi

    from lgbnd.learn import distributed

    rank, world, _ = distributed.launched_world()
    if world > 1:  # refused before the ranks meet; rank 0 says why, the others just exit with it
        problem = (f"train {args.what} runs in one process: run it without torchrun" if args.what == "finetune"
                   else f"--batch {args.batch} is the global batch and must divide by the {world} ranks "
                        f"(each takes batch / {world} windows)" if args.batch % world else None)
        if problem:
            if rank == 0:
                raise ValueError(problem)
            raise SystemExit(2)
    torch.set_num_threads(args.threads)
    data = args.data or str(default_data_dir() / "train")
    joined = not distributed.world()[1] > 1  # a caller that set up the ranks' group keeps it
    device = distributed.start(args.device)
    try:
        cfg = TrainConfig(
            data=data, out=args.out, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
            device=device, checkpoint_every=args.checkpoint_every, gnn=_gnn_overrides(args), **_recipe(args),
        )
        progress = distributed.is_main()
        if args.what == "dynamics":
            final = train_dynamics(cfg, base=args.base, progress=progress)
        elif args.what == "roi":
            final = train_roi(cfg, base=args.base, progress=progress)
        elif args.what == "cnn":
            final = train_cnn(cfg, progress=progress)
        else:
            final = _finetune(cfg, args)
        if progress:
            print(f"wrote {final}")
    finally:
        if joined:
            distributed.stop()


def _finetune(cfg, args):
    from lgbnd.model.checkpoint import CONFIG, load_checkpoint
    from lgbnd.learn.evaluation import load_windows
    from lgbnd.learn.finetune import cloud_error, finetune, observed_error
    from lgbnd.learn.observed import is_observed, observed_windows

    if not args.base:
        raise ValueError("train finetune needs --base, the pretrained checkpoint")
    if args.horizon < 1:
        raise ValueError(f"train finetune: --horizon must be >= 1 rollout step, got {args.horizon}")
    eval_data = args.eval_data or cfg.data
    real = is_observed(eval_data)  # refuses a mix of observed and simulated folders before training
    base = load_checkpoint(args.base)
    if real:  # robot recordings: the clouds as observed, compared by their surfaces
        windows = observed_windows(eval_data, base.history, args.horizon, args.max_windows, stride=5)
        error = observed_error
    else:  # simulated episodes: pseudo-real clouds (``observe``)
        windows = load_windows(eval_data, base.history, args.horizon, args.max_windows, stride=5)
        error = cloud_error
    final = finetune(cfg, args.base, horizon=args.horizon)
    before, after = error(base, windows, args.horizon), error(load_checkpoint(final), windows, args.horizon)
    # the card's fine-tuning section (lgbnd ship) reads the result from the checkpoint itself
    config_path = Path(final) / CONFIG
    config = json.loads(config_path.read_text())
    config["extra"]["finetune_error"] = {"data": str(eval_data), "observed": real, "horizon": args.horizon,
                                         "windows": before["windows"], "before": before, "after": after}
    partial = config_path.with_suffix(".partial")
    partial.write_text(json.dumps(config, indent=2))
    partial.replace(config_path)
    print(f"{args.horizon}-step error on {before['windows']} {'recorded' if real else 'pseudo-real'} windows of "
          f"{eval_data}: Chamfer {before['chamfer_mm']:.2f} -> {after['chamfer_mm']:.2f} mm, "
          f"EMD {before['emd_mm']:.2f} -> {after['emd_mm']:.2f} mm"
          + (f" (nothing moves: Chamfer {before['no_motion_chamfer_mm']:.2f}, EMD {before['no_motion_emd_mm']:.2f} mm)"
             if real else ""))
    return final


def _run_name(path) -> str:
    """'runs/x/final' -> 'x': a checkpoint is named by its run folder."""
    p = Path(path)
    return p.parent.name if (p.name == "final" or p.name.startswith("step_")) and p.parent.name else p.name


def _proposer_variants(model, path, compare: str | None):
    """(label, model) for each RoI proposer to compare (``--compare learned,full,geo:12``)."""
    from lgbnd.model.roi import RoIConfig

    specs = [p.strip() for p in compare.split(",")] if compare else [model.roi_config.kind]
    for spec in specs:
        try:
            roi = RoIConfig.from_spec(spec)
        except ValueError as e:
            raise ValueError(f"--compare {spec!r}: {e}") from None
        yield f"{_run_name(path)} {roi.name}", (model.with_proposer(roi) if roi != model.roi_config else model)


def _collision_variants(label: str, model, choice: str):
    """(label, model) with the scoop's plates solid or not (``--plate-collision``): "checkpoint" as
    the checkpoint says; "on" also for checkpoints from before it, with the simulator's plates."""
    from lgbnd.model.tool import PlateCollision

    if choice == "checkpoint":
        yield label, model
        return
    for on in (False, True) if choice == "both" else (choice == "on",):
        variant = copy.copy(model)
        variant.plate_collision = (model.plate_collision or PlateCollision()) if on else None
        yield (f"{label} {'solid plates' if on else 'no collision'}" if choice == "both" else label), variant


def cmd_eval(args) -> None:
    if args.what == "plan":
        return cmd_eval_plan(args)
    if args.what == "fidelity":
        return cmd_eval_fidelity(args)
    import torch

    from lgbnd.model.checkpoint import load_checkpoint, load_cnn
    from lgbnd.learn.evaluation import (RigidCarryDynamics, StaticDynamics, evaluate, evaluate_cnn, evaluate_trajectories,
                                  load_episodes, load_windows, markdown_table, shift_windows, trajectory_table)

    torch.set_num_threads(args.threads)
    data = args.data or str(default_data_dir() / "heldout")
    checkpoints = args.checkpoint or []
    if not checkpoints:
        raise ValueError("lgbnd eval needs at least one --checkpoint")
    first = load_checkpoint(checkpoints[0], args.device)
    baselines = [("no motion", StaticDynamics(first.history)), ("rigid carry", RigidCarryDynamics(first.history, first.scoop))]
    predictors = list(baselines)
    for path in checkpoints:
        for label, m in _proposer_variants(load_checkpoint(path, args.device), path, args.compare):
            for label, m in _collision_variants(label, m, args.plate_collision):
                if args.contact_gate in ("on", "both"):
                    predictors.append((label, m))
                if args.contact_gate in ("off", "both"):  # what the gate changes (lgbnd.model.dynamics.LGBND.live_samples)
                    ungated = copy.copy(m)
                    ungated.contact_gate = False
                    predictors.append((f"{label} ungated", ungated))
    report: dict = {"data": data, "horizon": args.horizon}
    if args.horizon > 0:
        windows = load_windows(data, first.history, args.horizon, args.max_windows, args.stride)
        results = [evaluate(m, windows, label, batch=args.batch, progress=label not in dict(baselines))
                   for label, m in predictors]
        if args.z_shift:
            shifted = shift_windows(windows, -args.z_shift, args.z_shift, seed=0)
            results += [evaluate(m, shifted, f"{label} z±{args.z_shift:g} m", batch=args.batch, progress=True)
                        for label, m in predictors[len(baselines):]]
        print(f"## {args.horizon}-step windows ({len(windows)}, {data})\n")
        print(markdown_table(results, args.horizon))
        report["windows"] = [r.to_dict() for r in results]
        if args.cnn:
            cnn = load_cnn(args.cnn)
            rows = [evaluate_cnn(cnn, windows)]
            if args.z_shift:
                rows.append(evaluate_cnn(cnn, shift_windows(windows, -args.z_shift, args.z_shift, 0), f"2-D CNN z±{args.z_shift:g} m"))
            for r in rows:
                print(f"| {r['name']} | {r['windows']} | heightmap L1 {args.horizon}-step {r['heightmap_l1_mm']:.3f} mm "
                      f"(1-step {r['one_step_heightmap_l1_mm']:.3f} mm) |")
            report["cnn"] = rows
    if args.episodes:
        episodes = load_episodes(data, args.episodes)
        traj = [evaluate_trajectories(m, episodes, label, progress=True) for label, m in predictors]
        print(f"\n## Whole trajectories ({len(episodes)} episodes from their first frame, {data})\n")
        print(trajectory_table(traj))
        report["trajectories"] = [r.to_dict() for r in traj]
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


def cmd_eval_fidelity(args) -> None:
    import torch

    from lgbnd.learn.closed_loop import TrialSettings
    from lgbnd.learn.fidelity import (FidelitySettings, evaluate, load_decisions, make_decisions, save_decisions,
                                      summarise, table)
    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd.model.machine import describe_machine
    from lgbnd.model.models_dir import default_checkpoint

    torch.set_num_threads(args.threads)
    path = (args.checkpoint or [None])[0] or default_checkpoint()
    if path is None:
        raise ValueError("lgbnd eval fidelity needs --checkpoint (no shipped checkpoint in models/)")
    model = load_checkpoint(path, args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.decisions:
        decisions, beds = load_decisions(Path(args.decisions))
    else:
        beds = TrialSettings(cubes=args.cubes)
        decisions = make_decisions(args.tasks.split(","), args.trials, args.trajectories, beds, model.scoop)
        save_decisions(decisions, out / "decisions.json", beds)
        print(f"{len(decisions)} decisions from the heuristic's closed loop: {out / 'decisions.json'}")
    settings = FidelitySettings(mppi_iterations=args.iterations or 3, batch=args.batch_size, random=args.random,
                                repeats=args.repeats, motions=args.motions)
    result = out / "fidelity.json"
    header = {"checkpoint": str(path), "decisions": len(decisions), "settings": asdict(settings)}
    earlier = json.loads(result.read_text()) if result.exists() else {}
    done = earlier.get("rows", []) if all(earlier.get(k) == v for k, v in header.items()) else []
    if done:
        print(f"resuming {result}: {len({r['index'] for r in done})} of {len(decisions)} decisions judged already")

    def write(rows, summary=None):  # after every decision, so an interrupted run resumes
        body = {**header, "machine": describe_machine(args.device), "summary": summary, "rows": rows}
        partial = result.with_suffix(".partial")
        partial.write_text(json.dumps(body, indent=1))
        partial.replace(result)

    rows = evaluate(model, decisions, beds, settings, done=done, after_each=write)
    summary = summarise(rows)
    write(rows, summary)
    print(f"## Planning fidelity: {path}, {len(decisions)} decisions, {len(rows)} candidates\n")
    print(table(summary))


def cmd_eval_plan(args) -> None:
    import torch

    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd.learn.closed_loop import TrialSettings, batch_sweep, merge_runs, run_trials, write_report
    from lgbnd.model.machine import check_shards

    check_shards(args.shards)  # before hours of trials: more shards than cores take turns on them
    torch.set_num_threads(args.threads)
    path = (args.checkpoint or [None])[0] or default_checkpoint()
    if path is None:
        raise ValueError("lgbnd eval plan needs --checkpoint (no shipped checkpoint in models/)")
    model = load_checkpoint(path, args.device)
    min_gain = None if args.min_gain is None else args.min_gain * 1e-3
    search = {k: v for k, v in (("heuristic_proposals", args.heuristic_proposals), ("excess_share", args.excess_share),
                                ("min_gain", min_gain)) if v is not None}  # unset: TrialSettings' defaults
    settings = TrialSettings(trials=args.trials, trajectories=args.trajectories, budget=args.budget,
                             batch=args.batch_size, iterations=args.iterations, cubes=args.cubes, shards=args.shards,
                             motions=args.motions, bed_settle=args.bed_settle, **search)
    earlier = json.loads(Path(args.merge).read_text()) if args.merge else None
    if earlier is not None:
        merge_runs({}, earlier, settings)  # refuse a run of other trials before hours of planning
    results = run_trials(model, args.tasks.split(","), args.planners.split(","), settings, workers=args.workers,
                         checkpoint=path, device=args.device, record=Path(args.record) if args.record else None)
    if earlier is not None:
        results = merge_runs(results, earlier, settings)
    from lgbnd.model.machine import describe_machine

    report = write_report(results, [], Path(args.out), describe_machine(args.device), settings)  # kept if the sweep fails
    batches = [int(b) for b in args.batches.split(",")] if args.batches else []
    if batches:
        sweep = [row for budget in args.sweep_budgets for row in batch_sweep(model, batches, budget, settings)]
        report = write_report(results, sweep, Path(args.out), describe_machine(args.device), settings)
    print(report.read_text())


def register(sub) -> None:
    from lgbnd.cli.options import existing_file, writable_file
    from lgbnd_types import MOTIONS

    train = sub.add_parser("train", help="train the dynamics GNN, the RoI proposer or the 2-D CNN baseline")
    train.add_argument("what", choices=["dynamics", "roi", "cnn", "finetune"],
                       help="finetune: Chamfer + EMD on observed clouds without correspondences")
    train.add_argument("--data", help="dataset folder, or several joined by ':' and read as one "
                                      "(default: $LGBND_DATA_DIR or ~/.cache/lgbnd/data, /train)")
    train.add_argument("--out", required=True, help="run folder: checkpoints step_N/, final/, train_log.csv")
    train.add_argument("--base", help="start from this checkpoint (roi: the dynamics checkpoint to extend)")
    train.add_argument("--steps", type=int, default=2000)
    train.add_argument("--batch", type=int, default=4,
                       help="windows per step; under torchrun the global batch, split evenly over the ranks")
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="cpu")
    train.add_argument("--threads", type=int, default=1)
    train.add_argument("--checkpoint-every", type=int, default=250)
    train.add_argument("--hidden", type=int)
    train.add_argument("--rounds", type=int)
    train.add_argument("--history", type=int)
    train.add_argument("--k", type=int)
    train.add_argument("--node-features", choices=["normals", "none", "z"])
    recipe = train.add_argument_group("dynamics recipe (defaults: v0's; see docs/data-and-training.md)")
    recipe.add_argument("--region", choices=["proposer", "moving"],
                        help="GNN training region: the proposer's selection plus the moving set, or the moving set "
                             "dilated by --margin (default moving)")
    recipe.add_argument("--margin", type=float, help="m, dilation of the moving set for --region moving (0.02)")
    recipe.add_argument("--noise", type=float, help="m, std of the noise on input displacements (2e-4)")
    recipe.add_argument("--pushforward", type=float,
                        help="fraction of steps trained one model step ahead, on its own prediction (0)")
    recipe.add_argument("--loss-weighting", choices=["particle", "window"],
                        help="pool the MSE over particles, or average each window first (default particle)")
    recipe.add_argument("--feature-floor", type=float, help="smallest node/edge normaliser std (1e-6)")
    recipe.add_argument("--carry-prior", action=argparse.BooleanOptionalAction, default=None,
                        help="held particles: rigid-carry displacement as a feature, the GNN predicts the residual")
    train.add_argument("--horizon", type=int, default=3, help="finetune: rollout steps per window")
    train.add_argument("--eval-data", help="finetune: dataset for the before/after error (default: --data)")
    train.add_argument("--max-windows", type=int, default=40, help="finetune: windows in the before/after error")
    train.set_defaults(func=cmd_train)

    ev = sub.add_parser("eval", help="dynamics: held-out rollout errors; plan: closed-loop tasks in SAPIEN")
    ev.add_argument("what", nargs="?", choices=["dynamics", "plan", "fidelity"], default="dynamics")
    ev.add_argument("--checkpoint", action="append", help="checkpoint folder (repeat to compare)")
    ev.add_argument("--data", help="held-out dataset folder (default: .../data/heldout)")
    ev.add_argument("--compare", help="proposers to compare, e.g. learned,full,geo:6,geo:12,geo:18")
    ev.add_argument("--cnn", help="also score this 2-D CNN baseline checkpoint (lgbnd train cnn)")
    ev.add_argument("--horizon", type=int, default=10, help="steps per window (0: no window evaluation)")
    ev.add_argument("--episodes", type=int, default=0,
                    help="also roll out up to N whole episodes (trajectories) from their first frame (default 0)")
    ev.add_argument("--max-windows", type=int, default=200)
    ev.add_argument("--stride", type=int, default=5, help="frames between window starts")
    ev.add_argument("--batch", type=int, default=8)
    ev.add_argument("--z-shift", type=float, default=0.0, help="also evaluate with the scene shifted in z by U(-s, s)")
    ev.add_argument("--plate-collision", choices=("checkpoint", "on", "off", "both"), default="checkpoint",
                    help="the scoop's plates as solids (what a step moves into one is pushed back out): as the "
                         "checkpoint says, on (the simulator's plates for checkpoints without them), off, or both: "
                         "a row each")
    ev.add_argument("--contact-gate", choices=("on", "off", "both"), default="on",
                    help="the model's contact gate (a step with nothing in reach of the scoop and nothing moving "
                         "moves nothing); both: a row each")
    ev.add_argument("--device", default="cpu")
    ev.add_argument("--threads", type=int, default=1)
    ev.add_argument("--json", type=writable_file, help="also write the results as JSON")
    plan = ev.add_argument_group("eval plan")
    plan.add_argument("--tasks", default="hole,moat")
    plan.add_argument("--planners", default="mppi,heuristic")
    plan.add_argument("--trials", type=int, default=10)
    plan.add_argument("--trajectories", type=int, default=6, help="trajectories per trial")
    plan.add_argument("--budget", type=float, default=2.0, help="planning seconds per trajectory")
    plan.add_argument("--batch-size", type=int, default=16, help="MPPI batch size")
    plan.add_argument("--iterations", type=int, help="MPPI iterations per plan (default: until the budget is spent)")
    plan.add_argument("--batches", default="", help="batch sizes for the fixed-budget sweep, e.g. 1,2,4,8,16")
    plan.add_argument("--sweep-budgets", type=lambda v: [float(b) for b in v.split(",")], default=[1.0],
                      help="budgets (s) of that sweep, comma-separated (default 1)")
    plan.add_argument("--cubes", type=int, default=3200, help="cubes per bed")
    plan.add_argument("--workers", type=int, default=1, help="processes running trials side by side (1 thread each)")
    plan.add_argument("--shards", type=int, default=1,
                      help="processes each MPPI batch is split over, within a trial (lgbnd plan --shards): 1 to "
                           "the CPU cores this process may use")
    plan.add_argument("--out", default="bench", help="folder for PLANNING.md, planning.json, planning_l1.png")
    plan.add_argument("--record", metavar="DIR",
                      help="write every trajectory executed in SAPIEN as a training episode: one dataset folder per "
                           "task and planner under DIR (train on them with --data DIR)")
    plan.add_argument("--motions", choices=MOTIONS, default="trained",
                      help="MPPI's search box: only the scoop, push and dump parameters the simulator's training "
                           "episodes span (trained, the default), or every valid motion (all)")
    plan.add_argument("--heuristic-proposals", type=int, metavar="N",
                      help="the heuristic's best N candidates rolled out in each MPPI plan's first batch, next to "
                           "MPPI's own samples (default: lgbnd.plan.mppi.HEURISTIC_PROPOSALS, none)")
    plan.add_argument("--excess-share", type=float, metavar="F",
                      help="share of each MPPI scoop plan's first random samples whose drag is centred on a cell "
                           "standing above the target (default: lgbnd.plan.mppi.EXCESS_SHARE; 0: all uniform)")
    plan.add_argument("--min-gain", type=float, metavar="MM",
                      help="an MPPI scoop is executed only when predicted to lower the L1 by more than this "
                           "(mm; default 0: any predicted gain)")
    plan.add_argument("--bed-settle", type=int, choices=(1, 2), default=1, metavar="GENERATOR",
                      help="settle the beds as this generator settles its own: 1 (the default, every published "
                           "closed-loop number) or 2, which wakes each bed 6 times first so far less of it sinks "
                           "while a scoop works elsewhere")
    plan.add_argument("--merge", type=existing_file, metavar="PLANNING_JSON",
                      help="add the planners of an earlier run of the same trials on this kind of machine (its "
                           "planning.json) that this run does not play, e.g. the heuristic's, which uses no model time")
    fid = ev.add_argument_group("eval fidelity (also --tasks, --trials, --trajectories, --batch-size, --iterations "
                                "(default 3), --cubes, --motions, --out)")
    fid.add_argument("--decisions", type=existing_file, metavar="JSON",
                     help="the decisions to judge (an earlier run's decisions.json); default: made from the "
                          "heuristic's closed loop on --tasks, --trials beds, --trajectories decisions each")
    fid.add_argument("--random", type=int, default=4, help="uniform full-range trajectories per decision (default 4)")
    fid.add_argument("--repeats", type=int, default=2,
                     help="SAPIEN executions of each candidate from the saved state (default 2)")
    ev.set_defaults(func=cmd_eval)
