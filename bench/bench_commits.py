"""The step of an earlier commit against the current one, in one process, call by call.

On shared machines the speed of one configuration drifts by 30% within minutes, so two processes
run one after the other cannot resolve a 10% change. This extracts ``--base``'s ``lgbnd`` package
(``git archive``: no worktree, nothing written into the checkout) into a temporary folder as
``lgbnd_base`` (imports renamed), loads the same
checkpoint with both and alternates their steps on bench_step's mid-drag windows. Prints the CPU
time per sample-step of each (``time.thread_time``, medians), the median and quartiles of the
per-pair ratios, and the largest difference of their displacements. Both share this process's
allocator setting (``lgbnd.model.machine.keep_freed_memory``; ``bench_step.py --allocator`` measures it).

    python bench/bench_commits.py --base 56e49b2 [--batches 1,16] [--pairs 12] [--checkpoint DIR]

``--rollouts SCOOPS``: instead of repeating one step, whole rollouts of planner-style scoops
(``bench_step.py --rollouts``'s, on bench_plan's bed), ``--batches`` at a time, alternated per pair,
each pair on scoops of its own. A repeated step sees the same shapes at every call; in planning
the RoI, and with it every row count, changes at each step and no two scoops are alike, so what a
per-shape cache (oneDNN's primitives) costs shows only here. Rollouts amplify rounding: a last-bit
difference in one step can move some particles by centimetres at the end of a scoop.
"""

from __future__ import annotations

import argparse
import importlib
import io
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from bench_step import mid_drag_windows, packed_windows, terrain  # noqa: E402
from lgbnd.model.checkpoint import load_checkpoint  # noqa: E402
from lgbnd.model.machine import describe_machine  # noqa: E402
from lgbnd.model.models_dir import default_checkpoint  # noqa: E402


class BaseModules:
    """The modules of the earlier commit's package that the comparison calls, wherever its layout put them
    (``lgbnd/model/`` since the core's subpackages, ``lgbnd/`` before)."""

    def __init__(self, package: str, root: Path):
        model = "model." if (root / "model" / "checkpoint.py").is_file() else ""
        self.checkpoint = importlib.import_module(f"{package}.{model}checkpoint")
        self.dynamics = importlib.import_module(f"{package}.{model}dynamics")
        self.rollout = importlib.import_module(f"{package}.{model}rollout")


