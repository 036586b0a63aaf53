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


def test_observed_clouds_are_compared_only_where_the_sensor_saw_terrain():
    """A predicted surface point with no observed point within the radius in x-y (hidden from the sensor)
    is left out of the comparison, whatever its height; the kept points still carry gradients."""
    import torch

    from lgbnd.learn.finetune import where_observed

    xs = torch.arange(10, dtype=torch.float64) * 0.01
    pred = torch.stack([xs, torch.zeros(10, dtype=torch.float64), torch.full((10,), 0.05, dtype=torch.float64)], 1)
    pred.requires_grad_(True)
    seen = torch.tensor([[0.0, 0.0, 0.2], [0.021, 0.0, -0.1]], dtype=torch.float64)  # the sensor saw x = 0 and 0.02
    kept = where_observed(pred, seen, 0.005)
    assert kept[:, 0].tolist() == pytest.approx([0.0, 0.02])
    kept.sum().backward()
    assert pred.grad[:, 0].tolist() == [1, 0, 1, 0, 0, 0, 0, 0, 0, 0]
    assert len(where_observed(pred, seen[:0], 0.005)) == 0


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
    # a card takes several evaluations (e.g. one per held-out set), each headed by its data and command
    other = json.loads((tmp_path / "g.json").read_text())
    (tmp_path / "h.json").write_text(json.dumps(dict(other, data="/elsewhere/heldout-v2")))
    assert main(["ship", "--checkpoint", str(ckpt), "--name", "g", "--models-dir", str(tmp_path / "models"),
                 "--eval", str(tmp_path / "g.json"), "--eval-command", "lgbnd eval A",
                 "--eval", str(tmp_path / "h.json"), "--eval-command", "lgbnd eval B"]) == 0
    card = (tmp_path / "models" / "g" / "MODEL_CARD.md").read_text()
    assert f"## Held-out evaluation: `{FIXTURE}`\n\n`lgbnd eval A`" in card
    assert "## Held-out evaluation: `/elsewhere/heldout-v2`\n\n`lgbnd eval B`" in card
    assert card.count("| g L-GBND ungated |") == 2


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


# -- several ranks (lgbnd train under torchrun) -----------------------------------------------------
def _rank_runs(out: Path) -> list:
    """A run of each trainer at global batch 4 (and a resume of the dynamics run), each a call returning its
    exit status. Dynamics without input noise (the library's TrainConfig: the CLI takes only --noise > 0),
    so two ranks take the very batches and gradients of one process and the losses must agree closely;
    roi and cnn (which draw no noise) through `lgbnd train`, as torchrun starts it."""
    def dynamics(steps):
        def run():
            train_dynamics(TrainConfig(data=str(FIXTURE), out=str(out / "dyn"), steps=steps, batch=4, noise=0.0,
                                       stats_batches=3, shuffle_buffer=16, checkpoint_every=10), progress=False)
            return 0
        return run

    common = ["--data", str(FIXTURE), "--batch", "4", "--checkpoint-every", "10", "--steps", "10"]
    return [dynamics(10), dynamics(20),  # the second resumes the first from step_10
            lambda: main(["train", "roi", "--out", str(out / "roi"), "--base", str(out / "dyn" / "final"), *common]),
            lambda: main(["train", "cnn", "--out", str(out / "cnn"), *common])]


