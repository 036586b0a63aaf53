"""How well does a planner's predicted gain tell which plan to run? Counterfactual plans in SAPIEN.

Closed loop (``lgbnd eval plan``) executes one plan per decision, so it cannot say whether
another rule would have chosen better. Here, at every decision of a hole / moat task, the
SAPIEN bed is saved (PhysX ``pack``), several candidate plans are executed from that same
state (``unpack`` between them), and each candidate's observed gain is set next to what the
model predicted for it:

* candidates: the best plan of ``--mppi-runs`` MPPI plans (different seeds, ``--budget`` s
  each, the closed loop's proposals, every valid motion: ``plan_mppi``'s own default, as every
  closed loop before ``--motions trained``) and the heuristic's ``--heuristic`` best DP candidates;
* for each, the model's predicted gain of the plan itself and of ``--perturbations`` copies
  with its normalised parameters jittered by ``N(0, --sigma)`` (a plan whose gain vanishes
  a centimetre away is a plan the model cannot be trusted on);
* the task then goes on with the first MPPI plan, as the closed loop would.

    python bench/plan_fidelity.py --tasks hole,moat --trials 4 --workers 2 --out bench/results/plan_fidelity.json

Prints, per selection rule, the observed gain of the plan it would have picked at each
decision and how often it left the terrain more than 0.5 mm worse.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.plan.heuristic import heuristic_candidates
from lgbnd.model.machine import describe_machine
from lgbnd.model.models_dir import default_checkpoint
from lgbnd.plan.mppi import ModelDynamics, ParamSpace, plan_mppi
from lgbnd.learn.closed_loop import WORSE_MM, TrialSettings, bed_surface, task_mask, task_target, trial_bed, workspaces
from lgbnd.plan.scene import STATE_FAMILY, Scorer, carried_particles, tool_path
from lgbnd.sim.episode import generator_motions
from lgbnd_types import FAMILIES


def _paths(space: ParamSpace, scoop, store, scorer: Scorer, carried, params_list) -> list:
    """Each trajectory's tool path (as plan_mppi builds it), None where it leaves the workspace."""
    out = []
    for p in params_list:
        poses = tool_path(store, p, scorer.empty_height, carried)
        out.append(poses if space.workspace.admits(poses, scoop) else None)
    return out


def decision(model, dyn, ex, target, mask, spaces, scorer, args, rng, seed) -> dict:
    """One decision: every candidate executed from the saved state, then the task goes on with MPPI's plan."""
    obs = ex.observe()
    store, state = obs.terrain, "holding" if obs.holding else "empty"
    family = STATE_FAMILY[state]
    carried = carried_particles(store, state, obs.tool_pose, model.scoop)
    _, now = scorer.now(store, carried)
    ws = spaces[state]
    space = ParamSpace(family, ws)
    plans = [plan_mppi(dyn, store, target, mask=mask, state=state, tool_pose=obs.tool_pose, workspace=ws,
                       heuristic_proposals=8, seed=seed + r, budget=args.budget, batch_size=16)
             for r in range(args.mppi_runs)]
    cands, sources = [], []
    for r, p in enumerate(plans):
        if p.params is not None and all(p.params.values != c.values for c in cands):
            cands.append(p.params)
            sources.append(f"mppi{r}")
    for i, p in enumerate(heuristic_candidates(store, target, mask=mask, state=state, scoop=model.scoop, workspace=ws,
                                               tool_pose=obs.tool_pose, limit=args.heuristic,
                                               empty_height=scorer.empty_height)):
        cands.append(p)
        sources.append(f"heuristic{i}")
    rows = []
    snapshot = ex.snapshot()
    for c, src in zip(cands, sources):
        u = space.to_u(c)
        jitter = [space.to_params(space.clamp(u + args.sigma * rng.standard_normal(space.dim)))
                  for _ in range(args.perturbations)]
        paths = _paths(space, model.scoop, store, scorer, carried, [c] + jitter)
        if paths[0] is None:
            continue
        keep = [i for i, p in enumerate(paths) if p is not None]
        pred = dyn.predict(store, [paths[i] for i in keep], scorer.grid, carried=carried)
        gains = (now - scorer.l1(pred.heightmaps)) * 1000
        observed, held = [], []
        for _ in range(args.repeats):  # the simulator is chaotic: the same plan from the same state scatters
            ex.restore(snapshot)
            after = ex.execute(paths[0], family)
            st_after = "holding" if after.holding else "empty"
            carried_after = carried_particles(after.terrain, st_after, after.tool_pose, model.scoop)
            observed.append((now - scorer.now(after.terrain, carried_after)[1]) * 1000)
            held.append(bool(after.holding))
        rows.append({"source": src, "params": list(c.values), "predicted_gain_mm": float(gains[0]),
                     "predicted_holding": bool(pred.holding[0]), "jitter_gains_mm": [float(g) for g in gains[1:]],
                     "observed_gains_mm": observed, "observed_gain_mm": float(np.mean(observed)),
                     "observed_holding": held})
    # go on with the first MPPI plan (as the closed loop does)
    ex.restore(snapshot)
    if plans[0].improves:
        ex.execute(plans[0].poses, family)
    return {"family": family, "now_mm": now * 1000, "nominal_improves": bool(plans[0].improves), "candidates": rows}


