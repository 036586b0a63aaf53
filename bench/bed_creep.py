"""Does a settled SAPIEN bed stay where it is? Creep of the closed loop's flat beds.

A bed is "settled" when every cube sleeps (``Bed.settle``). PhysX puts a body to sleep when
its mass-normalised kinetic energy stays under ``sleep_threshold`` (the generator's 0.005
m^2/s^2 lets a cube doze off at up to ~10 cm/s), so a sleeping bed can still be settling. Any
contact wakes it; this measures what it does then:

1. ``wake``: every cube woken with no tool anywhere near, held until the bed sleeps again (or
   ``--wake-seconds``), ``--wakes`` times: how far the top layer (the highest 30% of the
   cubes) sinks each time;
2. ``scoop``: the heuristic's best scoop for the hole task executed as the closed loop does
   (``lgbnd.sim.executor.SimExecutor``): the height change and the change of the task's L1
   on the scored cells, in bands of x-y distance from where the scoop passed (its corners). A
   localized model moves nothing far from the tool; whatever the far cells do is outside its reach.

    python bench/bed_creep.py --beds 2 [--sleep-threshold 0.005] [--wakes 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lgbnd.plan.heuristic import heuristic_candidates
from lgbnd.model.machine import describe_machine
from lgbnd.learn.closed_loop import SPOIL_Y, TrialSettings, bed_surface, task_mask, task_target, workspaces
from lgbnd.plan.scene import Scorer, carried_particles, tool_path
from lgbnd.sim.executor import SimExecutor, flat_bed_config
from lgbnd.model.tool import ScoopGeometry, tool_particles

BANDS = ((0.0, 0.03), (0.03, 0.10), (0.10, 1.0))  # m (x-y) from the nearest point the scoop passes over


def wake_cycles(ex: SimExecutor, wakes: int, max_frames: int) -> list[tuple[int, float, float]]:
    """(frames until asleep, top-layer mean dz (m), 99th percentile displacement (m)) per wake."""
    bed = ex.bed
    top = None
    rows = []
    for _ in range(wakes):
        before = bed.positions().astype(np.float64)
        if top is None:
            top = before[:, 2] > np.percentile(before[:, 2], 70)
        for c in bed.cubes:
            c.wake_up()
        frames = 0
        while frames < max_frames:
            bed.hold(5)
            frames += 5
            if all(c.is_sleeping for c in bed.cubes):
                break
        after = bed.positions().astype(np.float64)
        rows.append((frames, float((after - before)[top, 2].mean()),
                     float(np.percentile(np.linalg.norm(after - before, axis=1), 99))))
    return rows


def scoop_bands(ex: SimExecutor, scoop: ScoopGeometry) -> list[tuple[int, float, float]]:
    """(cells, mean height change (m), change of the task L1 they make (m)) per band of :data:`BANDS`."""
    target = task_target("hole", bed_surface(ex), ex.half_side)
    store = ex.observe().terrain
    scorer = Scorer.of(target, task_mask(target), store)
    params = heuristic_candidates(store, target, mask=task_mask(target), scoop=scoop,
                                  workspace=workspaces(ex, target)["empty"], limit=1)[0]
    poses = tool_path(store, params, scorer.empty_height)
    before = scorer.now(store)[0]
    obs = ex.execute(poses, "pds")
    state = "holding" if obs.holding else "empty"
    after = scorer.now(obs.terrain, carried_particles(obs.terrain, state, obs.tool_pose, scoop))[0]
    x, y = target.cell_centers()
    gx, gy = np.meshgrid(x, y)
    swept = tool_particles(scoop.corner_points(), poses).reshape(-1, 3)
    dist = np.hypot(gx[..., None] - swept[:, 0], gy[..., None] - swept[:, 1]).min(axis=2)
    err0, err1 = np.abs(before - target.data), np.abs(after - target.data)
    n = scorer.cells.sum()
    rows = []
    for lo, hi in BANDS:
        c = scorer.cells & (dist >= lo) & (dist < hi) & np.isfinite(err0) & np.isfinite(err1)
        rows.append((int(c.sum()), float((after - before)[c].mean()) if c.any() else float("nan"),
                     float((err1[c] - err0[c]).sum() / n)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--beds", type=int, default=2)
    ap.add_argument("--wakes", type=int, default=4)
    ap.add_argument("--wake-seconds", type=float, default=10.0, help="longest hold per wake (s of simulated time)")
    ap.add_argument("--sleep-threshold", type=float, help="PhysX sleep threshold (default: the generator's)")
    args = ap.parse_args()
    print(f"machine: {describe_machine('cpu')}")
    overrides = {} if args.sleep_threshold is None else {"sleep_threshold": args.sleep_threshold}
    settings = TrialSettings()
    scoop = ScoopGeometry()
    print(f"\nflat beds of {settings.cubes} cubes (the closed loop's, seeds {settings.seed}+), "
          f"sleep threshold {overrides.get('sleep_threshold', flat_bed_config().sleep_threshold)} m^2/s^2; "
          f"scored cells y < {SPOIL_Y} m\n")
    print("| bed | wake | frames until asleep | top layer dz (mm) | p99 displacement (mm) |")
    print("|---|---|---|---|---|")
    bands = []
    for b in range(args.beds):
        t0 = time.time()
        ex = SimExecutor(settings.seed + b, flat_bed_config(n_cubes=settings.cubes, **overrides))
        for k, (frames, dz, p99) in enumerate(wake_cycles(ex, args.wakes, int(round(args.wake_seconds / 0.1)))):
            print(f"| {b} | {k + 1} | {frames} | {dz * 1e3:+.2f} | {p99 * 1e3:.2f} |", flush=True)
        fresh = SimExecutor(settings.seed + b, flat_bed_config(n_cubes=settings.cubes, **overrides))
        bands.append(scoop_bands(fresh, scoop))
        print(f"<!-- bed {b}: {time.time() - t0:.0f} s -->", flush=True)
    print("\nThe heuristic's best hole scoop, executed once per bed (from the bed as built):\n")
    print("| bed | " + " | ".join(f"{lo * 100:.0f}-{hi * 100:.0f} cm from the scoop: cells, mean dh (mm), L1 change (mm)"
                                   if hi < 1 else f">= {lo * 100:.0f} cm: cells, mean dh (mm), L1 change (mm)"
                                   for lo, hi in BANDS) + " | total L1 change (mm) |")
    print("|---|" + "---|" * (len(BANDS) + 1))
    for b, rows in enumerate(bands):
        cells = " | ".join(f"{n}, {dh * 1e3:+.2f}, {dl * 1e3:+.2f}" for n, dh, dl in rows)
        print(f"| {b} | {cells} | {sum(r[2] for r in rows) * 1e3:+.2f} |")


if __name__ == "__main__":
    main()
