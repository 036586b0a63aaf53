"""Demo: start the service, plan a hole through the SDK, execute it, print the verdict, write a PNG.

``python -m lgbnd_service.demo`` or ``lgbnd demo`` (``--out demo_plan.png``). By default
(``--executor none``) the terrain is a synthetic heightmap, the target a bowl dug in its
middle, and nothing is executed. With ``--executor sapien`` the terrain is a settled bed
of cubes in the SAPIEN simulator, the target a 3 cm deep round hole (the closed-loop
evaluation's hole task), and the plan is executed in the simulator.

It prints the verdict ("improves by X mm" or "no improving plan found in S s"). The PNG
(:func:`lgbnd.plan.picture.plan_figure`, as ``lgbnd plan --out`` draws it) shows labelled
panels, heights in mm on one colour bar, metres on the axes: the terrain now, the target
(scored cells outlined), the terrain the planner predicts after its plan and, with SAPIEN,
the terrain observed after executing it; the planned tool path (tip) is drawn in red,
clipped to the grid. The title gives the predicted (and observed) L1.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from lgbnd.plan.picture import plan_figure, verdict_sentence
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


def sapien_scene(seed: int, n_cubes: int = 3200):
    """The SAPIEN demo's scene, as the closed-loop evaluation's hole task sets it up: the settled flat bed
    (``SimExecutor``), its first terrain (a ``TerrainStore``), the hole target on the bed's surface, its
    scored cells, the scoop's workspace box and tool box."""
    from lgbnd.learn.closed_loop import bed_surface, task_mask, task_target, workspaces
    from lgbnd.sim.executor import SimExecutor, flat_bed_config

    sim = SimExecutor(seed, flat_bed_config(n_cubes=n_cubes))
    target = task_target("hole", bed_surface(sim), sim.half_side)
    ws = workspaces(sim, target)["empty"]
    return sim, sim.observe().terrain, target, task_mask(target), (ws.x_min, ws.x_max, ws.y_min, ws.y_max), ws.tool_box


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
        print("settling a bed of cubes in SAPIEN ...", flush=True)
        sim, first, target, mask, box, tool_box = sapien_scene(args.seed)
        terrain = ParticleCloud(first.positions.astype(np.float32))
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
            fig = plan_figure(plan, now, target, mask, after, observed, "SAPIEN" if sim is not None else None)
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
