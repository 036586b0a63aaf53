"""Plan quality per time budget: does the default planner find an improving scoop, and how good is it?

Issue 32 item 6. On seeded dig tasks (holes, moats, trenches and levelling, cut into bumpy beds of two
sizes, as ``lgbnd terrain bumpy`` makes them) it plans the first scoop with the default planner (MPPI as
``lgbnd plan`` runs it: the default model, trained motions, scoops aimed at the excess, the screen) at
each budget, and records the verdict, the predicted gain (0 when the plan is to do nothing), the
candidates judged by the model (rollouts) and ranked by the screen, and when the first improving
scoop was found. Planning at each budget gives the anytime curve; each plan's per-iteration best is
kept too. References per task: the heuristic's candidate judged by the same model (predicted from
the same particles and scored by the same Scorer), and a long plan (``--reference-budget``).

Bumpy heightmap beds have no SAPIEN twin, so the observed gain comes from extra tasks in SAPIEN: each
plan returned there (and the heuristic's candidate) is executed from the bed's starting state, restored
before each, and the L1 after is measured with the same Scorer, on the cubes. ``--observe N``: the
closed-loop beds (flat, ``lgbnd eval plan``'s hole and moat targets, and a trench), planned from the
cubes. ``--relief N``: the bumpy tasks' cuts in SAPIEN beds with the generator's relief, planned from
the bed's heightmap as a field team sends one (filled into particles as ``lgbnd plan`` fills it), or
with ``--relief-from cubes`` from the cubes: how far a plan comes true, and what the heightmap costs.

Resumable: every row is appended to ``--json`` as it is done, and rows already there (same task,
planner, budget, seed and settings) are skipped, so an interrupted run goes on where it stopped.
``--part K/N`` runs every N-th task (one process per free core, each with its own JSON);
``--report`` merges JSON files and prints the table and whether the done-when conditions hold.

    python bench/plan_quality.py --json bench/results/plan_quality.json      # 20 tasks x 5/15/60 s + 120 s
    python bench/plan_quality.py --tasks 2 --budgets 2 --reference-budget 0 --json /tmp/smoke.json  # smoke
    python bench/plan_quality.py --tasks 0 --relief 8 --budgets 15 --reference-budget 0 --json OUT.json
    python bench/plan_quality.py --report bench/results/plan_quality.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KINDS = ("hole", "moat", "trench", "levelling")
BED_SIDES = (0.4, 0.6)  # m: the README's bumpy bed and one with 2.25x the area (the same cut scores less of it)
BED_RESOLUTION = 0.0125  # m per cell, `lgbnd terrain bumpy`'s default
TASK_SEED0 = 7000  # bumpy bed seeds: task i uses TASK_SEED0 + i
CENTRE_JITTER = 0.04  # m: a task's cut is centred this far at most from the bed's middle, in x and y
DIG_DEPTH = 0.03  # m: holes, moats and trenches
TRENCH_LENGTH = 0.24  # m
TRENCH_WIDTH = 0.08  # m
LEVEL_HALF = 0.12  # m: half side of the square levelled to its mean height (a 24 cm square: a third of the small bed)
OBSERVE_KINDS = ("hole", "moat", "trench")  # a flat SAPIEN bed is already level: no levelling task there
RELIEF_SEED0 = 8000  # SAPIEN relief beds: task i uses RELIEF_SEED0 + i
RELIEF_MARGIN = 0.02  # m: the relief tasks' grid stops this far inside the bed's walls
FAR_FIELD = 0.08  # m from the tool's path (x-y): cells beyond it are the far field, reported apart in SAPIEN

# issue 32's done-when, at 15 s
DONE_BUDGET = 15.0
DONE_SHARE = 0.9  # of the tasks where the model judges the heuristic's candidate an improvement
DONE_CONSIDERED = 300  # screened + judged per plan
DONE_JUDGED = 12


# -- tasks ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskSpec:
    name: str
    kind: str  # one of KINDS
    bed: str  # "bumpy" (a heightmap bed), "sapien" (a closed-loop bed, --observe) or "relief" (--relief)
    side: float  # m; the closed-loop beds' own side for "sapien"
    seed: int  # bumpy or relief bed seed, or the closed-loop bed index
    centre: tuple[float, float]  # m, offset of the cut from the bed's (bumpy) or the task's (sapien) centre
    angle: float  # rad, a trench's heading


def task_specs(n_tasks: int, n_observe: int = 0, n_relief: int = 0, relief_from: str = "heightmap") -> list[TaskSpec]:
    """``n_tasks`` bumpy-bed tasks (kinds in turn, bed sizes alternating every len(KINDS) tasks, each with
    its own seeded bed, centre and trench heading), then ``n_observe`` closed-loop SAPIEN tasks, then
    ``n_relief`` SAPIEN relief tasks (kinds in turn, each with its own seeded bed, centre and heading),
    planned from the bed's heightmap or (``relief_from="cubes"``, tasks named relief-cubes-...) its cubes."""
    specs = []
    for i in range(n_tasks):
        kind, side, seed = KINDS[i % len(KINDS)], BED_SIDES[(i // len(KINDS)) % len(BED_SIDES)], TASK_SEED0 + i
        rng = np.random.default_rng(seed)
        centre = tuple(float(v) for v in rng.uniform(-CENTRE_JITTER, CENTRE_JITTER, 2))
        specs.append(TaskSpec(f"bumpy{side * 100:g}cm-{kind}-{seed}", kind, "bumpy", side, seed, centre,
                              float(rng.uniform(0, math.pi))))
    for i in range(n_observe):
        kind = OBSERVE_KINDS[i % len(OBSERVE_KINDS)]
        specs.append(TaskSpec(f"sapien-{kind}-{i}", kind, "sapien", 0.0, i, (0.0, 0.0), 0.0))
    for i in range(n_relief):
        kind, seed = KINDS[i % len(KINDS)], RELIEF_SEED0 + i
        rng = np.random.default_rng(seed)
        centre = tuple(float(v) for v in rng.uniform(-CENTRE_JITTER, CENTRE_JITTER, 2))
        prefix = "relief-cubes" if relief_from == "cubes" else "relief"
        specs.append(TaskSpec(f"{prefix}-{kind}-{seed}", kind, "relief", 0.0, seed, centre, float(rng.uniform(0, math.pi))))
    return specs


def trench_cells(hm, centre: tuple[float, float], angle: float, length: float = TRENCH_LENGTH,
                 width: float = TRENCH_WIDTH):
    """Cells whose centres lie in the straight ``length`` x ``width`` strip through ``centre`` along ``angle``."""
    xs, ys = hm.cell_centers()
    dx, dy = xs[None, :] - centre[0], ys[:, None] - centre[1]
    along = dx * math.cos(angle) + dy * math.sin(angle)
    across = -dx * math.sin(angle) + dy * math.cos(angle)
    return (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)


def trench_target(hm, centre: tuple[float, float], angle: float, depth: float = DIG_DEPTH,
                  length: float = TRENCH_LENGTH, width: float = TRENCH_WIDTH):
    """``hm`` with a straight trench ``depth`` deep cut along ``angle`` through ``centre`` (absolute x, y)."""
    from lgbnd_types import Heightmap

    cut = trench_cells(hm, centre, angle, length, width)
    return Heightmap(np.where(cut, hm.data - depth, hm.data).astype(np.float32), hm.resolution, hm.origin, hm.frame_id)


def level_cells(hm, centre: tuple[float, float], half: float = LEVEL_HALF):
    xs, ys = hm.cell_centers()
    return (np.abs(xs[None, :] - centre[0]) <= half) & (np.abs(ys[:, None] - centre[1]) <= half)


def levelling_target(hm, centre: tuple[float, float], half: float = LEVEL_HALF):
    """``hm`` with the square of half side ``half`` around ``centre`` set to its own mean height (the
    material is to be moved within it, so the level is the one that needs no import)."""
    from lgbnd_types import Heightmap

    region = level_cells(hm, centre, half)
    level = float(np.nanmean(hm.data[region]))
    return Heightmap(np.where(region, np.float32(level), hm.data).astype(np.float32), hm.resolution, hm.origin,
                     hm.frame_id)


def bumpy_task(spec: TaskSpec, bed=None):
    """(bed, target) heightmaps of a bumpy-bed task (on ``bed``, default the task's seeded bumpy bed)."""
    from lgbnd.sim.beds import bumpy_bed, dig_target

    bed = bed if bed is not None else bumpy_bed(spec.seed, side=spec.side, resolution=BED_RESOLUTION)
    x0, x1, y0, y1 = bed.extent
    centre = ((x0 + x1) / 2 + spec.centre[0], (y0 + y1) / 2 + spec.centre[1])
    if spec.kind in ("hole", "moat"):
        return bed, dig_target(bed, spec.kind, DIG_DEPTH, centre)
    if spec.kind == "trench":
        return bed, trench_target(bed, centre, spec.angle)
    if spec.kind == "levelling":
        return bed, levelling_target(bed, centre)
    raise ValueError(f"unknown task kind {spec.kind!r}; expected one of {KINDS}")


@dataclass
class Scene:
    """What a task's plans start from: the particles, the target and how both planners see them."""
    store: object  # TerrainStore
    target: object  # Heightmap
    mask: np.ndarray | None
    reference: object | None  # the heightmap the store was filled from (bumpy beds), else None
    workspace: object  # Workspace for scoops
    executor: object | None = None  # SimExecutor (sapien and relief tasks)
    start: tuple | None = None  # the executor's snapshot before any motion
    cubes: object | None = None  # the executor's first terrain, where the observed L1 is measured (default: store)


def build_scene(spec: TaskSpec, model) -> Scene:
    from lgbnd.plan import DEFAULT_DEPTH, Workspace, as_store

    if spec.bed == "bumpy":
        bed, target = bumpy_task(spec)
        store = as_store(bed, DEFAULT_DEPTH, model.fill_density, history=model.history)
        return Scene(store, target, None, bed, Workspace.of(target))
    if spec.bed == "relief":  # a SAPIEN bed with relief, planned from its heightmap
        from lgbnd.plan import current_heightmap
        from lgbnd.sim.episode import SimConfig
        from lgbnd.sim.executor import SimExecutor
        from lgbnd_types import Grid

        ex = SimExecutor(spec.seed, SimConfig.for_generator(2), history=model.history)  # settled: no creep
        cubes = ex.observe().terrain
        half = ex.half_side - RELIEF_MARGIN
        n = int(round(2 * half / BED_RESOLUTION))
        grid = Grid(BED_RESOLUTION, (-half, -half), (n, n))
        bed = grid.heightmap(current_heightmap(cubes, grid))
        bed, target = bumpy_task(spec, bed)
        if spec.name.startswith("relief-cubes"):  # planned from the cubes themselves, as the closed loop plans
            return Scene(cubes, target, None, None, Workspace.of(target), ex, ex.snapshot())
        store = as_store(bed, DEFAULT_DEPTH, model.fill_density, history=model.history)
        return Scene(store, target, None, bed, Workspace.of(target), ex, ex.snapshot(), cubes)
    # a closed-loop bed as `lgbnd eval plan` builds it
    from lgbnd.learn.closed_loop import TASK_Y, TrialSettings, bed_surface, task_mask, task_target, trial_bed, workspaces

    trial = TrialSettings()
    ex = trial_bed(trial.seed + spec.seed, trial, model.history)
    surface = bed_surface(ex)
    if spec.kind == "trench":
        flat = task_target("hole", surface, ex.half_side)
        flat = type(flat)(np.full(flat.shape, surface, np.float32), flat.resolution, flat.origin, flat.frame_id)
        target = trench_target(flat, (0.0, TASK_Y), 0.0)
    else:
        target = task_target(spec.kind, surface, ex.half_side)
    return Scene(ex.observe().terrain, target, task_mask(target), None, workspaces(ex, target)["empty"], ex, ex.snapshot())


def far_cells(grid, poses: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: cells farther than ``FAR_FIELD`` (x-y) from every pose of the tool's path."""
    xs, ys = grid.lo[0] + (np.arange(grid.shape[1]) + 0.5) * grid.resolution, grid.lo[1] + (np.arange(grid.shape[0]) + 0.5) * grid.resolution
    cx, cy = np.meshgrid(xs, ys)
    d2 = np.min([(cx - x) ** 2 + (cy - y) ** 2 for x, y in np.asarray(poses)[:, :2]], axis=0)
    return d2 > FAR_FIELD ** 2


def l1_change(scorer, before: np.ndarray, after: np.ndarray, cells: np.ndarray) -> float:
    """The part of the L1 drop (m, before minus after) that ``cells`` make (they sum to the whole drop)."""
    from lgbnd.plan import heightmap_l1

    use = scorer.cells & cells
    if not use.any():
        return 0.0
    drop = heightmap_l1(before, scorer.target.data, use, scorer.empty_height) - heightmap_l1(
        after, scorer.target.data, use, scorer.empty_height)
    return float(drop * use.sum() / scorer.cells.sum())


def observe_gain(scene: Scene, poses: np.ndarray, family: str, params) -> tuple[float, float]:
    """Observed L1 before minus after (m) of executing ``poses`` in SAPIEN from the task's starting state,
    scored as ``run_task`` scores (the Scorer of the first observation; held material left out), and
    the part of it from the far field (:func:`far_cells`)."""
    from lgbnd.plan import Scorer, carried_particles

    cubes = scene.cubes if scene.cubes is not None else scene.store
    scorer = Scorer.of(scene.target, scene.mask, cubes)
    before = scorer.now(cubes)[0]
    scene.executor.restore(scene.start)
    obs = scene.executor.execute(poses, family, params)
    state = "holding" if obs.holding else "empty"
    after = scorer.now(obs.terrain, carried_particles(obs.terrain, state, obs.tool_pose, scene.executor.cfg.scoop))[0]
    everywhere = np.ones(scorer.target.shape, bool)
    return l1_change(scorer, before, after, everywhere), l1_change(scorer, before, after, far_cells(scorer.grid, poses))


def predicted_far_gain(scene: Scene, predicted: np.ndarray, poses: np.ndarray) -> float:
    """The far field's part of a predicted gain (m; ``predicted``: the Scorer's rendering after the path)."""
    from lgbnd.plan import Scorer

    scorer = Scorer.of(scene.target, scene.mask, scene.store, reference=scene.reference)
    return l1_change(scorer, scorer.now(scene.store)[0], predicted, far_cells(scorer.grid, poses))


# -- the plans --------------------------------------------------------------------------------------
def row_key(row: dict) -> tuple:
    return (row["task"], row["planner"], row["budget"], row["seed"], row["settings"])


def cumulative_best_gain_mm(history: list[float], current: float) -> list[float]:
    """Best predicted gain so far after each iteration (mm, 0 until one improves): the plan's anytime curve."""
    best, out = current, []
    for score in history:
        if score == score:  # NaN: nothing finished in that iteration
            best = min(best, score)
        out.append(round(max(0.0, current - best) * 1e3, 4))
    return out


def default_plan(scene: Scene, dynamics, model, budget: float, seed: int, batch: int, settings: dict):
    """MPPI with ``lgbnd plan``'s settings (``settings`` over them), from the task's particles."""
    from lgbnd.plan import EXCESS_SHARE, HEURISTIC_PROPOSALS, motion_ranges, plan_mppi

    options = dict(mask=scene.mask, budget=budget, batch_size=batch, seed=seed, workspace=scene.workspace,
                   reference=scene.reference, heuristic_proposals=HEURISTIC_PROPOSALS, excess_share=EXCESS_SHARE,
                   param_ranges=motion_ranges("trained", model.trained_motions))
    options.update(settings)
    return plan_mppi(dynamics, scene.store, scene.target, **options)


def mppi_row(spec: TaskSpec, scene: Scene, dynamics, model, budget: float, seed: int, batch: int, settings: dict) -> dict:
    r = default_plan(scene, dynamics, model, budget, seed, batch, settings)
    row = {"task": spec.name, "kind": spec.kind, "bed": spec.bed, "side": spec.side, "planner": "mppi",
           "budget": budget, "seed": seed, "settings": json.dumps(settings, sort_keys=True), "verdict": r.verdict,
           "current_mm": r.current_score * 1e3, "gain_mm": r.gain * 1e3, "judged": r.rollouts, "screened": r.screened,
           "iterations": r.iterations, "restarts": r.restarts, "seconds": r.elapsed,
           "first_improving_s": r.first_improving_s, "anytime_gain_mm": cumulative_best_gain_mm(r.history, r.current_score),
           "batch_sizes": r.batch_sizes, "params": None if r.params is None else [float(v) for v in r.params.values]}
    if scene.executor is not None and r.improves:
        observed, far = observe_gain(scene, r.poses, r.family, r.params)
        row.update(observed_gain_mm=observed * 1e3, observed_far_mm=far * 1e3,
                   predicted_far_mm=predicted_far_gain(scene, r.predicted.data, r.poses) * 1e3)
    return row


def heuristic_row(spec: TaskSpec, scene: Scene, dynamics, model) -> dict:
    """The heuristic's candidate, judged by the model: predicted from the same particles, scored by the same
    Scorer (``reference=`` the bed heightmap) and by the rule MPPI's plans must pass."""
    from lgbnd.plan import Scorer, beats_doing_nothing
    from lgbnd.plan.heuristic import plan_heuristic

    t0 = time.perf_counter()
    h = plan_heuristic(scene.store, scene.target, mask=scene.mask, scoop=model.scoop, workspace=scene.workspace,
                       reference=scene.reference)
    heuristic_s = time.perf_counter() - t0
    chosen = h if h.improves else h.candidate  # its best by its own volume model, improving or not
    scorer = Scorer.of(scene.target, scene.mask, scene.store, reference=scene.reference)
    current = scorer.now(scene.store)[1]
    t0 = time.perf_counter()
    pred = dynamics.predict(scene.store, [chosen.poses], scorer.grid)
    judged_s = time.perf_counter() - t0
    score = float(scorer.l1(scorer.rendered(pred.heightmaps))[0]) if pred.done[0] else float("nan")
    improves = bool(beats_doing_nothing("pds", np.array([score]), pred.holding, current)[0])
    row = {"task": spec.name, "kind": spec.kind, "bed": spec.bed, "side": spec.side, "planner": "heuristic",
           "budget": None, "seed": 0, "settings": "{}", "verdict": "improves" if improves else "no_improvement",
           "current_mm": current * 1e3, "own_gain_mm": h.gain * 1e3 if h.improves else (h.current_score - chosen.score) * 1e3,
           "judged_gain_mm": (current - score) * 1e3, "gain_mm": max(0.0, current - score) * 1e3 if improves else 0.0,
           "heuristic_s": heuristic_s, "judged_s": judged_s, "params": [float(v) for v in chosen.params.values]}
    if scene.executor is not None:  # executed whatever the model says: the reference is the candidate itself
        observed, far = observe_gain(scene, chosen.poses, "pds", chosen.params)
        row.update(observed_gain_mm=observed * 1e3, observed_far_mm=far * 1e3,
                   predicted_far_mm=predicted_far_gain(scene, scorer.rendered(pred.heightmaps)[0], chosen.poses) * 1e3)
    return row


def load_rows(path: Path | None) -> list[dict]:
    if path is None or not path.exists():
        return []
    data = json.loads(path.read_text())
    return data["rows"] if isinstance(data, dict) else data


def save_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps({"rows": rows}, indent=1))
    os.replace(tmp, path)  # an interrupted write leaves the old file whole


def wanted_rows(spec: TaskSpec, budgets: list[float], seeds: list[int], settings: dict) -> list[tuple]:
    """The (planner, budget, seed) rows a task needs: the heuristic once, then each seed's budgets in turn."""
    key = json.dumps(settings, sort_keys=True)
    rows = [(spec.name, "heuristic", None, 0, "{}")]
    return rows + [(spec.name, "mppi", float(b), s, key) for s in seeds for b in budgets]


def run(args) -> list[dict]:
    import torch

    from lgbnd.model.checkpoint import load_checkpoint
    from lgbnd.model.machine import describe_machine
    from lgbnd.model.models_dir import default_checkpoint
    from lgbnd.plan import planner_dynamics

    torch.set_num_threads(args.threads)
    machine = describe_machine("cpu")
    print(machine, flush=True)
    machine, _, load = machine.rpartition(", load average ")  # the load goes in each row, apart from the machine
    checkpoint = args.checkpoint or default_checkpoint()
    model = load_checkpoint(checkpoint, "cpu")
    settings = json.loads(args.settings)
    budgets = list(args.budgets) + ([args.reference_budget] if args.reference_budget > 0 else [])
    rows = load_rows(args.json)
    done = {row_key(r) for r in rows}
    specs = task_specs(args.tasks, args.observe, args.relief, args.relief_from)
    first, every = args.part
    for spec in specs[first - 1::every]:
        todo = [w for w in wanted_rows(spec, budgets, args.seeds, settings) if w not in done]
        if not todo:
            continue
        scene = build_scene(spec, model)
        dynamics = planner_dynamics(model, 1)
        try:
            if args.warmup > 0:  # the step-cost estimate a served or closed-loop planner already has
                default_plan(scene, dynamics, model, args.warmup, 10_000, args.batch, settings)
            for _, planner, budget, seed, _ in todo:
                if planner == "heuristic":
                    row = heuristic_row(spec, scene, dynamics, model)
                else:
                    row = mppi_row(spec, scene, dynamics, model, budget, seed, args.batch, settings)
                row.update(machine=machine, load_average=float(load or "nan"), checkpoint=str(checkpoint), batch=args.batch, warmup_s=args.warmup,
                           threads=args.threads)
                rows.append(row)
                done.add(row_key(row))
                if args.json:
                    save_rows(args.json, rows)
                print(json.dumps({key: v for key, v in row.items() if key not in ("anytime_gain_mm", "batch_sizes", "machine")}),
                      flush=True)
        finally:
            dynamics.close()
    return rows


# -- the report -------------------------------------------------------------------------------------
def _mean(values) -> float:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else float("nan")


def _fmt(v: float, digits: int = 2) -> str:
    return "-" if v != v else f"{v:.{digits}f}"


def far_parts(rows: list[dict]) -> str:
    """"; far field X / Y": the observed and predicted gains' far-field parts, where rows have them."""
    far = [r for r in rows if "observed_far_mm" in r]
    if not far:
        return ""
    return f"; {_fmt(_mean(r['observed_far_mm'] for r in far))} / {_fmt(_mean(r['predicted_far_mm'] for r in far))}"


def report(rows: list[dict]) -> str:
    mppi = [r for r in rows if r["planner"] == "mppi"]
    heur = {r["task"]: r for r in rows if r["planner"] == "heuristic"}
    lines = ["| tasks | planner, budget | plans | improving | predicted gain, mean / median (mm) | observed gain, "
             "mean (mm, n; far field observed / predicted) | judged per plan | screened per plan | considered per plan | first improving (s), median |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def group(row: dict) -> str:  # relief tasks planned from the cubes apart from those planned from the heightmap
        return "relief-cubes" if row["task"].startswith("relief-cubes") else row["bed"]

    for bed in ("bumpy", "sapien", "relief", "relief-cubes"):
        h = [r for r in heur.values() if group(r) == bed]
        if h:
            gain = [r["gain_mm"] for r in h]
            obs = [r["observed_gain_mm"] for r in h if "observed_gain_mm" in r]
            judged = f", the model's unclipped {_fmt(_mean(r['judged_gain_mm'] for r in h))}" if obs else ""
            lines.append(f"| {bed} | heuristic's candidate, judged by the model | {len(h)} | "
                         f"{sum(r['verdict'] == 'improves' for r in h)} | {_fmt(np.mean(gain))} / {_fmt(np.median(gain))} "
                         f"(its own model: {_fmt(_mean(r['own_gain_mm'] for r in h))}{judged}) | "
                         f"{_fmt(_mean(obs))} ({len(obs)}{far_parts(h)}) | 1 | 0 | 1 | - |")
        for key in sorted({(r["budget"], r["settings"]) for r in mppi if group(r) == bed}):
            sel = [r for r in mppi if group(r) == bed and (r["budget"], r["settings"]) == key]
            gain = [r["gain_mm"] for r in sel]
            obs = [r["observed_gain_mm"] for r in sel if "observed_gain_mm" in r]
            first = [r["first_improving_s"] for r in sel if r["first_improving_s"] is not None]
            label = f"MPPI {key[0]:g} s" + ("" if key[1] == "{}" else f" `{key[1]}`")
            lines.append(f"| {bed} | {label} | {len(sel)} | {sum(r['verdict'] == 'improves' for r in sel)} | "
                         f"{_fmt(np.mean(gain))} / {_fmt(np.median(gain))} | {_fmt(_mean(obs))} ({len(obs)}{far_parts(sel)}) | "
                         f"{_mean(r['judged'] for r in sel):.1f} | {_mean(r['screened'] for r in sel):.0f} | "
                         f"{_mean(r['judged'] + r['screened'] for r in sel):.0f} | "
                         f"{_fmt(float(np.median(first)) if first else float('nan'), 1)} |")
    lines += ["", *done_when(rows)]
    machines = sorted({r.get("machine", "?") for r in rows})
    loads = [r["load_average"] for r in rows if "load_average" in r]
    lines += ["", "machine: " + "; ".join(machines)
              + (f"; load average {min(loads):.1f}-{max(loads):.1f} at the rows' starts" if loads else "")]
    return "\n".join(lines)


def done_when(rows: list[dict], budget: float = DONE_BUDGET) -> list[str]:
    """Issue 32's done-when for the plan benchmark, over the MPPI plans at ``budget`` (default settings)."""
    heur = {r["task"]: r for r in rows if r["planner"] == "heuristic"}
    plans = [r for r in rows if r["planner"] == "mppi" and r["budget"] == budget and r["settings"] == "{}"]
    if not plans:
        return [f"done-when: no {budget:g} s plans with the default settings yet"]
    # tasks where the model judges the heuristic's candidate an improvement, each plan (seed) of them
    judged_good = {t for t, r in heur.items() if r["verdict"] == "improves"}
    on_those = [r for r in plans if r["task"] in judged_good]
    out = [f"done-when at {budget:g} s ({len(plans)} plans, {len({r['task'] for r in plans})} tasks):"]
    if on_those:
        share = np.mean([r["verdict"] == "improves" for r in on_those])
        ours, theirs = np.mean([r["gain_mm"] for r in on_those]), np.mean([heur[r["task"]]["gain_mm"] for r in on_those])
        out.append(f"* improving on >= {DONE_SHARE:.0%} of the {len(judged_good & {r['task'] for r in plans})} tasks where "
                   f"the model judges the heuristic's candidate an improvement: {share:.0%} "
                   f"-> {'holds' if share >= DONE_SHARE else 'does not hold'}")
        out.append(f"* mean predicted gain on them at least the heuristic candidate's: {ours:.2f} against {theirs:.2f} mm "
                   f"-> {'holds' if ours >= theirs else 'does not hold'}")
    else:
        out.append("* the model judges no heuristic candidate an improvement on these tasks: the first two "
                   "conditions cannot be tested")
    considered = np.array([r["judged"] + r["screened"] for r in plans])
    judged = np.array([r["judged"] for r in plans])
    for name, values, least in (("considered (screened + judged)", considered, DONE_CONSIDERED),
                                ("judged by the model", judged, DONE_JUDGED)):
        out.append(f"* >= {least} {name} per plan: mean {values.mean():.0f}, least {values.min()} "
                   f"-> {'holds' if values.min() >= least else ('holds on average only' if values.mean() >= least else 'does not hold')}")
    return out


# -- command line -----------------------------------------------------------------------------------
def budgets_list(text: str) -> list[float]:
    values = [float(v) for v in text.split(",") if v.strip()]
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive seconds separated by commas, got {text!r}")
    return values


def seeds_list(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def part(text: str) -> tuple[int, int]:
    k, _, n = text.partition("/")
    try:
        k, n = int(k), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N, e.g. 1/2, got {text!r}") from None
    if not 1 <= k <= n:
        raise argparse.ArgumentTypeError(f"expected 1 <= K <= N in K/N, got {text!r}")
    return k, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 2)[2])
    ap.add_argument("--tasks", type=int, default=20, help="bumpy-bed tasks (default 20: 5 of each kind)")
    ap.add_argument("--observe", type=int, default=0,
                    help="closed-loop SAPIEN tasks (hole, moat, trench in turn) whose plans are executed (default 0)")
    ap.add_argument("--relief", type=int, default=0,
                    help="SAPIEN relief-bed tasks planned from their heightmap, executed in SAPIEN (default 0)")
    ap.add_argument("--relief-from", choices=("heightmap", "cubes"), default="heightmap",
                    help="what the relief tasks are planned from: the bed's heightmap (default) or its cubes")
    ap.add_argument("--budgets", type=budgets_list, default=[5.0, 15.0, 60.0], help="seconds per plan (default 5,15,60)")
    ap.add_argument("--reference-budget", type=float, default=120.0, help="the long reference plan, s (0: none)")
    ap.add_argument("--seeds", type=seeds_list, default=[0], help="MPPI seeds per task and budget, e.g. 0-1 (default 0)")
    ap.add_argument("--batch", type=int, default=64, help="most paths per MPPI batch (lgbnd plan's default 64)")
    ap.add_argument("--warmup", type=float, default=3.0,
                    help="s of planning per task before the measured plans, so each starts with a step-cost estimate "
                    "as a served or closed-loop planner does (0: each dynamics starts cold, as one `lgbnd plan` call)")
    ap.add_argument("--settings", default="{}", help="plan_mppi options over the defaults, as a JSON object")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: one core per process)")
    ap.add_argument("--checkpoint", default=None, help="default: models/DEFAULT")
    ap.add_argument("--part", type=part, default=(1, 1), help="K/N: run every N-th task from the K-th (default 1/1)")
    ap.add_argument("--json", type=Path, help="rows are appended here as they finish; rows already there are skipped")
    ap.add_argument("--report", type=Path, nargs="+", help="merge these JSON files and print the table only")
    args = ap.parse_args()
    if args.report:
        rows = [r for path in args.report for r in load_rows(path)]
    else:
        rows = run(args)
    print(report(rows))


if __name__ == "__main__":
    main()