def trial(job) -> dict:
    task, index, args = job
    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint)
    settings = TrialSettings(cubes=args.cubes)
    ex = trial_bed(settings.seed + index, settings, model.history)
    target = task_target(task, bed_surface(ex), ex.half_side)
    mask = task_mask(target)
    spaces = workspaces(ex, target)
    scorer = Scorer.of(target, mask, ex.observe().terrain)
    dyn = ModelDynamics(model)
    rng = np.random.default_rng([index, 7])
    decisions = []
    t0 = time.time()
    for k in range(args.trajectories):
        decisions.append(decision(model, dyn, ex, target, mask, spaces, scorer, args, rng, seed=1000 * index + 10 * k))
    return {"task": task, "trial": index, "decisions": decisions, "seconds": time.time() - t0}


def rules() -> dict:
    """Selection rules: each maps a candidate row to a score (higher is better) and a go/no-go."""
    def jit(r, f):
        g = np.array(r["jitter_gains_mm"] or [r["predicted_gain_mm"]])
        return float(f(g))
    return {
        "nominal gain > 0": (lambda r: r["predicted_gain_mm"], lambda r: r["predicted_gain_mm"] > 0),
        "mean of jittered > 0": (lambda r: jit(r, np.mean), lambda r: jit(r, np.mean) > 0),
        "min(nominal, mean jittered) > 0": (lambda r: min(r["predicted_gain_mm"], jit(r, np.mean)),
                                             lambda r: min(r["predicted_gain_mm"], jit(r, np.mean)) > 0),
        "25th pct of jittered > 0": (lambda r: jit(r, lambda g: np.percentile(g, 25)),
                                      lambda r: jit(r, lambda g: np.percentile(g, 25)) > 0),
        "min of jittered > 0": (lambda r: jit(r, np.min), lambda r: jit(r, np.min) > 0),
    }


def in_trained_motions(family: str, values) -> bool:
    """Whether a trajectory's parameters lie in the box the generator's episodes span."""
    box = generator_motions(1)[family]  # the box v1-v3 were trained on
    names = [s.name for s in FAMILIES[family]]
    return all(box[n][0] - 1e-9 <= v <= box[n][1] + 1e-9 for n, v in zip(names, values) if n in box)


