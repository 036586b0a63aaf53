"""Closed-loop planning evaluation in SAPIEN, on a tiny bed."""

import json

import numpy as np
import pytest

from lgbnd.model.checkpoint import save_checkpoint
from lgbnd.cli import main
from lgbnd.model.dynamics import LGBND
from lgbnd.learn.closed_loop import TASK_Y, TrialSettings, merge_runs, run_trials, task_target


def test_task_targets_cut_the_right_shapes():
    hole = task_target("hole", 0.05, 0.2)
    moat = task_target("moat", 0.05, 0.2)
    assert np.isclose(hole.data.min(), 0.02) and np.isclose(hole.data.max(), 0.05)
    x, y = hole.cell_centers()
    centre = hole.data[np.argmin(np.abs(y - TASK_Y)), np.argmin(np.abs(x))]
    assert np.isclose(centre, 0.02)  # the hole is dug at the centre
    assert np.isclose(moat.data[np.argmin(np.abs(y - TASK_Y)), np.argmin(np.abs(x))], 0.05)  # the moat's island stays


def test_eval_plan_runs_both_planners_from_the_same_bed(tmp_path, capsys):
    import torch

    torch.manual_seed(0)
    ckpt = save_checkpoint(LGBND(), tmp_path / "m")
    code = main(["eval", "plan", "--checkpoint", str(ckpt), "--tasks", "hole", "--trials", "1", "--trajectories", "1",
                 "--budget", "0.3", "--batch-size", "2", "--cubes", "500", "--out", str(tmp_path / "out")])
    assert code == 0
    data = json.loads((tmp_path / "out" / "planning.json").read_text())
    curves = data["tasks"]["hole"]
    assert set(curves) == {"mppi", "heuristic"}
    # both planners start from the identical bed rebuilt from its seed
    assert curves["mppi"][0]["l1"][0] == curves["heuristic"][0]["l1"][0] > 0
    assert all(np.isfinite(c[0]["l1"]).all() and len(c[0]["l1"]) == 2 for c in curves.values())
    assert curves["mppi"][0]["plans"][0]["family"] == "pds"
    assert (tmp_path / "out" / "planning_l1.png").stat().st_size > 1000
    assert "hole" in capsys.readouterr().out


def test_trials_in_worker_processes_match_one_process(tmp_path):
    import torch

    torch.manual_seed(0)
    model = LGBND()
    ckpt = save_checkpoint(model, tmp_path / "m")
    settings = TrialSettings(trials=2, trajectories=2, cubes=500)
    one = run_trials(model, ["moat"], ["heuristic"], settings, progress=False)
    two = run_trials(model, ["moat"], ["heuristic"], settings, workers=2, checkpoint=str(ckpt), progress=False,
                     record=tmp_path / "rec")  # recording what runs changes nothing about it

    def untimed(results):  # planning seconds differ from run to run; everything else must not
        return [[{**p, "seconds": None} for p in t["plans"]] + t["l1"] for t in results["moat"]["heuristic"]]

    assert untimed(one) == untimed(two)
    first, second = one["moat"]["heuristic"]
    assert first["l1"][0] != second["l1"][0]  # each trial has its own bed
    assert [p["family"] for p in first["plans"]] == ["pds", "dump"]
    # the recording: every executed path of both trials, as training windows that training reads from the folder
    from lgbnd.sim.dataset import WindowReader, dataset_motions, dataset_plate_collision

    reader = WindowReader(tmp_path / "rec", history=3, include_flagged=True)
    episodes = [(meta, arrays) for meta, arrays in reader.episodes()]
    assert [m["family"] for m, _ in episodes] == ["pds", "dump"] * 2 and [m["mode"] for m, _ in episodes][1] == "dump"
    executed = [p for t in two["moat"]["heuristic"] for p in t["plans"]]
    assert all(len(a["tool_poses"]) == len(a["positions"]) > 3 for _, a in episodes) and len(executed) == 4
    assert episodes[0][0]["params"]["depth"] > 0 and len(reader) > 0
    assert dataset_plate_collision(tmp_path / "rec") is not None and dataset_motions(tmp_path / "rec") is None


def test_plan_summary_counts_executed_worse_and_correlation():
    from lgbnd.learn.closed_loop import plan_summary

    def plan(verdict, before, predicted):
        return {"verdict": verdict, "before_l1_mm": before, "predicted_l1_mm": predicted, "rollouts": 8,
                "iterations": 1, "seconds": 1.0, "family": "pds"}

    # observed L1 per trajectory: 10 -> 9 (gain 1), unchanged (not executed), 9 -> 9.8 (0.8 worse), 9.8 -> 8.8
    trials = [{"l1": [10.0, 9.0, 9.0, 9.8, 8.8],
               "plans": [plan("improves", 10, 9), plan("no_improvement", 9, 9.5), plan("improves", 9, 8.5),
                         plan("improves", 9.8, 8.6)]}]
    text = "\n".join(plan_summary("mppi", trials))
    assert "4 plans" in text and "3 executed (3 predicted to lower the L1, 0 dumps" in text and "1 not" in text
    assert "lowest observed gain -0.80 mm; 1 left the terrain more than 0.5 mm worse" in text
    # over the executed plans only: predicted gains 1, 0.5, 1.2 against observed 1, -0.8, 1
    assert "correlation 0.96" in text, text


