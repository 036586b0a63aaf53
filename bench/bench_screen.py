"""Does a cheap screen rank scoops like the default model? (issue 32: hundreds of candidates per plan.)

On seeded dig tasks (a bumpy bed from ``lgbnd terrain bumpy``, a hole or moat cut into it, as the
demo and the README's example build them) it draws ``--paths`` random scoops over the model's
motion box (``--motions``), predicts each with the default model (the judge) and with the
swept-volume screen (``lgbnd.plan.screen``), and reports per task: Spearman's rank correlation of the
two L1 scores, how many of the model's best ``--top`` the screen's best ``--keep`` contain, the gain
(model-judged) of the best path among the screen's ``--keep`` against the best of all, and the
time per path of each.

    python bench/bench_screen.py --tasks hole,moat --seeds 0-2 --paths 48 --top 4 --keep 12 --json OUT.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def run(tasks, seeds, n_paths, top, keep, motions, checkpoint):
    import torch

    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd.plan import ModelDynamics, ParamSpace, Scorer, Workspace, as_store, motion_ranges, tool_path
    from lgbnd.plan.screen import SweptVolumeScreen
    from lgbnd.sim.beds import bumpy_bed, dig_target

    torch.set_num_threads(1)
    model = load_checkpoint(checkpoint or default_checkpoint(), "cpu")
    dyn = ModelDynamics(model)
    ranges = (motion_ranges(motions, model.trained_motions) or {}).get("pds")
    rows = []
    for task in tasks:
        for seed in seeds:
            bed = bumpy_bed(seed)
            target = dig_target(bed, task)
            store = as_store(bed, 0.05, model.fill_density, history=model.history)
            scorer = Scorer.of(target, None, store, reference=bed)
            now, current = scorer.now(store)
            space = ParamSpace("pds", Workspace.of(target), ranges)
            rng = np.random.default_rng(seed)
            paths = []
            while len(paths) < n_paths:
                p = tool_path(store, space.to_params(rng.uniform(0, 1, space.dim)), scorer.empty_height)
                if space.workspace.admits(p, model.scoop):
                    paths.append(p)
            t0 = time.perf_counter()
            screen = SweptVolumeScreen.of(scorer, now, model.scoop)
            screened = screen.scores(paths)
            t_screen = (time.perf_counter() - t0) / len(paths)
            t0 = time.perf_counter()
            judged = np.asarray(scorer.l1(scorer.rendered(dyn.predict(store, paths, scorer.grid).heightmaps)), np.float64)
            t_model = (time.perf_counter() - t0) / len(paths)
            best_model = set(np.argsort(judged)[:top].tolist())
            kept = np.argsort(screened)[:keep]
            rows.append({"task": task, "seed": seed, "paths": len(paths), "spearman": spearman(screened, judged),
                         "top_in_kept": len(best_model & set(kept.tolist())),
                         "best_gain_mm": (current - judged.min()) * 1e3,
                         "best_kept_gain_mm": (current - judged[kept].min()) * 1e3,
                         "random_kept_gain_mm": (current - judged[:keep].min()) * 1e3,
                         "screen_ms": t_screen * 1e3, "model_ms": t_model * 1e3})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def report(rows, top, keep) -> str:
    r = {k: np.array([row[k] for row in rows]) for k in rows[0]}
    return "\n".join([
        f"| tasks x seeds | paths each | Spearman, mean [min, max] | model's best {top} in the screen's best {keep} | "
        f"best gain: of all / of the screen's {keep} / of {keep} at random (mm) | ms per path: screen / model |",
        "|---|---|---|---|---|---|",
        f"| {len(rows)} | {int(r['paths'][0])} | {r['spearman'].mean():.2f} [{r['spearman'].min():.2f}, {r['spearman'].max():.2f}] | "
        f"{r['top_in_kept'].mean():.1f} of {top} | {r['best_gain_mm'].mean():.2f} / {r['best_kept_gain_mm'].mean():.2f} / "
        f"{r['random_kept_gain_mm'].mean():.2f} | {r['screen_ms'].mean():.1f} / {r['model_ms'].mean():.0f} |",
        f"\nmachine: {platform.processor() or platform.machine()}, one torch thread"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="hole,moat")
    ap.add_argument("--seeds", default="0-2", help="bed seeds, e.g. 0-2")
    ap.add_argument("--paths", type=int, default=48)
    ap.add_argument("--top", type=int, default=4)
    ap.add_argument("--keep", type=int, default=12)
    ap.add_argument("--motions", default="trained", choices=("trained", "all"))
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    rows = run(a.tasks.split(","), list(range(int(lo), int(hi or lo) + 1)), a.paths, a.top, a.keep, a.motions, a.checkpoint)
    print(report(rows, a.top, a.keep))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "args": vars(a)}, f, indent=1)


if __name__ == "__main__":
    main()
