"""Closed-loop planning evaluation in SAPIEN (``lgbnd eval plan``; paper Sec. V-D, Table III).

Tasks on a flat bed: dig a round hole, and dig a rectangular moat. Each trial rebuilds
the bed from its seed (so every planner starts from the identical terrain), then plans,
executes the chosen trajectory in the simulator, observes the cube centres and replans.

Dug material has to go somewhere: a *spoil strip* along the bed's +y side (``y >=
SPOIL_Y``) is left out of the score, and dumps aim there (the dump workspace). Scoops
enter anywhere inside the bed; every tool point of every motion stays inside the bed's
walls (the planners' ``tool_box``). MPPI plans with :func:`lgbnd.plan.receding_horizon`:
each plan's first batch holds the task's last plan of its family (and, with
``--heuristic-proposals N``, the heuristic's N best candidates), and most of its random scoops
aim at terrain above the target (``--excess-share``). A plan that does not beat doing nothing is
not executed. The score after each trajectory is the
mean |observed - target| height over the scored cells (mm). Also: for a fixed budget,
rollouts evaluated and the L1 reached after one executed trajectory as the MPPI batch
size varies.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lgbnd.sim.beds import TASKS
from lgbnd.sim.beds import cut as dig_cut
from lgbnd.model.dynamics import LGBND
from lgbnd.plan.heuristic import plan_heuristic
from lgbnd.plan.mppi import check_search
from lgbnd.plan import (EXCESS_SHARE, HEURISTIC_PROPOSALS, Dynamics, Workspace, motion_ranges, plan_mppi,
                           planner_dynamics, receding_horizon, run_task)
from lgbnd.sim.dataset import FORMAT, build_manifest, write_json
from lgbnd.sim.episode import SimConfig
from lgbnd.sim.executor import SimExecutor, flat_bed_config, write_recording
from lgbnd_types import Heightmap

RES = 0.02  # m, target grid (coarser than the 1.25 cm cubes, so observed cells are rarely empty)
DIG = 0.03  # m, depth of the hole / moat below the initial surface
SPOIL_Y = 0.07  # m, cells with centres above this are the spoil strip (not scored)
TASK_Y = -0.04  # m, y of the hole's / moat's centre: away from the spoil strip


def task_target(task: str, surface_z: float, half: float, margin: float = 0.05) -> Heightmap:
    """Target heightmap on the bed interior: the flat surface with a hole or a moat cut in."""
    n = int(round(2 * (half - margin) / RES))
    origin = (-half + margin, -half + margin)
    c = origin[0] + (np.arange(n) + 0.5) * RES
    x, y = np.meshgrid(c, c)
    y = y - TASK_Y
    cut = dig_cut(task, x, y)
    data = np.where(cut, surface_z - DIG, surface_z).astype(np.float32)
    return Heightmap(data, RES, origin)


def task_mask(target: Heightmap) -> np.ndarray:
    """Scored cells: everything but the spoil strip."""
    _, y = target.cell_centers()
    return np.broadcast_to(y[:, None] < SPOIL_Y, target.shape).copy()


@dataclass
class TrialSettings:
    trials: int = 10
    trajectories: int = 6
    budget: float = 2.0
    batch: int = 16
    iterations: int | None = None  # MPPI iterations per plan (None: until the budget)
    seed: int = 2_000_000  # bed seeds, disjoint from training and held-out seeds
    cubes: int = 3200
    shards: int = 1  # processes each MPPI batch is split over (lgbnd.plan.sharded)
    motions: str = "trained"  # MPPI's search box: "trained" (the training episodes' motions) or "all" (every valid one)
    heuristic_proposals: int = HEURISTIC_PROPOSALS  # the heuristic's candidates in each MPPI plan's first batch
    excess_share: float = EXCESS_SHARE  # share of MPPI's first random scoops centred on terrain above the target
    min_gain: float = 0.0  # m: the predicted gain an MPPI scoop must exceed to be executed
    bed_settle: int = 1  # the generator whose settle the beds get (flat_bed_config): 2 creeps far less

    def __post_init__(self) -> None:  # clear errors for bad choices, before any trial
        motion_ranges(self.motions, None)
        if self.bed_settle not in (1, 2):
            raise ValueError(f"bed settle must be generator 1's or 2's, got {self.bed_settle}")
        check_search(self.excess_share, self.min_gain)

    def bed_config(self) -> SimConfig:
        """The trials' flat bed: ``cubes`` cubes, settled as generator ``bed_settle`` settles."""
        return flat_bed_config(self.bed_settle, n_cubes=self.cubes)

    def planner_label(self, planner: str) -> str:
        """The planner's name in the results: MPPI searching all motions (not the default) is told apart."""
        return "mppi (all motions)" if planner == "mppi" and self.motions == "all" else planner


