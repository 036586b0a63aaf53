"""Planning fidelity (``lgbnd eval fidelity``): does a plan gain in SAPIEN what the model predicts it gains?

A *decision* is a state planning creates: a closed-loop bed (``lgbnd eval plan``'s task and trial,
rebuilt from its seed), the trajectories the heuristic executed on it before (their tool poses,
replayed in SAPIEN: a bed and its motions replay bit-identically) and the task's target. The
decisions come from the heuristic's closed loop, which uses no model, so every model is judged on
the same states, digging into its own cuts included (:func:`make_decisions`; saved as JSON).

At each decision the candidates are MPPI's best trajectory with the model under test (a fixed
number of iterations and batch size, seeded, so no time budget decides what is evaluated), the
heuristic's best, and ``random`` trajectories drawn uniformly over the family's whole range. Each
is predicted by the model and executed ``repeats`` times in SAPIEN from the saved state (the
simulator itself scatters). :func:`summarise` reports the Pearson correlation and the mean bias of
predicted against simulated gain, the sign agreement where the simulated gain is larger than
:data:`CLEAR_GAIN`, and both inside and outside the box of motions generator 1 samples (what
v1-v3 were trained on).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lgbnd.learn.closed_loop import TrialSettings, bed_surface, task_mask, task_target, trial_bed, workspaces
from lgbnd.model.dynamics import LGBND
from lgbnd.plan import EXCESS_SHARE, ModelDynamics, ParamSpace, Scorer, motion_ranges, plan_mppi, tool_path
from lgbnd.plan.heuristic import plan_heuristic
from lgbnd.plan.scene import STATE_FAMILY, carried_particles
from lgbnd.sim.episode import generator_motions
from lgbnd_types import FAMILIES, TrajectoryParams

CLEAR_GAIN = 0.5  # mm: a simulated gain at least this large (either sign) is one whose sign a model must get right
FORMAT = "lgbnd-fidelity-decisions/1"


@dataclass
class Decision:
    """A state to plan from: the bed of ``task``'s trial ``trial`` after the motions ``prefix`` (each
    ``{"family", "params", "poses"}``, executed in order from the bed as built)."""

    task: str
    trial: int
    prefix: list[dict] = field(default_factory=list)


@dataclass
class FidelitySettings:
    mppi_iterations: int = 3
    batch: int = 8
    random: int = 4  # uniform full-range trajectories per decision
    repeats: int = 2  # SAPIEN executions of each candidate from the saved state
    motions: str = "trained"  # MPPI's search box
    seed: int = 0


def _scene(decision: Decision, settings: TrialSettings, history: int):
    """The decision's bed with its prefix replayed: (executor, target, mask, workspaces, scorer)."""
    ex = trial_bed(settings.seed + decision.trial, settings, history)
    target = task_target(decision.task, bed_surface(ex), ex.half_side)
    mask = task_mask(target)
    scorer = Scorer.of(target, mask, ex.observe().terrain)  # as the task loop scores: floor of the first terrain
    for motion in decision.prefix:
        ex.execute(np.asarray(motion["poses"], np.float64), motion["family"])
    return ex, target, mask, workspaces(ex, target), scorer


def _measure(scorer: Scorer, obs, scoop) -> tuple:
    """(store, state, carried, L1 now) of an observation."""
    store, state = obs.terrain, "holding" if obs.holding else "empty"
    carried = carried_particles(store, state, obs.tool_pose, scoop)
    return store, state, carried, scorer.now(store, carried)[1]


def make_decisions(tasks: list[str], trials: int, trajectories: int, settings: TrialSettings, scoop,
                   progress: bool = True) -> list[Decision]:
    """The states of the heuristic's closed loop: before each of its first ``trajectories`` decisions,
    for ``trials`` beds of each task (no model involved)."""
    out = []
    for task in tasks:
        for trial in tqdm(range(trials), desc=f"decisions ({task})", unit="trial", disable=not progress):
            decision = Decision(task, trial)
            ex, target, mask, spaces, scorer = _scene(decision, settings, 3)
            for _ in range(trajectories):
                out.append(Decision(task, trial, list(decision.prefix)))
                store, state, _, _ = _measure(scorer, ex.observe(), scoop)
                plan = plan_heuristic(store, target, mask=mask, state=state, tool_pose=ex.observe().tool_pose,
                                      workspace=spaces[state], scoop=scoop, empty_height=scorer.empty_height)
                if not plan.improves:
                    break
                ex.execute(plan.poses, plan.family, plan.params)
                decision.prefix.append({"family": plan.family, "params": plan.params.as_dict(),
                                        "poses": plan.poses.tolist()})
    return out


