"""bench/plan_quality.py: its task builders cut where they say and nowhere else, and the report judges the
done-when conditions from the rows (no model, no planning: fast)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.fixture(scope="module")
def pq():
    sys.path.insert(0, str(BENCH))
    try:
        import plan_quality

        yield plan_quality
    finally:
        sys.path.remove(str(BENCH))


def test_twenty_tasks_cover_every_kind_on_both_bed_sizes_each_with_its_own_seed(pq):
    specs = pq.task_specs(20, 3)
    bumpy = [s for s in specs if s.bed == "bumpy"]
    assert len(bumpy) == 20 and len(specs) == 23
    assert {(s.kind, s.side) for s in bumpy} == {(k, side) for k in pq.KINDS for side in pq.BED_SIDES}
    assert len({s.seed for s in bumpy}) == 20 and len({s.name for s in specs}) == 23
    assert [s.kind for s in specs if s.bed == "sapien"] == ["hole", "moat", "trench"]
    assert pq.task_specs(20, 3) == specs  # seeded: a resumed run sees the same tasks
    assert all(abs(c) <= pq.CENTRE_JITTER for s in bumpy for c in s.centre)


def test_trench_is_cut_3cm_deep_in_an_8cm_strip_and_nowhere_else(pq):
    from lgbnd.sim.beds import bumpy_bed

    bed = bumpy_bed(5, side=0.4, resolution=0.0125)
    centre, angle = (0.21, 0.19), math.pi / 2  # along y
    target = pq.trench_target(bed, centre, angle)
    diff = bed.data - target.data
    cut = diff > 0
    assert np.allclose(diff[cut], 0.03, atol=1e-6) and np.all(diff[~cut] == 0)
    xs, ys = bed.cell_centers()
    cols, rows = np.flatnonzero(cut.any(axis=0)), np.flatnonzero(cut.any(axis=1))
    # along y: 24 cm of cell centres; across (x): 8 cm
    assert ys[rows].max() - ys[rows].min() == pytest.approx(0.24 - 0.0125, abs=0.0125)
    assert xs[cols].max() - xs[cols].min() == pytest.approx(0.08 - 0.0125, abs=0.0125)
    assert np.all(np.abs(xs[cols] - centre[0]) <= 0.04) and np.all(np.abs(ys[rows] - centre[1]) <= 0.12)
    # a diagonal trench cuts about the same area
    diagonal = pq.trench_target(bed, centre, math.pi / 4)
    assert (bed.data > diagonal.data).sum() * 0.0125 ** 2 == pytest.approx(0.24 * 0.08, rel=0.15)


def test_levelling_sets_the_square_to_its_own_mean_and_leaves_the_rest(pq):
    from lgbnd.sim.beds import bumpy_bed

    bed = bumpy_bed(6, side=0.6, resolution=0.0125)
    centre = (0.32, 0.27)
    target = pq.levelling_target(bed, centre)
    region = pq.level_cells(bed, centre)
    assert region.sum() == round(2 * pq.LEVEL_HALF / 0.0125) ** 2  # the whole square, no more
    assert np.all(target.data[~region] == bed.data[~region])
    assert np.allclose(target.data[region], bed.data[region].mean(), atol=1e-6)
    # the bumps stand above and below the level: a real levelling task (material to cut and to fill)
    assert np.any(bed.data[region] > target.data[region] + 2e-3) and np.any(bed.data[region] < target.data[region] - 2e-3)


def test_each_bumpy_task_differs_from_its_bed_only_in_its_cut(pq):
    for spec in pq.task_specs(8):
        bed, target = pq.bumpy_task(spec)
        assert target.shape == bed.shape and target.extent == bed.extent
        changed = bed.data != target.data
        assert 0.01 < changed.mean() < 0.4, spec.name
        x0, x1, y0, y1 = bed.extent
        centre = ((x0 + x1) / 2 + spec.centre[0], (y0 + y1) / 2 + spec.centre[1])
        if spec.kind == "trench":
            assert np.array_equal(changed, pq.trench_cells(bed, centre, spec.angle))
        elif spec.kind == "levelling":
            assert np.array_equal(changed, pq.level_cells(bed, centre))
        else:  # a hole or a moat: within the moat's outer box around the task's centre
            xs, ys = bed.cell_centers()
            near = (np.abs(xs[None, :] - centre[0]) <= 0.1) & (np.abs(ys[:, None] - centre[1]) <= 0.1)
            assert not np.any(changed & ~near), spec.name
        if spec.kind != "levelling":  # digs only lower
            assert np.all(target.data <= bed.data)


def rows_for(pq, heuristic_improves: list[bool], mppi_gains: list[float], heuristic_gain=1.0, judged=15, screened=400):
    rows = []
    for i, (h, g) in enumerate(zip(heuristic_improves, mppi_gains)):
        rows.append({"task": f"t{i}", "bed": "bumpy", "planner": "heuristic", "budget": None, "seed": 0,
                     "settings": "{}", "verdict": "improves" if h else "no_improvement",
                     "gain_mm": heuristic_gain if h else 0.0, "own_gain_mm": 2.0})
        rows.append({"task": f"t{i}", "bed": "bumpy", "planner": "mppi", "budget": 15.0, "seed": 0, "settings": "{}",
                     "verdict": "improves" if g > 0 else "no_improvement", "gain_mm": g, "judged": judged,
                     "screened": screened, "first_improving_s": 3.0 if g > 0 else None})
    return rows


def test_done_when_counts_only_tasks_where_the_model_judges_the_heuristic_an_improvement(pq):
    # 10 tasks the heuristic improves by the model, MPPI improves 9 of them by more: both hold;
    # the task where the heuristic does not improve (and MPPI finds nothing) does not count
    rows = rows_for(pq, [True] * 10 + [False], [1.5] * 9 + [0.0, 0.0])
    text = "\n".join(pq.done_when(rows))
    assert "of the 10 tasks" in text and ": 90% -> holds" in text
    assert "1.35 against 1.00 mm -> holds" in text
    assert "considered (screened + judged) per plan: mean 415, least 415 -> holds" in text
    # 8 of 10: fails the share; fewer than 12 judged fails too
    rows = rows_for(pq, [True] * 10, [1.5] * 8 + [0.0, 0.0], judged=11, screened=100)
    text = "\n".join(pq.done_when(rows))
    assert ": 80% -> does not hold" in text and "judged by the model per plan: mean 11, least 11 -> does not hold" in text
    assert "considered (screened + judged) per plan: mean 111" in text
    assert "cannot be tested" in "\n".join(pq.done_when(rows_for(pq, [False, False], [1.0, 1.0])))


def test_a_resumed_run_skips_the_rows_it_has(pq, tmp_path):
    spec = pq.task_specs(1)[0]
    wanted = pq.wanted_rows(spec, [5.0, 15.0], [0, 1], {})
    assert len(wanted) == 1 + 4 and wanted[0][1] == "heuristic"
    path = tmp_path / "rows.json"
    done = [{"task": spec.name, "planner": "mppi", "budget": 5.0, "seed": 0, "settings": "{}"}]
    pq.save_rows(path, done)
    have = {pq.row_key(r) for r in pq.load_rows(path)}
    assert [w for w in wanted if w not in have] == [w for w in wanted if w[1:3] != ("mppi", 5.0) or w[3] != 0]


def test_anytime_curve_is_the_best_gain_so_far(pq):
    assert pq.cumulative_best_gain_mm([0.011, float("nan"), 0.009, 0.0095, 0.012], 0.010) == [0.0, 0.0, 1.0, 1.0, 1.0]


def test_relief_tasks_are_seeded_and_the_far_field_part_of_a_gain_sums_with_the_rest_to_the_whole(pq):
    """``--relief`` tasks (heightmap- or cube-planned, names apart) and the split of an L1 drop into the cells
    near the tool's path and the far field: the two parts add up to the Scorer's own drop."""
    from lgbnd.model.terrain import TerrainStore
    from lgbnd.plan import Scorer
    from lgbnd.sim.beds import bumpy_bed

    specs, cubes = pq.task_specs(0, 0, 4), pq.task_specs(0, 0, 4, "cubes")
    assert [s.kind for s in specs] == list(pq.KINDS) and all(s.bed == "relief" for s in specs)
    assert [s.name.replace("relief-", "relief-cubes-") for s in specs] == [s.name for s in cubes]
    bed = bumpy_bed(2, side=0.4, resolution=0.0125)
    _, target = pq.bumpy_task(specs[0], bed)
    scorer = Scorer.of(target, None, TerrainStore.from_heightmap(bed, 0.05, 2.5e5), reference=bed)
    before = bed.data.astype(np.float64)
    after = before.copy()
    after[10:14, 10:14] -= 0.02  # dug near the path
    after[0:3, 28:32] += 0.005  # disturbed far from it
    path = np.array([[0.15, 0.15, 0.05, 0, 0, 0], [0.17, 0.15, 0.05, 0, 0, 0]])
    far = pq.far_cells(scorer.grid, path)
    assert far[0, 31] and not far[12, 12]
    whole = float(scorer.l1(before) - scorer.l1(after))
    parts = pq.l1_change(scorer, before, after, far) + pq.l1_change(scorer, before, after, ~far)
    assert math.isclose(parts, whole, abs_tol=1e-9)
    assert pq.l1_change(scorer, before, after, far) < 0  # the far field's raise only costs