def trial_bed(seed: int, settings: TrialSettings, history: int, record: bool = False) -> SimExecutor:
    return SimExecutor(seed, settings.bed_config(), history=history, record=record)


RECORD_SPLIT = "closed-loop"  # the split name of recorded trials' episodes


def recording_dir(record: Path, task: str, planner: str) -> Path:
    """One dataset folder per task and planner under ``record`` (a trial's bed seed names its shard)."""
    return Path(record) / f"{task}-{planner}"


def start_recording(record: Path, tasks: list[str], planners: list[str], settings: TrialSettings) -> None:
    """Each recording folder's ``dataset.json``: the bed settings, which training reads (plates, cubes)."""
    for task in tasks:
        for planner in planners:
            folder = recording_dir(record, task, planner)
            folder.mkdir(parents=True, exist_ok=True)
            write_json(folder / "dataset.json", {"format": FORMAT, "split": RECORD_SPLIT, "seed_offset": settings.seed,
                                                 "config": settings.bed_config().to_dict(),
                                                 "source": {"task": task, "planner": planner}})


def bed_surface(executor: SimExecutor) -> float:
    """Typical height of the flat bed's top: the median cell of its max-z heightmap."""
    grid = task_target("hole", 0.0, executor.half_side)
    return float(np.nanmedian(executor.observe().terrain.heightmap(grid.resolution, grid.origin, grid.shape).data))


def workspaces(executor: SimExecutor, target: Heightmap) -> dict[str, Workspace]:
    """Tip box per scoop state, all with the bed's inside as the tool box.

    Scoops (empty scoop) move anywhere inside the walls (the tool box keeps the whole
    scoop there, at every pose); dumps (holding) aim at the spoil strip.
    """
    wall = executor.half_side - executor.cfg.wall_margin
    box = (-wall, wall, -wall, wall)
    x0, x1, _, y1 = target.extent
    return {"empty": Workspace(-wall, wall, -wall, wall, tool_box=box),
            "holding": Workspace(x0, x1, SPOIL_Y + RES / 2, y1, tool_box=box)}


def make_planner(name: str, model: LGBND, target: Heightmap, spaces: dict[str, Workspace], settings: TrialSettings,
                 seed: int, dynamics: Dynamics):
    mask = task_mask(target)
    if name == "mppi":
        return receding_horizon(dynamics, target, mask=mask, workspaces=spaces, seed=seed,
                                budget=settings.budget, batch_size=settings.batch, iterations=settings.iterations,
                                param_ranges=motion_ranges(settings.motions, model.trained_motions),
                                heuristic_proposals=settings.heuristic_proposals, excess_share=settings.excess_share,
                                min_gain=settings.min_gain)
    if name == "heuristic":
        return lambda store, state, pose: plan_heuristic(
            store, target, mask=mask, state=state, tool_pose=pose, workspace=spaces[state], scoop=model.scoop
        )
    raise ValueError(f"unknown planner {name!r}; expected mppi or heuristic")