def _spied_commands(out: Path, record: Path, rank: int) -> None:
    """Run :func:`_rank_runs` recording, per trainer run, each step's loss and weight, the weights it ends
    with, and every checkpoint and log row this process writes."""
    import torch

    from lgbnd.learn import training

    seen: dict = {"saves": [], "log_rows": [], "codes": [], "losses": []}
    real_loop, real_save, real_cnn, real_log = (training.run_loop, training.save_checkpoint, training.save_cnn,
                                                training._log_row)

    def loop(cfg, start, params, loss_fn, *rest):
        params, losses = list(params), []

        def recorded():
            loss, metrics, *weight = loss_fn()
            losses.append(None if loss is None else (loss.item(), float(weight[0]) if weight else 1.0))
            return (loss, metrics, *weight)

        final = real_loop(cfg, start, params, recorded, *rest)
        seen["losses"].append(losses)
        torch.save([p.detach().clone() for p in params], record / f"rank{rank}_run{len(seen['losses'])}.pt")
        return final

    training.run_loop = loop
    training.save_checkpoint = lambda model, folder, **kw: (seen["saves"].append(str(folder)), real_save(model, folder, **kw))[1]
    training.save_cnn = lambda model, folder, **kw: (seen["saves"].append(str(folder)), real_cnn(model, folder, **kw))[1]
    training._log_row = lambda path, row: (seen["log_rows"].append(row["step"]), real_log(path, row))[1]
    try:
        for run in _rank_runs(out):
            seen["codes"].append(run())
    finally:
        training.run_loop, training.save_checkpoint, training.save_cnn, training._log_row = (
            real_loop, real_save, real_cnn, real_log)
    (record / f"rank{rank}.json").write_text(json.dumps(seen))


def _as_torchrun_rank(rank: int, world: int, port: int, out: str, record: str) -> None:
    import os

    from lgbnd.learn import distributed

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), OMP_NUM_THREADS="1")
    # one group for all the runs, as `lgbnd train` joins it (a group set up again on the same port can meet the
    # other rank's previous one); `lgbnd train` leaves a group it did not set up in place
    distributed.start("cpu")
    try:
        _spied_commands(Path(out), Path(record), rank)
    finally:
        distributed.stop()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_ranks_train_like_one_process_and_only_rank_0_writes(tmp_path):
    """Two ranks as torchrun starts them (the same environment variables, through `lgbnd train`) against one
    process at the same global batch: dynamics (fresh, then resumed), roi and cnn.

    Tolerances. Each rank's loss, weighted by what it averages over, recombines to the one process's loss on
    the same windows, and the all-reduced gradient is one process's up to float32 summation order. On the
    fresh runs the per-step losses agree to ~1e-7 relative and the weights to ~2e-5 after 10 steps (Adam
    divides tiny gradients by their own size, which amplifies rounding); the resume starts from rank 0's
    checkpoint, already that far from one process's, and the gap grows to ~3e-4 in loss over 10 steps. So:
    losses within 1e-3 relative, weights of the fresh runs within 1e-4. Ranks that averaged their own means
    instead (plain DDP's mean) were measured 4e-3 to 2x off in loss and 6e-3 in weights here: both fail.
    """
    import torch
    import torch.multiprocessing as mp

    single, ranks = tmp_path / "single", tmp_path / "ranks"
    for folder in (single / "record", ranks / "record"):
        folder.mkdir(parents=True)
    _spied_commands(single, single / "record", 0)
    context = mp.start_processes(_as_torchrun_rank, args=(2, _free_port(), str(ranks), str(ranks / "record")),
                                 nprocs=2, join=False, start_method="spawn")
    for _ in range(240):  # at most 4 minutes; a hang fails the test rather than the suite
        if context.join(timeout=1):
            break
    else:
        for p in context.processes:
            p.kill()
        pytest.fail("two gloo ranks did not finish")

    one = json.loads((single / "record" / "rank0.json").read_text())
    r0, r1 = (json.loads((ranks / "record" / f"rank{r}.json").read_text()) for r in (0, 1))
    assert one["codes"] == r0["codes"] == r1["codes"] == [0, 0, 0, 0]
    # rank 0 alone writes: the same checkpoints and log rows as one process, rank 1 none
    assert r0["saves"] == [s.replace(str(single), str(ranks)) for s in one["saves"]] and r1["saves"] == []
    assert r0["log_rows"] == one["log_rows"] == [10, 20, 10, 10] and r1["log_rows"] == []
    with open(ranks / "dyn" / "train_log.csv") as f:
        assert [int(row["step"]) for row in csv.DictReader(f)] == [10, 20]  # the resume went on from step_10
    assert json.loads((ranks / "dyn" / "final" / "config.json").read_text())["extra"]["train"]["world_size"] == 2
    for run, (alone, first, second) in enumerate(zip(one["losses"], r0["losses"], r1["losses"]), start=1):
        # identical weights on both ranks, close to one process's
        w0, w1, w = (torch.load(folder / "record" / f"rank{r}_run{run}.pt")
                     for folder, r in ((ranks, 0), (ranks, 1), (single, 0)))
        assert all(torch.equal(a, b) for a, b in zip(w0, w1)), f"run {run}: the ranks' weights differ"
        if run != 2:  # the resume started from weights a little apart already (see above)
            assert max(float((a - b).abs().max()) for a, b in zip(w0, w)) < 1e-4, f"run {run}"
        # each step's loss of the whole batch, from the two shares, against one process's
        assert len(alone) == len(first) == len(second)
        for step, (l, *shares) in enumerate(zip(alone, first, second)):
            shares = [s for s in shares if s is not None]  # a rank whose windows hold no active particle weighs 0
            if l is None:  # one process skipped the step: so did both ranks
                assert not shares, (run, step)
                continue
            combined = sum(loss * weight for loss, weight in shares) / sum(weight for _, weight in shares)
            assert combined == pytest.approx(l[0], rel=1e-3), (run, step, combined, l[0])


