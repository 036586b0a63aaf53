"""Demo: start the service, plan a hole through the SDK, execute it, print the verdict, write a PNG.

``python -m lgbnd_service.demo`` or ``lgbnd demo`` (``--out demo_plan.png``). By default
(``--executor none``) the terrain is a synthetic heightmap, the target a bowl dug in its
middle, and nothing is executed. With ``--executor sapien`` the terrain is a settled bed
of cubes in the SAPIEN simulator, the target a 3 cm deep round hole (the closed-loop
evaluation's hole task), and the plan is executed in the simulator.

It prints the verdict ("improves by X mm" or "no improving plan found in S s"). The PNG
shows labelled panels, heights in mm on one colour bar, metres on the axes: the terrain
now, the target (scored cells outlined), the terrain the planner predicts after its plan
and, with SAPIEN, the terrain observed after executing it; the planned tool path (tip)
is drawn in red, clipped to the grid. The title gives the predicted (and observed) L1.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from lgbnd_types import Heightmap


def synthetic_bed(n: int = 16, res: float = 0.025, seed: int = 0) -> Heightmap:
    """A gently undulating n x n bed, about 5 cm high."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0, np.pi, n)
    data = 0.05 + 0.006 * np.sin(2 * x)[None] * np.cos(x)[:, None] + rng.uniform(0, 0.001, (n, n))
    return Heightmap(data.astype(np.float32), res, (0.0, 0.0))


def hole_target(bed: Heightmap, radius: float = 0.07, depth: float = 0.03) -> tuple[Heightmap, np.ndarray]:
    """The bed with a bowl dug in its middle, and the mask of the cells that matter (the bowl + a rim)."""
    xs, ys = bed.cell_centers()
    x0, x1, y0, y1 = bed.extent
    r = np.hypot(xs[None, :] - (x0 + x1) / 2, ys[:, None] - (y0 + y1) / 2)
    bowl = np.clip(1 - (r / radius) ** 2, 0, None) * depth
    mask = r <= radius * 1.3
    return Heightmap((bed.data - bowl).astype(np.float32), bed.resolution, bed.origin, bed.frame_id), mask


@dataclass
class Panel:
    """One picture of the figure: a heightmap (m) on the target grid, or None with a note."""

    label: str
    data: np.ndarray | None
    show_path: bool = False
    note: str = ""