def run_trial(model: LGBND, task: str, planner: str, settings: TrialSettings, index: int,
              record: Path | None = None) -> dict:
    """One trial: the observed L1 (mm) before the first trajectory and after each, and what was planned.
    With ``record``, every executed path is written as a dataset episode (``recording_dir``)."""
    ex = trial_bed(settings.seed + index, settings, model.history, record=record is not None)
    target = task_target(task, bed_surface(ex), ex.half_side)
    dynamics = planner_dynamics(model, settings.shards if planner == "mppi" else 1)
    try:
        plan = make_planner(planner, model, target, workspaces(ex, target), settings, index, dynamics)
        result = run_task(ex, target, plan, mask=task_mask(target), max_trajectories=settings.trajectories)
    finally:
        dynamics.close()
    if record is not None:
        write_recording(ex, recording_dir(record, task, planner), RECORD_SPLIT,
                        {"task": task, "planner": settings.planner_label(planner), "trial": index})
    plans = [{"family": p.family, "verdict": p.verdict, "executed": p.improves, "predicted_l1_mm": p.score * 1000,
              "before_l1_mm": p.current_score * 1000, "predicted_gain_mm": p.gain * 1000, "rollouts": p.rollouts,
              "iterations": p.iterations, "batch_sizes": p.batch_sizes, "stopped_by": p.stopped_by,
              "truncated_batch": p.truncated_batch, "seconds": p.elapsed} for p in result.plans]
    return {"l1": [v * 1000 for v in result.l1], "plans": plans}


_WORKER_MODEL: LGBND | None = None


def _init_worker(checkpoint: str, device: str) -> None:
    global _WORKER_MODEL
    import torch

    from lgbnd.model.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    _WORKER_MODEL = load_checkpoint(checkpoint, device)


def _worker_trial(task: str, planner: str, settings: TrialSettings, index: int, record: Path | None) -> dict:
    return run_trial(_WORKER_MODEL, task, planner, settings, index, record)


def run_trials(model: LGBND, tasks: list[str], planners: list[str], settings: TrialSettings, *, workers: int = 1,
               checkpoint: str | None = None, device: str = "cpu", progress: bool = True,
               record: Path | None = None) -> dict:
    """Every (task, planner, trial): ``{task: {planner: [trial, ...]}}`` with trials from :func:`run_trial`.

    With ``workers > 1`` trials run in that many processes, each loading ``checkpoint``;
    every trial is rebuilt from its own seed, so the results do not depend on ``workers``.
    With ``record`` (a folder), every executed path becomes a training episode: one dataset folder
    per task and planner under it (``lgbnd train dynamics --data`` reads the folder whole).
    """
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; expected some of {TASKS}")
    for planner in planners:
        if planner not in ("mppi", "heuristic"):
            raise ValueError(f"unknown planner {planner!r}; expected mppi or heuristic")
    if record is not None:
        start_recording(record, tasks, planners, settings)
    jobs = [(t, p, i) for t in tasks for p in planners for i in range(settings.trials)]
    bar = tqdm(total=len(jobs), desc="planning trials", unit="trial", disable=not progress)
    done: dict[tuple[str, str, int], dict] = {}
    if workers <= 1:
        for job in jobs:
            done[job] = run_trial(model, *job[:2], settings, job[2], record)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if checkpoint is None:
            raise ValueError("running trials in several processes needs the checkpoint's path")
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(str(checkpoint), device)) as pool:
            futures = {pool.submit(_worker_trial, t, p, settings, i, record): (t, p, i) for t, p, i in jobs}
            for fut in as_completed(futures):
                done[futures[fut]] = fut.result()
                bar.update()
    bar.close()
    if record is not None:
        for task in tasks:
            for planner in planners:
                build_manifest(recording_dir(record, task, planner))
    return {t: {settings.planner_label(p): [done[(t, p, i)] for i in range(settings.trials)] for p in planners}
            for t in tasks}


