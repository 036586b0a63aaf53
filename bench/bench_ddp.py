"""Training throughput on several ranks: ``lgbnd train dynamics`` in one process against ``torchrun`` ranks
(gloo on a CPU), at the same global batch, on the same data, seed and recipe.

Each run is the real command, ``lgbnd train dynamics``, in a subprocess of this script (one thread per
process; the ranks under ``torch.distributed.run``), timed from its 11th step to its end, so start-up
(imports, the process group, normaliser measurement) is left out. Reported: windows per second of wall
time, and CPU seconds per window summed over the processes. Both loss curves are printed side by side
at the logged steps (every 10th step's loss on the whole global batch); with the same batches they
differ only by the input noise, which each rank draws for its own windows.

A third run, one process at the batch one rank takes (batch / ranks), gives the bound the ranks would
reach without communication or duplicated work: ranks x its windows/s. On a loaded machine the ratio of
ranks to one process says more about what else runs than about the code: the bound, and the CPU time
per window of the ranks against one process's, say how much of a step splits over the ranks whatever
share of the cores they got. Measure on free cores (``--ranks`` at most the cores) for the ratio
itself; the machine line has the load average.

The recipe is the one docs/data-and-training.md states (its ``lgbnd train dynamics`` line), on the
shipped checkpoint's proposer (``--base``, default ``models/DEFAULT``); ``--recipe v0`` uses the
defaults from scratch instead.

    python bench/bench_ddp.py --data ~/.cache/lgbnd/data/train [--steps 50] [--batch 8] [--ranks 2] [--repeats 1]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCATION_OPTIONS = ("--base", "--out", "--steps", "--data", "--batch", "--device", "--checkpoint-every")
TIMED_FROM = 10  # steps left out of the timing: start-up and the first steps' allocations
RESULT = "bench_ddp result: "


def documented_recipe() -> list[str]:
    """The recipe options of docs/data-and-training.md's `lgbnd train dynamics` line (not where it reads and
    writes, its length or its batch: those are the bench's)."""
    text = (ROOT / "docs" / "data-and-training.md").read_text()
    block = text.split("## Training: `lgbnd train`", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    for line in block.replace("\\\n", " ").splitlines():
        argv = shlex.split(line, comments=True)
        if argv[:3] == ["lgbnd", "train", "dynamics"]:
            out, skip = [], False
            for a in argv[3:]:
                if skip:
                    skip = False
                elif a in LOCATION_OPTIONS:
                    skip = True
                else:
                    out.append(a)
            return out
    raise SystemExit("bench_ddp: no `lgbnd train dynamics` line in docs/data-and-training.md's Training block")


def timed_worker(argv: list[str]) -> None:
    """One process of a run: `lgbnd train ...` with its loop timed from step TIMED_FROM + 1 to its end (wall
    and this process's CPU time); rank 0 prints the run's times as one JSON line."""
    from lgbnd.cli import main as lgbnd
    from lgbnd.learn import distributed, training

    distributed.start("cpu")  # joined here, so `lgbnd train` leaves the group in place for the gathering below
    marks: list[tuple[float, float]] = []
    real_loop = training.run_loop

    def loop(cfg, start, params, loss_fn, *rest):
        calls = [0]

        def counted():
            calls[0] += 1
            if calls[0] == TIMED_FROM + 1:
                marks.append((time.perf_counter(), time.process_time()))
            return loss_fn()

        final = real_loop(cfg, start, params, counted, *rest)
        marks.append((time.perf_counter(), time.process_time()))
        return final

    training.run_loop = loop
    if lgbnd(argv) != 0:
        raise SystemExit(2)
    (w0, c0), (w1, c1) = marks
    times = [(w1 - w0, c1 - c0)]
    if distributed.world()[1] > 1:
        import torch.distributed as dist

        times = [None] * distributed.world()[1]
        dist.all_gather_object(times, (w1 - w0, c1 - c0))
    if distributed.is_main():
        print(RESULT + json.dumps({"wall_s": max(w for w, _ in times), "cpu_s": sum(c for _, c in times)}), flush=True)
    # a rank that tore the group down while the other was still inside the gather aborted it (SIGABRT,
    # "terminate called without an active exception") in about 1 of 10 runs
    distributed.barrier()
    distributed.stop()


def logged_losses(log: Path) -> dict[int, float]:
    with log.open() as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f)}


