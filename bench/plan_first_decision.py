"""How good is one budgeted MPPI plan? The predicted gain of the first decision, per setting.

The closed loop (``lgbnd eval plan``) answers the real question but is noisy: SAPIEN scatters
0.35 mm per execution and one trial's five or six decisions depend on each other. Inside the
trained motions the model's predicted gain tracks SAPIEN's (correlation 0.84-0.93 in closed
loop), so this measures the planner alone: on each closed-loop bed's first state (the flat
bed and the task's target, built as ``lgbnd eval plan`` builds them) it plans the first scoop
with a time budget once per setting and seed, settings taking turns on the same bed, and
reports the predicted gain (0 when the plan is to do nothing), how often a scoop was found,
and the rollouts used. One dynamics serves a bed; it is warmed with a short plan first, as
the closed loop's later plans find it.

    python bench/plan_first_decision.py --task hole --beds 0-9 --seeds 2 --budget 10 \\
        --settings '{}' '{"excess_share": 0.75}' --json OUT.json
    python bench/plan_first_decision.py --report OUT.json [OUT2.json ...]   # merge and print
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def bed_range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def run(task: str, beds: list[int], settings: list[dict], seeds: int, budget: float, batch: int,
        checkpoint: str | None = None) -> list[dict]:
    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd.learn.closed_loop import TrialSettings, bed_surface, task_mask, task_target, trial_bed, workspaces
    from lgbnd.plan import motion_ranges, plan_mppi, planner_dynamics

    model = load_checkpoint(checkpoint or default_checkpoint(), "cpu")
    trial = TrialSettings()
    rows = []
    for bed in beds:
        ex = trial_bed(trial.seed + bed, trial, model.history)
        target = task_target(task, bed_surface(ex), ex.half_side)
        store, mask, space = ex.observe().terrain, task_mask(target), workspaces(ex, target)["empty"]
        dynamics = planner_dynamics(model, 1)

        def plan(seed: int, budget: float, **options):
            return plan_mppi(dynamics, store, target, mask=mask, budget=budget, batch_size=batch, seed=seed,
                             workspace=space, param_ranges=motion_ranges(trial.motions, model.trained_motions), **options)

        plan(10_000, 3.0)  # the cost estimate, as later plans of a closed loop have it
        for seed in range(seeds):
            for options in settings:
                r = plan(seed, budget, **options)
                rows.append({"task": task, "bed": bed, "seed": seed, "settings": json.dumps(options, sort_keys=True),
                             "gain_mm": r.gain * 1e3, "verdict": r.verdict, "rollouts": r.rollouts, "screened": r.screened,
                             "batch_sizes": r.batch_sizes, "seconds": r.elapsed})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def report(rows: list[dict]) -> str:
    lines = ["| task | settings | plans | scoop found | predicted gain, mean / median (mm) | rollouts per plan | "
             "screened per plan |", "|---|---|---|---|---|---|---|"]
    for task in sorted({r["task"] for r in rows}):
        for key in dict.fromkeys(r["settings"] for r in rows if r["task"] == task):
            sel = [r for r in rows if r["task"] == task and r["settings"] == key]
            gain = np.array([r["gain_mm"] for r in sel])
            lines.append(f"| {task} | `{key}` | {len(sel)} | {sum(r['verdict'] == 'improves' for r in sel)} | "
                         f"{gain.mean():.2f} / {np.median(gain):.2f} | {np.mean([r['rollouts'] for r in sel]):.1f} | "
                         f"{np.mean([r.get('screened', 0) for r in sel]):.0f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="hole", choices=("hole", "moat"))
    ap.add_argument("--beds", type=bed_range, default=bed_range("0-9"), help="closed-loop bed indices, e.g. 0-9")
    ap.add_argument("--settings", nargs="+", default=["{}"], help="plan_mppi options per setting, as JSON objects")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--budget", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--checkpoint", default=None, help="default: the default model (models/DEFAULT)")
    ap.add_argument("--report", type=Path, nargs="+", help="print the table of earlier runs' JSON files")
    args = ap.parse_args()
    if args.report:
        rows = [r for path in args.report for r in json.loads(path.read_text())]
    else:
        import torch

        from lgbnd.model.machine import describe_machine

        torch.set_num_threads(1)  # one process per core
        print(describe_machine("cpu"))
        rows = run(args.task, args.beds, [json.loads(s) for s in args.settings], args.seeds, args.budget, args.batch,
                   args.checkpoint)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
    print(report(rows))


if __name__ == "__main__":
    main()