def import_base(commit: str, into: Path) -> BaseModules:
    """The ``lgbnd`` package of ``commit`` as the package ``lgbnd_base`` in ``into`` (its own imports renamed).
    Read with ``git archive``: the checkout gets no worktree, index change or file."""
    tree = into / "tree"
    tree.mkdir(parents=True)
    got = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit, "lgbnd"], capture_output=True)
    if got.returncode != 0:
        raise SystemExit(f"bench_commits: --base {commit}: {got.stderr.decode(errors='replace').strip()}")
    with tarfile.open(fileobj=io.BytesIO(got.stdout)) as tar:
        tar.extractall(tree, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    package = into / "lgbnd_base"
    shutil.move(str(tree / "lgbnd"), str(package))
    for path in package.rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\blgbnd\.(?=[a-z_])", "lgbnd_base.", text)
        text = re.sub(r"\bfrom lgbnd import\b", "from lgbnd_base import", text)
        path.write_text(text)
    sys.path.insert(0, str(into))
    return BaseModules("lgbnd_base", package)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", required=True, help="the earlier commit")
    ap.add_argument("--checkpoint", default=str(default_checkpoint()))
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--rollouts", type=int, default=0, help="planner-style scoops per pair (0: repeated steps)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        base = import_base(args.base, Path(tmp))
        current = load_checkpoint(args.checkpoint).eval()
        earlier = base.checkpoint.load_checkpoint(args.checkpoint).eval()
        print(f"machine: {describe_machine('cpu')}")
        if args.rollouts:
            rollout_pairs(base, earlier, current, args)
            return
        print(f"\n## The step at {args.base} vs the current one: {args.checkpoint}, mid-drag windows, "
              f"{args.pairs} alternated pairs, CPU time\n")
        print("| batch | RoI / sample | base (ms / sample-step) | current (ms / sample-step) | speed-up (median pair) | "
              "quartiles | max rel. difference |")
        print("|---|---|---|---|---|---|---|")
        store = terrain(0.5, 0.024)
        for b in [int(x) for x in args.batches.split(",")]:
            windows = mid_drag_windows(store, b, current.history, np.random.default_rng(0))
            state = packed_windows(store, windows, current.proposer.reach)
            old_state = base.dynamics.PackedState(state.pos, state.hist, state.sample, state.num_samples)
            win = torch.from_numpy(windows)
            new_out, old_out = current.step(state, win), earlier.step(old_state, win)  # also the warm-up
            d_new, d_old = new_out.state.pos - state.pos, old_out.state.pos - old_state.pos
            diff = float((d_new - d_old).abs().max() / d_old.abs().max())
            times = {"base": [], "current": []}
            for i in range(args.pairs):
                runs = (("base", earlier, old_state), ("current", current, state))
                for name, model, s in runs if i % 2 else runs[::-1]:
                    t0 = time.thread_time()
                    model.step(s, win)
                    times[name].append(time.thread_time() - t0)
            ratio = np.array(times["base"]) / np.array(times["current"])
            ms = {k: 1e3 * float(np.median(v)) / b for k, v in times.items()}
            print(f"| {b} | {new_out.active.shape[0] / b:.0f} | {ms['base']:.2f} | {ms['current']:.2f} | "
                  f"{np.median(ratio):.2f}x | [{np.percentile(ratio, 25):.2f}, {np.percentile(ratio, 75):.2f}] | "
                  f"{diff:.1e} |", flush=True)


def rollout_pairs(base, earlier, current, args) -> None:
    """Seconds per rollout of ``args.rollouts`` planner-style scoops at each of ``args.batches``, alternated."""
    from bench_plan import task
    from bench_precision import scoop_paths
    from lgbnd.model.rollout import rollout

    store, target, mask = task(0.4, current.fill_density, 0)
    draws = [scoop_paths(store, target, mask, current.scoop, args.rollouts, seed)[0] for seed in range(args.pairs + 1)]
    steps = np.array([len(p) - 1 for paths in draws[1:] for p in paths])
    print(f"\n## Rollouts at {args.base} vs the current code: {args.checkpoint}, {args.rollouts} planner-style scoops "
          f"per pair ({np.median(steps):.0f} steps median, {steps.min()}-{steps.max()}), {args.pairs} alternated pairs "
          f"and a warm-up pair, CPU time\n")
    print("| batch | base (s / rollout) | current (s / rollout) | speed-up (median pair) | quartiles | "
          "max difference of the final positions (m) |")
    print("|---|---|---|---|---|---|")
    runs = (("base", earlier, base.rollout.rollout), ("current", current, rollout))  # both read the same store
    for b in [int(x) for x in args.batches.split(",")]:
        times, finals = {"base": [], "current": []}, {}
        for i, paths in enumerate(draws):  # pair 0 warms up
            for name, model, run in runs if i % 2 else runs[::-1]:
                t0 = time.thread_time()
                finals[name] = [p for lo in range(0, len(paths), b) for p in run(model, store, paths[lo : lo + b]).positions]
                if i:
                    times[name].append((time.thread_time() - t0) / len(paths))
        diff = max(float(np.abs(a - c).max()) for a, c in zip(finals["base"], finals["current"]))
        ratio = np.array(times["base"]) / np.array(times["current"])
        s = {k: float(np.median(v)) for k, v in times.items()}
        print(f"| {b} | {s['base']:.3f} | {s['current']:.3f} | {np.median(ratio):.2f}x | "
              f"[{np.percentile(ratio, 25):.2f}, {np.percentile(ratio, 75):.2f}] | {diff:.1e} |", flush=True)


if __name__ == "__main__":
    main()
