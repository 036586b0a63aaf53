"""The picture of a plan: labelled heightmap panels on one colour bar, the tool path, the verdict as title.

One drawing for ``lgbnd plan --out`` and ``lgbnd demo`` (which plans through the service): the
terrain now, the target (scored cells outlined), the terrain the planner predicts after its plan
(or, when it rejected its best candidate, that candidate with its path dashed) and, where the plan
was executed, the terrain observed after it. Heights in mm on one colour bar, metres on the axes,
the tool tip's path in red, clipped to the grid. Needs only matplotlib (imported when drawing).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from lgbnd.plan.result import verdict_line
from lgbnd_types import Heightmap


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


def plan_figure(plan, now: np.ndarray, target: Heightmap, mask: np.ndarray | None = None, after: np.ndarray | None = None,
                observed_l1: float | None = None, executor: str | None = None):
    """The figure of a plan (an ``lgbnd.plan.PlanDecision`` or an ``lgbnd_client.Plan``): the terrain ``now``
    (heights on the target's grid), the target, what the plan is predicted to leave (or its best rejected
    candidate, its path dashed; or a note that nothing was evaluated), and with ``executor`` (who executed
    it, e.g. "SAPIEN") the terrain ``after`` observed, scoring ``observed_l1``. The title is the verdict."""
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
    panels = [Panel(f"now\nL1 {plan.current_score * 1e3:.2f} mm", now, True),
              Panel("target" if mask is None else "target (scored cells dashed)", target.data), predicted]
    if executor is not None:
        label = f"observed after executing ({executor})" if plan.improves else "observed (nothing executed)"
        panels.append(Panel(f"{label}\nL1 {observed_l1 * 1e3:.2f} mm", after, plan.improves))
    observed = "" if observed_l1 is None else f", observed {observed_l1 * 1e3:.2f} mm"
    title = (f"{verdict_sentence(plan)}\nL1 to target: now {plan.current_score * 1e3:.2f} mm, predicted "
             f"{plan.score * 1e3:.2f} mm{observed}")
    return render_panels(panels, target, path_xy=path, path_label=path_label, path_style=path_style, mask=mask,
                         title=title)


def verdict_sentence(plan) -> str:
    """The verdict of a plan (``PlanDecision`` or ``lgbnd_client.Plan``) in words (:func:`verdict_line`)."""
    seconds = plan.time_s if hasattr(plan, "time_s") else plan.elapsed  # the SDK's name / the core's
    c = plan.candidate
    return verdict_line(plan.verdict, plan.current_score, plan.score, seconds, None if c is None else c.score,
                        getattr(plan, "family", None), plan.rollout_s)