def batch_sweep(model: LGBND, batches: list[int], budget: float, settings: TrialSettings) -> list[dict]:
    """Rollouts in ``budget`` and the L1 after executing the chosen trajectory, per batch size."""
    rows = []
    for b in batches:
        ex = trial_bed(settings.seed, settings, model.history)
        target = task_target("hole", bed_surface(ex), ex.half_side)
        mask = task_mask(target)
        dynamics = planner_dynamics(model, settings.shards)
        try:
            plan = plan_mppi(dynamics, ex.observe().terrain, target, mask=mask, budget=budget, batch_size=b,
                             seed=0, workspace=workspaces(ex, target)["empty"],
                             param_ranges=motion_ranges(settings.motions, model.trained_motions))
        finally:
            dynamics.close()
        result = run_task(ex, target, lambda *_: plan, mask=mask, max_trajectories=1)
        rows.append({"batch": b, "budget_s": budget, "rollouts": plan.rollouts, "iterations": plan.iterations,
                     "batch_sizes": plan.batch_sizes, "verdict": plan.verdict, "predicted_l1_mm": plan.score * 1000,
                     "observed_l1_mm": result.l1[-1] * 1000, "start_l1_mm": result.l1[0] * 1000})
    return rows


SAME_BEDS = ("trials", "trajectories", "seed", "cubes", "bed_settle")  # settings that make two runs' trials the same trials


def merge_runs(results: dict, earlier: dict, settings: TrialSettings) -> dict:
    """``results`` plus the planners of an ``earlier`` run's planning.json it lacks, task by task.

    The earlier run must have played the same trials (:data:`SAME_BEDS`) on the same kind of
    machine: a planner without rollouts (the heuristic) then gives the same trials again, so an
    MPPI rerun can be set next to it without replaying it. (PhysX's arithmetic differs between
    CPUs: the same seed builds a slightly different bed on another processor.)
    """
    theirs = earlier.get("settings")
    if theirs is None:
        raise ValueError("the earlier planning.json records no settings (written before --merge existed); rerun it")
    mine = asdict(settings)
    differ = [k for k in SAME_BEDS if theirs.get(k, getattr(TrialSettings, k)) != mine[k]]  # absent: the default then
    if differ:
        raise ValueError("the earlier run played other trials: " + ", ".join(f"{k} {theirs.get(k)} vs {mine[k]}" for k in differ))
    merged = {task: dict(by_planner) for task, by_planner in results.items()}
    for task, by_planner in merged.items():
        for planner, trials in earlier["tasks"].get(task, {}).items():
            by_planner.setdefault(planner, trials)
    return merged


def summarise(trials: list[dict]) -> list[tuple[float, float, float]]:
    """(median, q25, q75) of the observed L1 per trajectory index."""
    a = np.array([t["l1"] for t in trials])
    return [(float(np.median(a[:, k])), float(np.percentile(a[:, k], 25)), float(np.percentile(a[:, k], 75)))
            for k in range(a.shape[1])]


WORSE_MM = 0.5  # an executed plan that raises the observed L1 by more than this made the terrain worse


def executed_plans(trials: list[dict]) -> list[dict]:
    """Every executed plan (verdict "improves": the task loop runs no other) with its observed L1
    before and after (mm)."""
    out = []
    for t in trials:
        for k, p in enumerate(t["plans"]):
            if p.get("executed", p.get("verdict", "improves") == "improves"):
                out.append({**p, "observed_before_mm": t["l1"][k], "observed_after_mm": t["l1"][k + 1]})
    return out


