"""Closed-loop planning evaluation in SAPIEN (``lgbnd eval plan``; paper Sec. V-D, Table III).

Tasks on a flat bed: dig a round hole, and dig a rectangular moat. Each trial rebuilds
the bed from its seed (so every planner starts from the identical terrain), then plans,
executes the chosen trajectory in the simulator, observes the cube centres and replans.
The score after each trajectory is the mean |observed - target| height over the target
grid (mm). Also: for a fixed budget, rollouts evaluated and the L1 reached after one
executed trajectory as the MPPI batch size varies.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lgbnd.dynamics import LGBND
from lgbnd.heuristic import plan_heuristic
from lgbnd.planner import ModelDynamics, Workspace, plan_mppi, run_task
from lgbnd.sim.executor import SimExecutor, flat_bed_config
from lgbnd_types import Heightmap

TASKS = ("hole", "moat")
RES = 0.02  # m, target grid (coarser than the 1.25 cm cubes, so observed cells are rarely empty)
DIG = 0.03  # m, depth of the hole / moat below the initial surface


def task_target(task: str, surface_z: float, half: float, margin: float = 0.05) -> Heightmap:
    """Target heightmap on the bed interior: the flat surface with a hole or a moat cut in."""
    n = int(round(2 * (half - margin) / RES))
    origin = (-half + margin, -half + margin)
    c = origin[0] + (np.arange(n) + 0.5) * RES
    x, y = np.meshgrid(c, c)
    if task == "hole":
        cut = np.hypot(x, y) <= 0.06
    elif task == "moat":
        outer = (np.abs(x) <= 0.10) & (np.abs(y) <= 0.07)
        inner = (np.abs(x) <= 0.05) & (np.abs(y) <= 0.02)
        cut = outer & ~inner
    else:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    data = np.where(cut, surface_z - DIG, surface_z).astype(np.float32)
    return Heightmap(data, RES, origin)


@dataclass
class TrialSettings:
    trials: int = 10
    trajectories: int = 6
    budget: float = 2.0
    batch: int = 16
    seed: int = 2_000_000  # bed seeds, disjoint from training and held-out seeds
    cubes: int = 3200


def _bed(seed: int, settings: TrialSettings, history: int) -> SimExecutor:
    return SimExecutor(seed, flat_bed_config(n_cubes=settings.cubes), history=history)


def _surface(executor: SimExecutor) -> float:
    """Typical height of the flat bed's top: the median cell of its max-z heightmap."""
    grid = task_target("hole", 0.0, executor.half_side)
    return float(np.nanmedian(executor.observe().terrain.heightmap(grid.resolution, grid.origin, grid.shape).data))


def _workspace(executor: SimExecutor) -> Workspace:
    lim = executor.half_side - executor.cfg.wall_margin - 0.1  # room for the drag inside the walls
    return Workspace(-lim, lim, -lim, lim)


def make_planner(name: str, model: LGBND, target: Heightmap, workspace: Workspace, settings: TrialSettings, seed: int):
    counter = iter(range(10_000))
    if name == "mppi":
        dyn = ModelDynamics(model)
        return lambda store, state, pose: plan_mppi(
            dyn, store, target, state=state, tool_pose=pose, budget=settings.budget, batch_size=settings.batch,
            seed=seed * 1000 + next(counter), workspace=workspace,
        )  # fmt: skip
    if name == "heuristic":
        return lambda store, state, pose: plan_heuristic(
            store, target, state=state, tool_pose=pose, workspace=workspace, scoop=model.scoop
        )
    raise ValueError(f"unknown planner {name!r}; expected mppi or heuristic")


def run_trials(model: LGBND, task: str, planner: str, settings: TrialSettings, progress: bool = True) -> list[list[float]]:
    """L1 (mm) before the first trajectory and after each, one list per trial."""
    out = []
    for i in tqdm(range(settings.trials), desc=f"{task} / {planner}", disable=not progress):
        ex = _bed(settings.seed + i, settings, model.history)
        target = task_target(task, _surface(ex), ex.half_side)
        plan = make_planner(planner, model, target, _workspace(ex), settings, i)
        result = run_task(ex, target, plan, max_trajectories=settings.trajectories)
        out.append([v * 1000 for v in result.l1])
    return out


def batch_sweep(model: LGBND, batches: list[int], budget: float, settings: TrialSettings) -> list[dict]:
    """Rollouts in ``budget`` and the L1 after executing the chosen trajectory, per batch size."""
    rows = []
    for b in batches:
        ex = _bed(settings.seed, settings, model.history)
        target = task_target("hole", _surface(ex), ex.half_side)
        obs = ex.observe()
        plan = plan_mppi(ModelDynamics(model), obs.terrain, target, budget=budget, batch_size=b, seed=0,
                         workspace=_workspace(ex))  # fmt: skip
        result = run_task(ex, target, lambda *_: plan, max_trajectories=1)
        rows.append({"batch": b, "rollouts": plan.rollouts, "predicted_l1_mm": plan.score * 1000,
                     "observed_l1_mm": result.l1[-1] * 1000, "start_l1_mm": result.l1[0] * 1000})  # fmt: skip
    return rows


def summarise(curves: list[list[float]]) -> list[tuple[float, float, float]]:
    """(median, q25, q75) per trajectory index."""
    a = np.array(curves)
    return [(float(np.median(a[:, k])), float(np.percentile(a[:, k], 25)), float(np.percentile(a[:, k], 75)))
            for k in range(a.shape[1])]  # fmt: skip


def write_report(results: dict, sweep: list[dict], out_dir: Path, machine: str) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Closed-loop planning in SAPIEN", "", f"machine: {machine}", ""]
    for task, by_planner in results.items():
        lines += [f"## {task}: L1 to target (mm) after each trajectory, median [IQR]", ""]
        n = len(next(iter(by_planner.values()))[0])
        lines.append("| planner | " + " | ".join(f"after {k}" for k in range(n)) + " |")
        lines.append("|---|" + "---|" * n)
        for planner, curves in by_planner.items():
            cells = [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in summarise(curves)]
            lines.append(f"| {planner} ({len(curves)} trials) | " + " | ".join(cells) + " |")
        lines.append("")
    if sweep:
        lines += ["## Batch size for a fixed budget (hole task, one trajectory)", "",
                  "| batch | rollouts | predicted L1 (mm) | observed L1 after (mm) | L1 before (mm) |", "|---|---|---|---|---|"]
        for r in sweep:
            lines.append(f"| {r['batch']} | {r['rollouts']} | {r['predicted_l1_mm']:.2f} | {r['observed_l1_mm']:.2f} | "
                         f"{r['start_l1_mm']:.2f} |")  # fmt: skip
    report = out_dir / "PLANNING.md"
    report.write_text("\n".join(lines) + "\n")
    (out_dir / "planning.json").write_text(json.dumps({"tasks": results, "batch_sweep": sweep}, indent=1))
    _plot(results, out_dir / "planning_l1.png")
    return report


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.5), squeeze=False)
    for ax, (task, by_planner) in zip(axes[0], results.items()):
        for planner, curves in by_planner.items():
            s = np.array(summarise(curves))
            k = np.arange(len(s))
            ax.plot(k, s[:, 0], marker="o", label=planner)
            ax.fill_between(k, s[:, 1], s[:, 2], alpha=0.25)
        ax.set_title(task)
        ax.set_xlabel("trajectories executed")
        ax.set_ylabel("heightmap L1 to target (mm)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