def report(trials: list[dict]) -> None:
    rows = [(d, r) for t in trials for d in t["decisions"] for r in d["candidates"]]
    pred = np.array([r["predicted_gain_mm"] for _, r in rows])
    obs = np.array([r["observed_gain_mm"] for _, r in rows])
    jm = np.array([np.mean(r["jitter_gains_mm"]) if r["jitter_gains_mm"] else r["predicted_gain_mm"] for _, r in rows])
    print(f"\n{len(rows)} candidates executed at {sum(len(t['decisions']) for t in trials)} decisions")
    if len(rows) > 2:
        print(f"correlation with the observed gain: nominal predicted {np.corrcoef(pred, obs)[0, 1]:.2f}, "
              f"mean of jittered {np.corrcoef(jm, obs)[0, 1]:.2f}")
    repeats = [r["observed_gains_mm"] for _, r in rows if len(r["observed_gains_mm"]) >= 2]
    if repeats:
        diff = np.array([g[0] - g[1] for g in repeats])
        every = np.concatenate([np.array(g) for g in repeats])
        print(f"the same plan executed twice from the same saved state: gains differ by {np.abs(diff).mean():.2f} mm "
              f"on average (largest {np.abs(diff).max():.2f}), {diff.std() / np.sqrt(2):.2f} mm std per execution; "
              f"{int((every < -WORSE_MM).sum())} of {every.size} executions left the terrain more than {WORSE_MM} mm worse")
    print("\n| candidates | n | predicted gain, mean (mm) | observed gain, mean (mm) | correlation | "
          "predicted > 0 | observed > 0 |")
    print("|---|---|---|---|---|---|---|")
    for name, keep in (("MPPI's best plans", lambda r: r["source"].startswith("mppi")),
                       ("the heuristic's best candidate", lambda r: r["source"].startswith("heuristic"))):
        sel = [r for _, r in rows if keep(r)]
        if len(sel) < 3:
            continue
        p = np.array([r["predicted_gain_mm"] for r in sel])
        o = np.array([r["observed_gain_mm"] for r in sel])
        print(f"| {name} | {len(sel)} | {p.mean():+.2f} | {o.mean():+.2f} | {np.corrcoef(p, o)[0, 1]:.2f} | "
              f"{int((p > 0).sum())} | {int((o > 0).sum())} |")
    print("\n| candidates | inside the trained motions | n | mean abs(observed - predicted gain) (mm) | "
          "mean observed - predicted (mm) |")
    print("|---|---|---|---|---|")
    for name, prefix in (("MPPI's best plans", "mppi"), ("the heuristic's best candidate", "heuristic")):
        for inside in (True, False):
            sel = [r for d, r in rows if r["source"].startswith(prefix) and in_trained_motions(d["family"], r["params"]) == inside]
            if sel:
                err = np.array([r["observed_gain_mm"] - r["predicted_gain_mm"] for r in sel])
                print(f"| {name} | {'yes' if inside else 'no'} | {len(sel)} | {np.abs(err).mean():.2f} | {err.mean():+.2f} |")
    print("\n| rule | decisions acted on | observed gain of the pick, mean (mm) | picks > 0.5 mm worse | "
          "sum of observed gains (mm) |")
    print("|---|---|---|---|---|")
    for name, (score, go) in rules().items():
        gains, acted = [], 0
        for t in trials:
            for d in t["decisions"]:
                ok = [r for r in d["candidates"] if go(r)]
                if not ok:
                    gains.append(0.0)  # do nothing
                    continue
                acted += 1
                gains.append(max(ok, key=score)["observed_gain_mm"])
        g = np.array(gains)
        print(f"| {name} | {acted} / {len(g)} | {g.mean():+.2f} | {int((g < -WORSE_MM).sum())} | {g.sum():+.1f} |")
    best = [max([r["observed_gain_mm"] for r in d["candidates"]] + [0.0]) for t in trials for d in t["decisions"]]
    print(f"| oracle (best observed, or nothing) | | {np.mean(best):+.2f} | 0 | {np.sum(best):+.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--tasks", default="hole,moat")
    ap.add_argument("--trials", type=int, default=4, help="per task")
    ap.add_argument("--trajectories", type=int, default=5)
    ap.add_argument("--budget", type=float, default=10.0, help="s per MPPI plan")
    ap.add_argument("--mppi-runs", type=int, default=2)
    ap.add_argument("--heuristic", type=int, default=2, help="heuristic candidates per decision")
    ap.add_argument("--perturbations", type=int, default=6)
    ap.add_argument("--sigma", type=float, default=0.03, help="std of the jitter in normalised parameter units")
    ap.add_argument("--repeats", type=int, default=2, help="executions of each candidate from the saved state")
    ap.add_argument("--cubes", type=int, default=3200)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--report", type=Path, help="only print the tables of an earlier --out file")
    args = ap.parse_args()
    if args.report:
        report(json.loads(args.report.read_text())["trials"])
        return
    print(f"machine: {describe_machine('cpu')}")
    jobs = [(task, i, args) for i in range(args.trials) for task in args.tasks.split(",")]
    if args.workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
            trials = []
            for t in pool.map(trial, jobs):
                trials.append(t)
                print(f"trial {t['task']} {t['trial']} done in {t['seconds']:.0f} s", flush=True)
                if args.out:
                    args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "trials": trials}))
    else:
        trials = []
        for j in jobs:
            trials.append(trial(j))
            print(f"trial {j[0]} {j[1]} done", flush=True)
            if args.out:
                args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "trials": trials}))
    report(trials)


if __name__ == "__main__":
    main()