def render_panels(panels: Sequence[Panel], grid: Heightmap, *, path_xy: np.ndarray | None = None,
                  path_label: str = "planned tool path (tip)", path_style: str = "-", mask: np.ndarray | None = None,
                  title: str = ""):
    """A matplotlib Figure: one labelled panel per heightmap, heights in mm on one shared colour bar.

    Axes are world x / y in metres (+y up) over ``grid``'s extent; NaN cells (no material /
    don't care) are grey. ``path_xy`` (N, 2), the tool tip's x-y, is drawn on the panels
    that ask for it, clipped to the grid. ``mask`` (the scored cells) is outlined on the
    panels without a path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    known = [p.data[np.isfinite(p.data)] for p in panels if p.data is not None and np.isfinite(p.data).any()]
    vals = np.concatenate(known) * 1e3 if known else np.zeros(1)
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 0.5, hi + 0.5
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    x0, x1, y0, y1 = grid.extent
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels) + 1.2, 3.9), squeeze=False,
                             constrained_layout=True)
    image = None
    for ax, panel in zip(axes[0], panels):
        ax.set_title(panel.label, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
        if panel.data is None:
            ax.text(0.5, 0.5, panel.note or "n/a", ha="center", va="center", transform=ax.transAxes, wrap=True)
        else:
            image = ax.imshow(np.ma.masked_invalid(panel.data * 1e3), origin="lower", extent=(x0, x1, y0, y1),
                              cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
        if panel.show_path and path_xy is not None and len(path_xy):
            ax.plot(path_xy[:, 0], path_xy[:, 1], path_style, color="red", lw=2, label=path_label)
            ax.plot(path_xy[:1, 0], path_xy[:1, 1], "o", color="red", ms=5)  # the entry point
        elif mask is not None and panel.data is not None:
            ax.contour(np.asarray(mask, float), levels=[0.5], colors="white", linewidths=1, linestyles="--",
                       extent=(x0, x1, y0, y1), origin="lower")
        ax.set_xlim(x0, x1)  # the path is clipped to the grid
        ax.set_ylim(y0, y1)
    axes[0][0].set_ylabel("y (m)")
    if any(p.show_path for p in panels) and path_xy is not None and len(path_xy):
        axes[0][0].legend(loc="upper left", fontsize=7, framealpha=0.8)
    if image is not None:
        fig.colorbar(image, ax=list(axes[0]), label="height (mm)", shrink=0.85)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plan_figure(plan, now: np.ndarray, target: Heightmap, mask: np.ndarray | None, after: np.ndarray | None,
                observed_l1: float | None, executor: str):
    """The demo's figure for a plan (an ``lgbnd_client.Plan``): panels, path and title from its verdict."""
    path_style, path_label, path = "-", "planned tool path (tip)", plan.poses[:, :2]
    if plan.verdict == "improves":
        predicted = Panel(f"predicted after the plan\nL1 {plan.score * 1e3:.2f} mm", plan.predicted.data, True)
    elif plan.candidate is not None:
        c = plan.candidate
        path_style, path_label, path = "--", "rejected candidate (not executed)", c.poses[:, :2]
        data = None if c.predicted is None else c.predicted.data
        predicted = Panel(f"best candidate, rejected\nL1 {c.score * 1e3:.2f} mm", data, True)
    else:
        predicted = Panel("predicted", None, note="nothing evaluated\nwithin the budget")
    panels = [Panel(f"now\nL1 {plan.current_score * 1e3:.2f} mm", now, True), Panel("target (scored cells dashed)", target.data),
              predicted]
    if executor == "sapien":
        label = "observed after executing (SAPIEN)" if plan.improves else "observed (nothing executed)"
        panels.append(Panel(f"{label}\nL1 {observed_l1 * 1e3:.2f} mm", after, plan.improves))
    observed = "" if observed_l1 is None else f", observed {observed_l1 * 1e3:.2f} mm"
    title = (f"{verdict_sentence(plan)}\nL1 to target: now {plan.current_score * 1e3:.2f} mm, predicted "
             f"{plan.score * 1e3:.2f} mm{observed}")
    return render_panels(panels, target, path_xy=path, path_label=path_label, path_style=path_style, mask=mask,
                         title=title)


def verdict_sentence(plan) -> str:
    """The verdict of an ``lgbnd_client.Plan``, in words (see ``lgbnd.plan.verdict_line``)."""
    from lgbnd.plan import verdict_line

    c = plan.candidate
    return verdict_line(plan.verdict, plan.current_score, plan.score, plan.time_s, None if c is None else c.score,
                        rollout_s=plan.rollout_s)


def _sapien_available() -> bool:
    try:
        import sapien  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means: not available
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    """``python -m lgbnd_service.demo``: the options of ``lgbnd demo`` (one-line errors, exit 2), then :func:`run_demo`."""
    from lgbnd.cli.options import Parser
    from lgbnd_service.commands.serve import demo_options

    ap = Parser(prog="lgbnd demo", description=__doc__.splitlines()[0])
    demo_options(ap)
    return run_demo(ap.parse_args(argv))