def test_plan_summary_states_every_number_as_a_gain_when_all_plans_improve():
    """The summary printed "worst -1.92 mm" for plans that all lowered the L1 (the smallest gain, with the
    sign of a loss): every number in the line is a gain, + better."""
    from lgbnd.learn.closed_loop import plan_summary

    def plan(before, predicted):
        return {"verdict": "improves", "before_l1_mm": before, "predicted_l1_mm": predicted, "rollouts": 8,
                "iterations": 1, "seconds": 1.0, "family": "pds"}

    trials = [{"l1": [10.0, 7.5, 5.58], "plans": [plan(10.0, 8.0), plan(7.5, 5.0)]}]  # observed gains 2.5, 1.92
    text = "\n".join(plan_summary("mppi", trials))
    assert "observed +2.21 mm" in text and "lowest observed gain +1.92 mm" in text, text
    assert "0 left the terrain more than 0.5 mm worse" in text and "-1.92" not in text and "worst" not in text


def test_eval_plan_merges_an_earlier_run_of_the_same_trials(tmp_path, capsys):
    import torch

    torch.manual_seed(0)
    ckpt = save_checkpoint(LGBND(), tmp_path / "m")
    common = ["eval", "plan", "--checkpoint", str(ckpt), "--tasks", "hole", "--trials", "1", "--trajectories", "1",
              "--budget", "0.3", "--batch-size", "2", "--cubes", "500"]
    assert main(common + ["--planners", "heuristic", "--out", str(tmp_path / "h")]) == 0
    earlier = json.loads((tmp_path / "h" / "planning.json").read_text())
    assert earlier["settings"]["trials"] == 1 and set(earlier["tasks"]["hole"]) == {"heuristic"}
    assert main(common + ["--planners", "mppi", "--merge", str(tmp_path / "h" / "planning.json"),
                          "--out", str(tmp_path / "both")]) == 0
    both = json.loads((tmp_path / "both" / "planning.json").read_text())["tasks"]["hole"]
    assert set(both) == {"mppi", "heuristic"} and both["heuristic"] == earlier["tasks"]["hole"]["heuristic"]
    assert both["mppi"][0]["l1"][0] == both["heuristic"][0]["l1"][0]  # the same bed
    capsys.readouterr()
    # other trials (here another bed size) are refused before any planning, in one line
    assert main(common[:-1] + ["400", "--planners", "mppi", "--merge", str(tmp_path / "h" / "planning.json"),
                               "--out", str(tmp_path / "x")]) == 2
    assert "the earlier run played other trials: cubes 500 vs 400" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    # beds settled otherwise are other trials too; a run recorded before the setting existed settled as generator 1
    assert main(common + ["--planners", "mppi", "--bed-settle", "2", "--merge", str(tmp_path / "h" / "planning.json"),
                          "--out", str(tmp_path / "x")]) == 2
    assert "the earlier run played other trials: bed_settle 1 vs 2" in capsys.readouterr().err
    old = tmp_path / "old.json"
    old.write_text(json.dumps({**earlier, "settings": {k: v for k, v in earlier["settings"].items() if k != "bed_settle"}}))
    assert merge_runs({"hole": {}}, json.loads(old.read_text()), TrialSettings(trials=1, trajectories=1, cubes=500)) == \
        {"hole": earlier["tasks"]["hole"]}


def test_the_closed_loops_beds_settle_as_the_chosen_generator_settles():
    from lgbnd.sim.episode import SimConfig
    from lgbnd.sim.executor import flat_bed_config

    one, two = flat_bed_config(), flat_bed_config(2, n_cubes=500)
    assert (one.settle_wakes, one.settle_rounds) == (SimConfig().settle_wakes, SimConfig().settle_rounds) == (0, 1)
    assert (two.settle_wakes, two.settle_rounds, two.n_cubes) == (6, 4, 500)
    assert one.amplitude_range == two.amplitude_range == (0.0, 0.0)
    assert two.generator == one.generator == 1  # only the settle changes
    with pytest.raises(ValueError, match="bed settle must be generator 1's or 2's"):
        TrialSettings(bed_settle=3)