def save_decisions(decisions: list[Decision], path: Path, settings: TrialSettings) -> None:
    path.write_text(json.dumps({"format": FORMAT, "beds": {"seed": settings.seed, "cubes": settings.cubes},
                                "decisions": [asdict(d) for d in decisions]}))


def load_decisions(path: Path) -> tuple[list[Decision], TrialSettings]:
    data = json.loads(Path(path).read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: not a decisions file (format {data.get('format')!r}, expected {FORMAT!r})")
    settings = TrialSettings(seed=int(data["beds"]["seed"]), cubes=int(data["beds"]["cubes"]))
    return [Decision(**d) for d in data["decisions"]], settings


def in_box(family: str, values, box: dict | None) -> bool:
    """Whether a trajectory's parameters lie inside ``box`` (family -> name -> (low, high))."""
    limits = (box or {}).get(family, {})
    names = [s.name for s in FAMILIES[family]]
    return all(limits[n][0] - 1e-9 <= v <= limits[n][1] + 1e-9 for n, v in zip(names, values) if n in limits)


def evaluate(model: LGBND, decisions: list[Decision], trial_settings: TrialSettings, settings: FidelitySettings,
             progress: bool = True, done: list[dict] | None = None, after_each=None) -> list[dict]:
    """One row per candidate: where it came from, its parameters, the predicted and the simulated gains (mm).

    ``done`` (the rows of an interrupted run with the same settings) are kept and their decisions not
    judged again; ``after_each(rows)`` is called after every decision (to save them as they come)."""
    dyn = ModelDynamics(model)
    old_box = generator_motions(1)
    rows = list(done or [])
    finished = {row["index"] for row in rows}
    for k, decision in enumerate(tqdm(decisions, desc="fidelity", unit="decision", disable=not progress)):
        if k in finished:
            continue
        ex, target, mask, spaces, scorer = _scene(decision, trial_settings, model.history)
        obs = ex.observe()
        store, state, carried, now = _measure(scorer, obs, model.scoop)
        family, ws = STATE_FAMILY[state], spaces[state]
        seed = settings.seed * 100_000 + k
        mppi = plan_mppi(dyn, store, target, mask=mask, state=state, tool_pose=obs.tool_pose, workspace=ws,
                         budget=None, iterations=settings.mppi_iterations, batch_size=settings.batch, seed=seed,
                         empty_height=scorer.empty_height, excess_share=EXCESS_SHARE,
                         param_ranges=motion_ranges(settings.motions, model.trained_motions))
        heur = plan_heuristic(store, target, mask=mask, state=state, tool_pose=obs.tool_pose, workspace=ws,
                              scoop=model.scoop, empty_height=scorer.empty_height)
        cands: list[tuple[str, TrajectoryParams]] = []
        for source, plan in (("mppi", mppi), ("heuristic", heur)):
            best = plan.params if plan.params is not None else (plan.candidate.params if plan.candidate else None)
            if best is not None:
                cands.append((source, best))
        space, rng = ParamSpace(family, ws), np.random.default_rng([settings.seed, k])
        drawn = 0
        while drawn < settings.random * 20 and sum(s == "random" for s, _ in cands) < settings.random:
            drawn += 1
            params = space.to_params(rng.uniform(0.0, 1.0, space.dim))
            if ws.admits(tool_path(store, params, scorer.empty_height, carried), model.scoop):
                cands.append(("random", params))
        paths = [tool_path(store, p, scorer.empty_height, carried) for _, p in cands]
        pred = dyn.predict(store, paths, scorer.grid, carried=carried)
        predicted = (now - scorer.l1(pred.heightmaps)) * 1000
        snapshot = ex.snapshot()
        for (source, params), path, gain in zip(cands, paths, predicted):
            observed = []
            for _ in range(settings.repeats):
                ex.restore(snapshot)
                after = ex.execute(path, family, params)
                observed.append((now - _measure(scorer, after, model.scoop)[3]) * 1000)
            rows.append({"index": k, "task": decision.task, "trial": decision.trial, "decision": len(decision.prefix),
                         "family": family, "source": source, "params": list(params.values),
                         "inside_generator_1": in_box(family, params.values, old_box),
                         "predicted_gain_mm": float(gain), "observed_gains_mm": observed,
                         "observed_gain_mm": float(np.mean(observed))})
        if after_each is not None:
            after_each(rows)
    return rows


def _stats(rows: list[dict]) -> dict:
    p = np.array([r["predicted_gain_mm"] for r in rows])
    o = np.array([r["observed_gain_mm"] for r in rows])
    clear = np.abs(o) > CLEAR_GAIN
    return {"candidates": len(rows),
            "pearson": float(np.corrcoef(p, o)[0, 1]) if len(rows) > 2 and p.std() > 0 and o.std() > 0 else None,
            "mean_bias_mm": float((p - o).mean()) if rows else None,
            "mean_abs_error_mm": float(np.abs(p - o).mean()) if rows else None,
            "clear": int(clear.sum()),
            "sign_agreement": float((np.sign(p[clear]) == np.sign(o[clear])).mean()) if clear.any() else None,
            "predicted_mean_mm": float(p.mean()) if rows else None, "observed_mean_mm": float(o.mean()) if rows else None}


def summarise(rows: list[dict]) -> dict:
    """Fidelity over all candidates, by source and inside / outside generator 1's box; the simulator's own
    scatter (the same candidate executed twice from the same state)."""
    out = {"all": _stats(rows)}
    for source in ("mppi", "heuristic", "random"):
        out[source] = _stats([r for r in rows if r["source"] == source])
    for inside in (True, False):
        out["inside generator 1's box" if inside else "outside generator 1's box"] = _stats(
            [r for r in rows if r["inside_generator_1"] == inside])
    pairs = np.array([r["observed_gains_mm"][:2] for r in rows if len(r["observed_gains_mm"]) >= 2])
    out["simulator_std_mm"] = float((pairs[:, 0] - pairs[:, 1]).std() / np.sqrt(2)) if len(pairs) > 1 else None
    out["choice"] = choices(rows)
    return out


def choices(rows: list[dict]) -> dict | None:
    """What the model's ranking is worth to a planner: at each decision, the simulated gain of the candidate
    the model predicts best, against the best candidate by simulation (the choice an oracle with SAPIEN as
    the dynamics makes among the same candidates) and the heuristic's. The gap to the oracle is the model's
    share of the planning gap; the oracle's own gain is what these candidates can reach at all."""
    by_decision: dict[int, list[dict]] = {}
    for r in rows:
        by_decision.setdefault(r["index"], []).append(r)
    picked, oracle, heuristic, hits = [], [], [], 0
    for group in by_decision.values():
        model_pick = max(group, key=lambda r: r["predicted_gain_mm"])
        best = max(group, key=lambda r: r["observed_gain_mm"])
        picked.append(model_pick["observed_gain_mm"])
        oracle.append(best["observed_gain_mm"])
        heuristic += [r["observed_gain_mm"] for r in group if r["source"] == "heuristic"]
        hits += model_pick is best
    if not picked:
        return None
    return {"decisions": len(picked), "model_pick_mm": float(np.mean(picked)), "oracle_pick_mm": float(np.mean(oracle)),
            "heuristic_mm": float(np.mean(heuristic)) if heuristic else None,
            "model_picks_oracle": hits / len(picked)}


def table(summary: dict) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = ["| candidates | n | Pearson | mean bias, predicted - simulated (mm) | mean abs error (mm) | "
             f"sign agreement (simulated abs gain > {CLEAR_GAIN} mm) | predicted / simulated gain, mean (mm) |",
             "|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        if not isinstance(s, dict) or not s.get("candidates"):
            continue
        lines.append(f"| {name} | {s['candidates']} | {f(s['pearson'], '.2f')} | {f(s['mean_bias_mm'], '+.2f')} | "
                     f"{f(s['mean_abs_error_mm'], '.2f')} | {f(s['sign_agreement'], '.0%')} of {s['clear']} | "
                     f"{f(s['predicted_mean_mm'], '+.2f')} / {f(s['observed_mean_mm'], '+.2f')} |")
    lines.append(f"\nthe simulator's own scatter: {f(summary.get('simulator_std_mm'), '.2f')} mm std per execution")
    c = summary.get("choice")
    if c:
        lines.append(f"simulated gain of the candidate chosen, mean over {c['decisions']} decisions: by the model "
                     f"{c['model_pick_mm']:+.2f} mm, by SAPIEN (oracle) {c['oracle_pick_mm']:+.2f} mm, the heuristic's "
                     f"{f(c['heuristic_mm'], '+.2f')} mm; the model picks the oracle's candidate at "
                     f"{c['model_picks_oracle']:.0%} of them")
    return "\n".join(lines)