def test_ranks_split_a_batch_by_cost_into_a_partition_with_even_loads(monkeypatch, windows):
    """Every rank computes its share of the same batch: together they hold each window once, in batch order
    within a rank, and a costed split evens the ranks' loads where the plain every-other split does not."""
    from lgbnd.learn import distributed
    from lgbnd.learn.training import COST_FIXED, window_cost

    costs = [9, 1, 8, 1, 7, 1, 6, 1]  # the plain split gives one rank 30, the other 4
    batch = [{"id": i, "cost": c} for i, c in enumerate(costs)]
    shares = {}
    for rank in (0, 1):
        monkeypatch.setattr(distributed, "world", lambda rank=rank: (rank, 2))
        plain, costed = distributed.share(batch), distributed.share(batch, cost=lambda w: w["cost"])
        assert [w["id"] for w in costed] == sorted(w["id"] for w in costed)
        shares[rank] = (sum(w["cost"] for w in plain), sum(w["cost"] for w in costed), [w["id"] for w in costed])
    assert sorted(shares[0][2] + shares[1][2]) == list(range(8))
    assert abs(shares[0][0] - shares[1][0]) == 26 and abs(shares[0][1] - shares[1][1]) <= 1
    # a window's cost grows with what moves in it; a still one costs the fixed part and what lies by the tool
    def moving(w):
        return int((np.abs(w["positions"][3] - w["positions"][2]).max(axis=1) > 1e-3).sum())

    w = max(windows, key=moving)
    still = {**w, "positions": np.repeat(w["positions"][2:3], len(w["positions"]), axis=0)}
    assert moving(w) > 0
    assert window_cost(w, 2, 1e-3) - window_cost(still, 2, 1e-3) == pytest.approx(moving(w))
    assert window_cost(still, 2, 1e-3) >= COST_FIXED


def test_under_torchrun_an_uneven_batch_and_finetune_are_refused_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    out = tmp_path / "o"
    assert main(["train", "dynamics", "--data", str(FIXTURE), "--out", str(out), "--batch", "3", "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--batch 3 is the global batch and must divide by the 2 ranks" in err, err
    assert main(["train", "finetune", "--base", str(out), "--data", str(FIXTURE), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "runs in one process" in err, err
    assert not out.exists()  # refused before the ranks meet or anything is written