def run_demo(args: argparse.Namespace) -> int:
    """The demo for parsed options (``demo_options``: out, budget, batch_size, executor, seed, url)."""
    executor = args.executor or "none"
    if executor == "sapien" and not _sapien_available():
        print("lgbnd demo: error: --executor sapien needs SAPIEN (pip install '.[sim]')", file=sys.stderr)
        return 2

    from lgbnd_client import Client
    from lgbnd_types import ParticleCloud

    if executor == "sapien":
        from lgbnd.learn.closed_loop import _surface, task_mask, task_target, workspaces
        from lgbnd.sim.executor import SimExecutor, flat_bed_config

        print("settling a bed of cubes in SAPIEN ...", flush=True)
        sim = SimExecutor(args.seed, flat_bed_config(n_cubes=3200))
        target = task_target("hole", _surface(sim), sim.half_side)
        mask = task_mask(target)
        ws = workspaces(sim, target)["empty"]
        first = sim.observe().terrain
        terrain = ParticleCloud(first.positions.astype(np.float32))
        box, tool_box = (ws.x_min, ws.x_max, ws.y_min, ws.y_max), ws.tool_box
        what = (f"terrain: SAPIEN bed, {len(first)} cubes; target: a hole {100 * 0.03:.0f} cm deep; "
                f"{int(mask.sum())} scored cells (the +y strip is spoil)")
    else:
        sim = None
        bed = synthetic_bed()
        target, mask = hole_target(bed)
        terrain = bed
        box = tool_box = bed.extent  # the whole scoop stays on the bed
        what = (f"terrain: {bed.shape[1]}x{bed.shape[0]} heightmap at {bed.resolution * 100:g} cm; target: a bowl "
                f"{(bed.data - target.data).max() * 100:.1f} cm deep; {int(mask.sum())} scored cells")

    def run(url: str) -> int:
        from lgbnd.plan import Scorer, carried_particles
        from lgbnd.plan import as_store as store_of

        with Client(url, api_key=None) as c:
            models = c.models()
            print(f"service {url}: models {[m['name'] for m in models]} (default {c.ready()['model']})")
            print(what)
            t0 = time.perf_counter()
            plan = c.plan(terrain, target, mask, budget=args.budget, batch_size=args.batch_size, seed=0, workspace=box,
                          tool_box=tool_box)
            print(f"plan in {time.perf_counter() - t0:.2f} s round trip: {plan.rollouts} rollouts in {plan.iterations} "
                  f"iteration(s) (batches {plan.batch_sizes}), stopped by {plan.stopped_by}")
            shown = plan.params or (plan.candidate.params if plan.candidate else None)
            if shown is not None:
                print("trajectory:" if plan.params is not None else "best candidate (rejected, not executed):")
                for k, v in shown.as_dict().items():
                    print(f"  {k:<12} {v:9.4f}")
            now, after, observed = (terrain.data if sim is None else None), None, None
            if sim is not None:
                store = store_of(first)
                scorer = Scorer.of(target, mask, store)
                now = scorer.now(store)[0]
                if plan.params is not None:
                    print("executing the plan in SAPIEN ...", flush=True)
                    obs = sim.execute(plan.poses, plan.params.family)
                    done = store_of(obs.terrain)
                    state = "holding" if obs.holding else "empty"
                    after, observed = scorer.now(done, carried_particles(done, state, obs.tool_pose, sim.cfg.scoop))
                else:
                    after, observed = now, scorer.now(store)[1]
            print(verdict_sentence(plan))
            if observed is not None and plan.params is not None:
                print(f"observed L1 to target after executing in SAPIEN: {observed * 1e3:.2f} mm "
                      f"(predicted {plan.score * 1e3:.2f} mm, before {plan.current_score * 1e3:.2f} mm)")
            elif observed is not None:
                print(f"nothing executed: the L1 to target stays {observed * 1e3:.2f} mm")
            fig = plan_figure(plan, now, target, mask, after, observed, executor)
            fig.savefig(args.out, dpi=110)
            print(f"wrote {args.out}")
            return 0

    if args.url:
        return run(args.url)
    from lgbnd_service import Settings
    from lgbnd_service.server import running_server

    with running_server(Settings.from_env(embedded=True, max_plan_budget_s=max(60.0, args.budget))) as url:
        return run(url)


if __name__ == "__main__":
    sys.exit(main())