def test_eval_fidelity_judges_candidates_on_replayed_heuristic_states(tmp_path, capsys):
    """`lgbnd eval fidelity` makes its decisions from the heuristic's closed loop (no model), replays them
    bit-identically from the saved prefix, and sets each candidate's predicted gain next to SAPIEN's."""
    import torch

    from lgbnd.learn.closed_loop import TrialSettings
    from lgbnd.learn.fidelity import _scene, load_decisions

    torch.manual_seed(0)
    ckpt = save_checkpoint(LGBND(), tmp_path / "m")
    args = ["eval", "fidelity", "--checkpoint", str(ckpt), "--tasks", "hole", "--trials", "1", "--trajectories", "2",
            "--iterations", "1", "--batch-size", "2", "--random", "1", "--repeats", "2", "--cubes", "500",
            "--out", str(tmp_path / "a")]
    assert main(args) == 0
    decisions, beds = load_decisions(tmp_path / "a" / "decisions.json")
    assert [len(d.prefix) for d in decisions] == [0, 1] and beds.cubes == 500
    data = json.loads((tmp_path / "a" / "fidelity.json").read_text())
    rows = data["rows"]
    assert {r["source"] for r in rows} == {"mppi", "heuristic", "random"} and {r["decision"] for r in rows} == {0, 1}
    assert all(len(r["observed_gains_mm"]) == 2 and np.isfinite(r["predicted_gain_mm"]) for r in rows)
    assert data["summary"]["all"]["candidates"] == len(rows) and "Pearson" in capsys.readouterr().out
    # at each decision the model's pick is one of its candidates, and SAPIEN's best bounds it from above
    choice = data["summary"]["choice"]
    assert choice["decisions"] == 2 and choice["model_pick_mm"] <= choice["oracle_pick_mm"]
    best = [max(r["observed_gain_mm"] for r in rows if r["index"] == k) for k in (0, 1)]
    assert choice["oracle_pick_mm"] == pytest.approx(np.mean(best))
    # a replayed prefix rebuilds the state the heuristic left: the same cubes where they were
    first = _scene(decisions[1], TrialSettings(cubes=500), 3)[0].observe().terrain.positions
    again = _scene(decisions[1], TrialSettings(cubes=500), 3)[0].observe().terrain.positions
    assert np.array_equal(first, again)
    # the saved decisions judge another model on the same states
    assert main(args[:-2] + ["--decisions", str(tmp_path / "a" / "decisions.json"), "--out", str(tmp_path / "b")]) == 0
    assert [r["decision"] for r in json.loads((tmp_path / "b" / "fidelity.json").read_text())["rows"]] == \
        [r["decision"] for r in rows]
    # an interrupted run resumes: the decisions judged already are kept, the others judged
    partial = dict(data, rows=[r for r in rows if r["index"] == 0], summary=None)
    (tmp_path / "a" / "fidelity.json").write_text(json.dumps(partial))
    assert main(args[:-2] + ["--decisions", str(tmp_path / "a" / "decisions.json"), "--out", str(tmp_path / "a")]) == 0
    resumed = json.loads((tmp_path / "a" / "fidelity.json").read_text())["rows"]
    assert "resuming" in capsys.readouterr().out and [r["index"] for r in resumed] == [r["index"] for r in rows]
    assert resumed[: len(partial["rows"])] == partial["rows"]


def test_bench_ablation_table_has_help_and_bench_commits_reads_a_commit_outside_the_checkout(tmp_path):
    """`bench/ablation_table.py --help` was read as a folder named --help; bench_commits added a git
    worktree to the checkout (left there when it was stopped) and no longer found the core's modules."""
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    root = Path(__file__).resolve().parent.parent
    helped = subprocess.run([sys.executable, str(root / "bench" / "ablation_table.py"), "--help"],
                            capture_output=True, text=True)
    assert helped.returncode == 0 and helped.stdout.startswith("usage: ablation_table.py") and "OUT_DIR" in helped.stdout
    missing = subprocess.run([sys.executable, str(root / "bench" / "ablation_table.py"), str(tmp_path / "none")],
                             capture_output=True, text=True)
    assert missing.returncode == 2 and "no such folder" in missing.stderr and "Traceback" not in missing.stderr

    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    sys.path.insert(0, str(root / "bench"))
    try:
        import bench_commits

        def worktrees() -> str:
            return subprocess.run(["git", "-C", str(root), "worktree", "list", "--porcelain"], capture_output=True,
                                  text=True, check=True).stdout

        before = worktrees()
        base = bench_commits.import_base("HEAD", tmp_path)
        assert worktrees() == before and not (root / ".git" / "worktrees").exists()
        for module in (base.checkpoint, base.dynamics, base.rollout):
            assert Path(module.__file__).is_relative_to(tmp_path) and module.__name__.startswith("lgbnd_base.")
        assert hasattr(base.checkpoint, "load_checkpoint") and hasattr(base.dynamics, "PackedState")
        with pytest.raises(SystemExit, match="--base no-such-commit"):
            bench_commits.import_base("no-such-commit", tmp_path / "other")
    finally:
        sys.path[:] = [p for p in sys.path if p not in (str(root / "bench"), str(tmp_path))]
        for name in [n for n in sys.modules if n == "lgbnd_base" or n.startswith("lgbnd_base.")]:
            del sys.modules[name]