def train(ranks: int, out: Path, args, recipe: list[str], batch: int) -> dict:
    """One run: windows/s, CPU ms per window (all its processes), wall time with start-up, logged losses."""
    command = ["train", "dynamics", "--data", args.data, "--out", str(out), "--steps", str(args.steps),
               "--batch", str(batch), "--checkpoint-every", str(args.steps), *recipe]
    script = [str(Path(__file__).resolve()), "--worker"]
    launcher = [sys.executable, *script] if ranks == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks), *script]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    began = time.time()
    done = subprocess.run(launcher + command, env=env, capture_output=True, text=True)
    line = next((x for x in done.stdout.splitlines() if x.startswith(RESULT)), None)
    if done.returncode != 0 or line is None:
        raise SystemExit(f"bench_ddp: {' '.join(launcher + command)} failed:\n{done.stderr[-3000:]}")
    timing = json.loads(line[len(RESULT):])
    windows = (args.steps - TIMED_FROM) * batch
    return {"windows_per_s": windows / timing["wall_s"], "cpu_ms_per_window": 1e3 * timing["cpu_s"] / windows,
            "wall_s": time.time() - began, "losses": logged_losses(out / "train_log.csv")}


def main() -> None:
    if sys.argv[1:2] == ["--worker"]:
        return timed_worker(sys.argv[2:])
    from lgbnd.model.machine import describe_machine
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd.sim.dataset import default_data_dir

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(default_data_dir() / "train"))
    p.add_argument("--steps", type=int, default=50, help=f"steps per run (timed: from step {TIMED_FROM + 1} on)")
    p.add_argument("--batch", type=int, default=8, help="global batch, the same for one process and the ranks")
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1, help="rounds of the three runs, alternated")
    p.add_argument("--recipe", choices=("documented", "v0"), default="documented")
    p.add_argument("--base", help="checkpoint whose proposer the documented recipe trains on (default: models/DEFAULT)")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args()
    if args.steps < TIMED_FROM + 10 or args.ranks < 2 or args.batch % args.ranks:
        raise SystemExit(f"bench_ddp: --steps must be >= {TIMED_FROM + 10}, --ranks >= 2 and --batch divide by --ranks")
    recipe = []
    if args.recipe == "documented":
        base = args.base or default_checkpoint()
        if base is None:
            raise SystemExit("bench_ddp: the documented recipe needs --base (no shipped checkpoint in models/)")
        recipe = ["--base", str(base), *documented_recipe()]

    load_before = os.getloadavg()
    print(f"machine: {describe_machine()}")
    print(f"{os.cpu_count()} logical CPUs, {len(os.sched_getaffinity(0))} usable; "
          f"load average before {load_before[0]:.2f} (1 min), {load_before[1]:.2f} (5 min)")
    print(f"data {args.data}; global batch {args.batch}, {args.steps} steps, recipe: {' '.join(recipe) or 'v0 defaults'}")
    runs: dict[str, list[dict]] = {"one": [], "ranks": [], "share": []}
    share_batch = args.batch // args.ranks  # one process at the batch one rank takes
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for name, ranks, batch in (("one", 1, args.batch), ("ranks", args.ranks, args.batch), ("share", 1, share_batch)):
                run = train(ranks, Path(tmp) / f"{name}{repeat}", args, recipe, batch)
                runs[name].append(run)
                print(f"  {ranks} process{'es' if ranks > 1 else ''}, batch {batch}: {run['windows_per_s']:.2f} windows/s, "
                      f"{run['cpu_ms_per_window']:.1f} CPU ms per window ({run['wall_s']:.0f} s with start-up)")
    load_after = os.getloadavg()

    def mean(name, key):
        return sum(r[key] for r in runs[name]) / len(runs[name])

    one, many = mean("one", "windows_per_s"), mean("ranks", "windows_per_s")
    bound = args.ranks * mean("share", "windows_per_s") / one
    cpu_ratio = mean("ranks", "cpu_ms_per_window") / mean("one", "cpu_ms_per_window")
    print(f"\none process {one:.2f} windows/s, {args.ranks} ranks {many:.2f} windows/s: {many / one:.2f}x "
          f"(load average after {load_after[0]:.2f})")
    print(f"without communication at most {bound:.2f}x ({args.ranks} x one process at batch {share_batch}); the ranks "
          f"spend {cpu_ratio:.2f}x one process's CPU time per window")
    print("\nstep  loss (1 process)  loss (ranks)  relative difference")
    diffs = []
    for step, a in runs["one"][0]["losses"].items():
        b = runs["ranks"][0]["losses"].get(step, float("nan"))
        diffs.append(abs(b - a) / abs(a))
        print(f"{step:4d}  {a:16.5g}  {b:12.5g}  {diffs[-1]:.2e}")
    print(f"largest relative loss difference over the logged steps: {max(diffs):.2e}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "machine": describe_machine(), "load_before": load_before, "load_after": load_after,
            "data": args.data, "batch": args.batch, "steps": args.steps, "ranks": args.ranks, "recipe": recipe,
            "ratio": many / one, "bound": bound, "cpu_per_window_ratio": cpu_ratio, "runs": runs,
        }, indent=1))


if __name__ == "__main__":
    main()
