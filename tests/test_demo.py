"""The demo's figure: labelled panels, one colour bar in mm, metres on the axes, the path clipped, the verdict."""

from types import SimpleNamespace

import numpy as np

from lgbnd.plan.picture import Panel, plan_figure, render_panels
from lgbnd_service.demo import hole_target, synthetic_bed


def _plan(verdict: str, poses: np.ndarray, predicted, score: float, now: float, candidate=None, rollout_s=None):
    return SimpleNamespace(verdict=verdict, improves=verdict == "improves", poses=poses, predicted=predicted,
                           score=score, current_score=now, time_s=3.0, candidate=candidate, rollout_s=rollout_s)


def _drag(x0: float, x1: float, y: float) -> np.ndarray:
    poses = np.zeros((11, 6))
    poses[:, 0] = np.linspace(x0, x1, 11)
    poses[:, 1] = y
    return poses


def test_a_plan_that_improves(tmp_path):
    bed = synthetic_bed()
    target, mask = hole_target(bed)
    after = bed.data.copy()
    after[6:10, 6:10] -= 0.01
    plan = _plan("improves", _drag(0.15, 0.25, 0.2), SimpleNamespace(data=after), 0.0061, 0.0085)
    fig = plan_figure(plan, bed.data, target, mask)
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    titles = [ax.get_title() for ax in panels]
    assert [t.splitlines()[0] for t in titles] == ["now", "target (scored cells dashed)", "predicted after the plan"]
    assert "L1 8.50 mm" in titles[0] and "L1 6.10 mm" in titles[2]
    assert all(ax.get_xlabel() == "x (m)" for ax in panels) and panels[0].get_ylabel() == "y (m)"
    colorbars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(colorbars) == 1 and colorbars[0].get_ylabel() == "height (mm)"
    lo, hi = panels[0].images[0].get_clim()  # one scale, in mm, for every panel
    assert all(ax.images[0].get_clim() == (lo, hi) for ax in panels)
    assert lo < 45 and hi > 50
    suptitle = fig._suptitle.get_text()
    assert "verdict: improves by 2.40 mm" in suptitle and "predicted 6.10 mm" in suptitle
    paths = [line for line in panels[2].get_lines() if len(line.get_xdata()) == 11]
    assert paths and paths[0].get_linestyle() == "-"
    fig.savefig(tmp_path / "demo.png")
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_rejected_plan_says_so_and_shows_what_was_rejected():
    bed = synthetic_bed()
    target, mask = hole_target(bed)
    rejected = SimpleNamespace(poses=_drag(0.1, 0.2, 0.1), predicted=SimpleNamespace(data=bed.data + 0.002), score=0.0091)
    plan = _plan("no_improvement", np.empty((0, 6)), SimpleNamespace(data=bed.data), 0.0085, 0.0085, rejected)
    fig = plan_figure(plan, bed.data, target, mask, bed.data, 0.0085, "SAPIEN")
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    titles = [ax.get_title().splitlines()[0] for ax in panels]
    assert titles == ["now", "target (scored cells dashed)", "best candidate, rejected", "observed (nothing executed)"]
    assert "no improving plan found in 3.0 s" in fig._suptitle.get_text()
    assert "observed 8.50 mm" in fig._suptitle.get_text()
    dashed = [line for line in panels[2].get_lines() if len(line.get_xdata()) == 11]
    assert dashed and dashed[0].get_linestyle() == "--"
    nothing = _plan("not_evaluated", np.empty((0, 6)), SimpleNamespace(data=bed.data), 0.0085, 0.0085, rollout_s=4.31)
    fig = plan_figure(nothing, bed.data, target, mask)
    assert "not evaluated" in fig._suptitle.get_text()
    assert "give a budget above 4.3 s" in fig._suptitle.get_text()  # what the worker measured one rollout needs
    assert fig.axes[2].texts and "nothing evaluated" in fig.axes[2].texts[0].get_text()


def test_a_path_that_leaves_the_grid_is_clipped_to_it():
    bed = synthetic_bed()  # 0 .. 0.4 m in x and y
    path = np.array([[-0.2, 0.1], [0.6, 0.3]])
    fig = render_panels([Panel("now", bed.data, True)], bed, path_xy=path)
    ax = fig.axes[0]
    assert ax.get_xlim() == (0.0, 0.4) and ax.get_ylim() == (0.0, 0.4)
    line = ax.get_lines()[0]
    assert line.get_clip_on() and ax.images[0].get_extent() == [0.0, 0.4, 0.0, 0.4]


def test_bad_demo_options_are_one_line_before_any_work(capsys, monkeypatch):
    """`lgbnd demo --budget 0` / `--out /nonexistent/d.png` (and `python -m lgbnd_service.demo`): one line, exit 2,
    and the service never starts (it used to start, plan, then fail with pydantic's lines or at the end)."""
    import pytest

    import lgbnd_service.server
    from lgbnd.cli import main
    from lgbnd_service.demo import main as demo_main

    def no_service(*args, **kwargs):
        raise AssertionError("the service started before the options were checked")

    monkeypatch.setattr(lgbnd_service.server, "running_server", no_service)
    cases = ((["--budget", "0"], "--budget"), (["--budget", "nan"], "--budget"),
             (["--out", "/nonexistent/d.png"], "--out"))
    for argv, option in cases:
        for entry in (lambda a: main(["demo", *a]), demo_main):
            with pytest.raises(SystemExit) as refused:
                entry(argv)
            err = capsys.readouterr().err.strip().splitlines()
            assert refused.value.code == 2 and len(err) == 1 and option in err[0], (argv, err)


def test_a_plan_of_the_core_planners_is_drawn_as_the_demo_draws_one():
    """lgbnd.plan.picture takes a PlanDecision as it takes the SDK's Plan: an identical target leaves nothing
    to improve, so the heuristic's best candidate is drawn rejected, its path dashed; the title is its verdict."""
    from lgbnd.plan import as_store, current_heightmap
    from lgbnd.plan.heuristic import plan_heuristic

    bed = synthetic_bed()
    store = as_store(bed, 0.05, 3e5)
    result = plan_heuristic(store, bed, reference=bed)  # the store scores as the heightmap it was filled from
    assert result.verdict == "no_improvement" and result.candidate is not None
    fig = plan_figure(result, current_heightmap(store, bed.grid), bed)
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert [ax.get_title().splitlines()[0] for ax in panels] == ["now", "target", "best candidate, rejected"]
    steps = len(result.candidate.poses)
    dashed = [line for line in panels[2].get_lines() if len(line.get_xdata()) == steps]
    assert dashed and dashed[0].get_linestyle() == "--"
    assert "no improving plan found" in fig._suptitle.get_text()


def test_the_sapien_scene_is_set_up_as_the_hole_task(tmp_path):
    """`lgbnd demo --executor sapien` builds its scene from the closed-loop task's helpers (it failed on an import
    that no longer existed); a bed of 200 cubes settles in a fraction of a second."""
    import pytest

    pytest.importorskip("sapien")
    from lgbnd_service.demo import sapien_scene

    sim, first, target, mask, box, tool_box = sapien_scene(2_000_000, n_cubes=200)
    assert len(first) == 200 and mask.shape == target.shape and 0 < mask.sum() < mask.size
    half = sim.half_side
    assert all(abs(v) < half for v in box) and tool_box == box  # the scoop stays inside the walls
    assert np.nanmax(target.data) - np.nanmin(target.data) == pytest.approx(0.03, abs=1e-6)  # the 3 cm hole
