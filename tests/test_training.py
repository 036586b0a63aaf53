"""Training and evaluation on the committed CI fixture (a tiny SAPIEN dataset)."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.cli import main
from lgbnd.learn.evaluation import load_windows
from lgbnd.sim.dataset import dataset_density
from lgbnd.sim.episode import generator_motions
from lgbnd.model.tool import PlateCollision
from lgbnd.learn.training import TrainConfig, adam, dynamics_loss, train_dynamics, train_roi

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_sim"


def _cfg(tmp_path, name, steps, **kw):
    return TrainConfig(data=str(FIXTURE), out=str(tmp_path / name), steps=steps, batch=2, stats_batches=3,
                       shuffle_buffer=16, checkpoint_every=10, **kw)


@pytest.fixture(scope="module")
def windows():
    return load_windows(FIXTURE, history=3, horizon=1, max_windows=12, stride=2)


def test_dynamics_training_lowers_the_loss_and_reloads_identically(tmp_path, windows):
    start = load_checkpoint(train_dynamics(_cfg(tmp_path, "a", 1), progress=False))
    trained_path = train_dynamics(_cfg(tmp_path, "b", 100, lr=3e-3), progress=False)
    trained = load_checkpoint(trained_path)
    cfg = _cfg(tmp_path, "x", 1)
    before, after = dynamics_loss(start, windows, cfg), dynamics_loss(trained, windows, cfg)
    assert after < 0.9 * before, (before, after)
    again = load_checkpoint(trained_path)
    assert dynamics_loss(again, windows, cfg) == after
    stats = trained.normalizers["target"]
    assert (stats.std > 0).all() and not np.allclose(stats.std.numpy(), 0.005)  # measured, not the default
    # the training terrain's particle density is measured and kept (the fixture records 600 of 900 cubes)
    assert trained.terrain_density == dataset_density(FIXTURE)
    assert 0.5e5 < trained.terrain_density < 3e5
    # ... and so are the simulator's solid plates: its plate thickness, half its cube as the clearance
    sim = json.loads((FIXTURE / "dataset.json").read_text())["config"]
    assert trained.plate_collision == again.plate_collision == PlateCollision(
        sim["plate_thickness"], sim["material"]["cube_size"] / 2)
    # ... and the box of motions its generator samples, which the planner's motions="trained" keeps to
    assert trained.trained_motions == again.trained_motions == generator_motions(1)


def test_training_resumes_from_its_last_checkpoint(tmp_path):
    cfg = _cfg(tmp_path, "r", 20)
    train_dynamics(cfg, progress=False)
    cfg.steps = 30
    train_dynamics(cfg, progress=False)
    with open(Path(cfg.out) / "train_log.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == [10, 20, 30]
    assert (Path(cfg.out) / "step_30" / "config.json").is_file()


def test_fine_tuning_a_trained_gnn_keeps_its_normalizers_and_records_its_base(tmp_path, windows):
    base = train_dynamics(_cfg(tmp_path, "base", 20, lr=3e-3), progress=False)
    tuned = train_dynamics(_cfg(tmp_path, "tuned", 10, lr=1e-3, seed=1), base=str(base), progress=False)
    before, after = load_checkpoint(base), load_checkpoint(tuned)
    for name in ("node", "edge", "target"):  # the base's weights were trained on these scales
        assert np.array_equal(before.normalizers[name].std.numpy(), after.normalizers[name].std.numpy())
    assert any(not np.array_equal(a.detach().numpy(), b.detach().numpy())
               for a, b in zip(before.gnn.parameters(), after.gnn.parameters()))
    extra = json.loads((Path(tuned) / "config.json").read_text())["extra"]
    assert extra["base"]["checkpoint"] == str(base) and extra["base"]["steps"] == 20 and extra["steps"] == 10
    models = tmp_path / "models"
    assert main(["ship", "--checkpoint", str(tuned), "--name", "t", "--models-dir", str(models)]) == 0
    card = (models / "t" / "MODEL_CARD.md").read_text()
    assert "- dynamics: 10 steps" in card and f"fine-tuned from `{base}` (20 steps" in card
    # a fresh GNN on a base's proposer still measures its own
    fresh = train_dynamics(_cfg(tmp_path, "fresh", 1, seed=1, gnn={"hidden": 32}), base=str(base), progress=False)
    assert "base" not in json.loads((Path(fresh) / "config.json").read_text())["extra"]


def test_roi_training_improves_recall_or_loss(tmp_path):
    base = train_dynamics(_cfg(tmp_path, "d", 1), progress=False)
    out = train_roi(_cfg(tmp_path, "roi", 40, lr=3e-3), base=str(base), progress=False)
    with open(Path(out).parent / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    first, last = float(rows[0]["loss"]), np.mean([float(r["loss"]) for r in rows[-2:]])
    assert last < first, (first, last)
    assert load_checkpoint(out).roi_config.kind == "learned"


def test_eval_and_cnn_commands_run_end_to_end(tmp_path, capsys):
    ckpt = train_dynamics(_cfg(tmp_path, "e", 2), progress=False)
    assert main(["train", "cnn", "--data", str(FIXTURE), "--out", str(tmp_path / "cnn"), "--steps", "3", "--batch", "2"]) == 0
    code = main(["eval", "--checkpoint", str(ckpt), "--data", str(FIXTURE), "--compare", "learned,geo:12,full",
                 "--horizon", "3", "--max-windows", "4", "--z-shift", "100", "--cnn", str(tmp_path / "cnn" / "final"),
                 "--json", str(tmp_path / "r.json")])
    assert code == 0
    out = capsys.readouterr().out
    for label in ("no motion", "L-GBND", "Geo-12", "GBND", "z±100 m", "2-D CNN"):
        assert label in out
    import json

    report = json.loads((tmp_path / "r.json").read_text())
    by_name = {r["name"]: r for r in report["windows"]}
    # normals-based features are translation invariant: z-shifted scores equal the originals
    base, shifted = by_name["e L-GBND"], by_name["e L-GBND z±100 m"]
    assert shifted["rollout_all_mm"] == pytest.approx(base["rollout_all_mm"], rel=1e-4)
    # the reference row is the true motion: nothing is predicted to move
    static = by_name["no motion"]
    assert static["mean_roi"] == 0 and static["rollout_moving_mm"] > 1.0
    assert "rigid carry" in by_name and report["cnn"][0]["name"] == "2-D CNN"


def test_train_rejects_a_missing_dataset(tmp_path, capsys):
    assert main(["train", "dynamics", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--steps", "1"]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_finetune_runs_and_reports_before_after(tmp_path, capsys):
    base = train_dynamics(_cfg(tmp_path, "base", 2), progress=False)
    code = main(["train", "finetune", "--base", str(base), "--data", str(FIXTURE), "--out", str(tmp_path / "ft"),
                 "--steps", "3", "--batch", "2", "--horizon", "2", "--max-windows", "4"])
    assert code == 0
    out = capsys.readouterr().out
    assert "Chamfer" in out and "EMD" in out
    assert load_checkpoint(tmp_path / "ft" / "final").gnn_config == load_checkpoint(base).gnn_config


def test_chamfer_and_emd_are_zero_only_for_identical_clouds():
    import torch

    from lgbnd.learn.finetune import chamfer, emd

    a = torch.rand(50, 3, dtype=torch.float64)
    assert abs(float(chamfer(a, a))) < 1e-12 and abs(float(emd(a, a))) < 1e-12
    b = a + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    assert float(emd(b, a, squared=False)) == pytest.approx(0.01, rel=1e-6)
    assert float(chamfer(b, a)) > 0


def test_a_diverging_loss_stops_training_with_a_clear_error(tmp_path):
    import torch

    from lgbnd.learn.training import run_loop

    w = torch.nn.Parameter(torch.ones(1))
    cfg = _cfg(tmp_path, "nan", 5)
    Path(cfg.out).mkdir(parents=True)
    with pytest.raises(FloatingPointError, match="step 0"):
        run_loop(cfg, 0, [w], lambda: (w.sum() * float("nan"), {}), lambda folder, steps: folder, "t", False)


def test_finetune_gradients_are_finite_even_for_coincident_points():
    import torch

    from lgbnd.learn.finetune import chamfer, emd

    a = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    (chamfer(a, a.detach()) + emd(a, a.detach())).backward()
    assert torch.isfinite(a.grad).all()


def test_ship_writes_the_card_and_stamps_the_density(tmp_path, capsys):
    ckpt = train_dynamics(_cfg(tmp_path, "run", 1), progress=False)
    models = tmp_path / "models"
    assert main(["ship", "--checkpoint", str(ckpt), "--name", "m", "--models-dir", str(models)]) == 0
    density = dataset_density(FIXTURE)
    assert load_checkpoint(models / "m").terrain_density == density
    card = (models / "m" / "MODEL_CARD.md").read_text()
    assert "## Particle density" in card and '"plate_thickness": 0.004, "clearance": 0.00625' in card
    # trained on two folders read as one: the card counts both
    one = json.loads((FIXTURE / "manifest.json").read_text())["totals"]
    assert main(["ship", "--checkpoint", str(ckpt), "--name", "m2", "--models-dir", str(models),
                 "--data", f"{FIXTURE}:{FIXTURE}"]) == 0
    card2 = (models / "m2" / "MODEL_CARD.md").read_text()
    assert f"- {2 * one['episodes']} simulated episodes on {2 * one['beds']} beds ({2 * one['ok']} used" in card2
    # a checkpoint from before the record: measured and stamped in place, the card's other text kept
    config = json.loads((models / "m" / "config.json").read_text())
    config.pop("terrain")
    (models / "m" / "config.json").write_text(json.dumps(config))
    assert load_checkpoint(models / "m").terrain_density is None
    in_place = ["ship", "--checkpoint", str(models / "m"), "--name", "m", "--models-dir", str(models)]
    assert main(in_place) != 0 and "--measure-density" in capsys.readouterr().err
    assert main(in_place + ["--measure-density", str(FIXTURE)]) == 0
    assert load_checkpoint(models / "m").terrain_density == density
    card = (models / "m" / "MODEL_CARD.md").read_text()
    assert card.startswith("# m") and card.count("## Particle density") == 1


def test_eval_scores_the_contact_gate_on_and_off(tmp_path, capsys):
    ckpt = train_dynamics(_cfg(tmp_path, "g", 2), progress=False)
    code = main(["eval", "--checkpoint", str(ckpt), "--data", str(FIXTURE), "--horizon", "2", "--max-windows", "3",
                 "--contact-gate", "both", "--json", str(tmp_path / "g.json")])
    assert code == 0
    names = [r["name"] for r in json.loads((tmp_path / "g.json").read_text())["windows"]]
    assert names == ["no motion", "rigid carry", "g L-GBND", "g L-GBND ungated"]


def test_a_checkpoint_from_before_plate_collision_loads_without_it_and_eval_can_add_it(tmp_path, capsys):
    ckpt = Path(train_dynamics(_cfg(tmp_path, "p", 2), progress=False))
    config = json.loads((ckpt / "config.json").read_text())
    del config["plate_collision"]
    (ckpt / "config.json").write_text(json.dumps(config))
    assert load_checkpoint(ckpt).plate_collision is None
    code = main(["eval", "--checkpoint", str(ckpt), "--data", str(FIXTURE), "--horizon", "0", "--episodes", "2",
                 "--plate-collision", "both", "--json", str(tmp_path / "p.json")])
    assert code == 0
    rows = json.loads((tmp_path / "p.json").read_text())["trajectories"]
    assert [r["name"] for r in rows] == ["no motion", "rigid carry", "p L-GBND no collision", "p L-GBND solid plates"]


def test_the_training_optimiser_is_torchs_per_tensor_adam_bit_for_bit():
    """``adam`` (multi-tensor, for speed) takes the very steps of the per-tensor loop torch runs on a CPU by default."""
    import torch

    from lgbnd.model.gnn import GNNConfig, ParticleGNN

    torch.manual_seed(0)
    gnn = ParticleGNN(GNNConfig())
    fast, slow = ([p.detach().clone().requires_grad_(True) for p in gnn.parameters()] for _ in range(2))
    opt_fast, opt_slow = adam(fast, 1e-3), torch.optim.Adam(slow, lr=1e-3, foreach=False)
    for _ in range(5):
        grads = [torch.randn_like(p) for p in fast]
        for params, opt in ((fast, opt_fast), (slow, opt_slow)):
            for p, g in zip(params, grads):
                p.grad = g.clone()
            opt.step()
    assert all(torch.equal(a, b) for a, b in zip(fast, slow))
    assert not all(torch.equal(a, p) for a, p in zip(fast, gnn.parameters()))  # the steps moved the weights


def test_a_resume_with_another_recipe_is_refused_and_ship_keeps_an_existing_name(tmp_path, capsys):
    """`lgbnd train dynamics --out RUN` without the recipe flags resumed a run trained with others and mixed
    them; `lgbnd ship` overwrote --name silently. Both are one line now, naming what differs."""
    run = tmp_path / "run"
    recipe = ["--region", "proposer", "--pushforward", "0.5", "--noise", "5e-4", "--carry-prior"]
    common = ["train", "dynamics", "--data", str(FIXTURE), "--out", str(run), "--batch", "2", "--checkpoint-every", "2"]
    assert main(common + ["--steps", "2"] + recipe) == 0
    capsys.readouterr()
    assert main(common + ["--steps", "4"]) == 2  # the recipe flags left out
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another recipe (step_2)" in err, err
    for named in ("--region proposer there, moving here", "--pushforward 0.5 there, 0 here",
                  "--noise 0.0005 there, 0.0002 here", "--carry-prior True there, unset here"):
        assert named in err, (named, err)
    assert not (run / "step_4").exists()
    assert main(common + ["--steps", "4"] + recipe) == 0  # the same recipe, a longer schedule: resumed
    assert (run / "step_4" / "config.json").is_file()
    capsys.readouterr()

    models = tmp_path / "models"
    ship = ["ship", "--checkpoint", str(run / "final"), "--name", "m", "--models-dir", str(models)]
    assert main(ship) == 0
    (models / "m" / "notes.txt").write_text("kept unless replaced\n")
    capsys.readouterr()
    assert main(ship) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--name m" in err and "--force" in err, err
    assert (models / "m" / "notes.txt").is_file()  # untouched
    assert main(ship + ["--force"]) == 0
    assert "replacing" in capsys.readouterr().out
    assert sorted(p.name for p in models.iterdir()) == ["m"]  # no staging folder left behind
    assert not (models / "m" / "notes.txt").exists() and load_checkpoint(models / "m").terrain_density is not None