def plan_summary(planner: str, trials: list[dict]) -> list[str]:
    """The planner's plans in numbers: how many ran, were executed, made it worse, and how well
    the predicted gain (L1 before - predicted L1) tracked the observed one."""
    plans = [p for t in trials for p in t["plans"]]
    if not plans:
        return []
    done = executed_plans(trials)
    rollouts, secs = np.mean([p["rollouts"] for p in plans]), np.mean([p["seconds"] for p in plans])
    lower = sum(p["before_l1_mm"] - p["predicted_l1_mm"] > 0 for p in done)
    # a dump onto the unscored spoil strip leaves the L1 as it is and frees the scoop for the next scoop
    frees = sum(p["family"] == "dump" and p["before_l1_mm"] - p["predicted_l1_mm"] <= 0 for p in done)
    lines = [f"- {planner}: {len(plans)} plans, {rollouts:.1f} rollouts and {secs:.2f} s per plan on average; "
             f"{len(done)} executed ({lower} predicted to lower the L1, {frees} dumps that empty the scoop without "
             f"changing it), {len(plans) - len(done)} not (doing nothing was as good)"]
    if done:
        observed = np.array([p["observed_before_mm"] - p["observed_after_mm"] for p in done])
        predicted = np.array([p["before_l1_mm"] - p["predicted_l1_mm"] for p in done])
        worse = -observed > WORSE_MM
        corr = float(np.corrcoef(predicted, observed)[0, 1]) if len(done) > 2 and predicted.std() > 0 else float("nan")
        # every number a gain (L1 before - after: + is better), the lowest too, whether or not it is a loss
        lines.append(f"  - gain per executed plan, predicted {predicted.mean():+.2f} mm vs observed {observed.mean():+.2f} mm "
                     f"on average, correlation {corr:.2f}; lowest observed gain {observed.min():+.2f} mm; "
                     f"{int(worse.sum())} left the terrain more than {WORSE_MM} mm worse")
    return lines


def write_report(results: dict, sweep: list[dict], out_dir: Path, machine: str, settings: TrialSettings) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    its = "until the budget" if settings.iterations is None else f"{settings.iterations} iterations"
    lines = ["# Closed-loop planning in SAPIEN", "", f"machine: {machine}", "",
             f"MPPI: batch {settings.batch}, {its}, budget {settings.budget:g} s per plan"
             + (f", each batch split over {settings.shards} processes" if settings.shards > 1 else "")
             + (", searching only the motions of the training episodes" if settings.motions == "trained"
                else ", searching all motions")
             + f", {settings.excess_share:g} of the first random scoops centred on the excess"
             + f", {settings.heuristic_proposals} heuristic proposals"
             + (f", scoops executed when predicted to gain more than {settings.min_gain * 1e3:g} mm"
                if settings.min_gain > 0 else "")
             + f"; {settings.cubes} cubes per bed, settled as generator {settings.bed_settle} settles; "
             f"spoil strip y >= {SPOIL_Y} m not scored.", ""]
    for task, by_planner in results.items():
        lines += [f"## {task}: L1 to target (mm) after each trajectory, median [IQR]", ""]
        n = len(next(iter(by_planner.values()))[0]["l1"])
        lines.append("| planner | " + " | ".join(f"after {k}" for k in range(n)) + " |")
        lines.append("|---|" + "---|" * n)
        for planner, trials in by_planner.items():
            cells = [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in summarise(trials)]
            lines.append(f"| {planner} ({len(trials)} trials) | " + " | ".join(cells) + " |")
        lines.append("")
        for planner, trials in by_planner.items():
            lines += plan_summary(planner, trials)
        lines.append("")
    if sweep:
        lines += ["## Batch size for a fixed budget (hole task, one trajectory)", "",
                  "| budget (s) | batch | iterations | rollouts | predicted L1 (mm) | observed L1 after (mm) | L1 before (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for r in sweep:
            lines.append(f"| {r['budget_s']:g} | {r['batch']} | {r['iterations']} | {r['rollouts']} | "
                         f"{r['predicted_l1_mm']:.2f} | {r['observed_l1_mm']:.2f} | {r['start_l1_mm']:.2f} |")
    report = out_dir / "PLANNING.md"
    report.write_text("\n".join(lines) + "\n")
    (out_dir / "planning.json").write_text(json.dumps({"settings": asdict(settings), "tasks": results,
                                                       "batch_sweep": sweep}, indent=1))
    _plot(results, out_dir / "planning_l1.png")
    return report


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.5), squeeze=False)
    for ax, (task, by_planner) in zip(axes[0], results.items()):
        for planner, trials in by_planner.items():
            s = np.array(summarise(trials))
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
