"""The ``lgbnd`` command line as a new user meets it: every option error is one line and exit 2,
before any work; --params overrides defaults one by one; terrain files without code; fast start."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lgbnd.cli import build_parser, main
from lgbnd.cli.predict import default_params
from lgbnd.io import load_heightmap, save_heightmap
from lgbnd_types import Heightmap


def run(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        rc = main(list(argv))
    except SystemExit as e:  # argparse errors exit from inside parse_args
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(capsys, *argv: str, mentions: str) -> str:
    rc, out, err = run(capsys, *argv)
    assert rc == 2, (argv, rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert mentions in lines[0], (mentions, lines[0])
    return lines[0]


@pytest.fixture
def files(tmp_path):
    hm = Heightmap(np.full((8, 8), 0.05, np.float32), 0.025)
    save_heightmap(hm, tmp_path / "bed.npz")
    np.save(tmp_path / "flat.npy", np.zeros((4, 2)))  # not (N, 3)
    (tmp_path / "notes.mcap").write_text("not an mcap file\n")
    bad = hm.data.copy()
    bad[0, 0] = np.inf
    np.savez(tmp_path / "inf.npz", data=bad, resolution=0.025, origin=np.zeros(2), frame_id=np.array("world"))
    return tmp_path


OPTION_ERRORS = [  # (argv, what the one line must name)
    (["predict", "--threads", "0"], "--threads"),
    (["predict", "--depth", "-1"], "--depth"),
    (["predict", "--density", "100"], "--density"),
    (["predict", "--density", "nan"], "--density"),
    (["predict", "--roi", "geo:abc"], "--roi"),
    (["predict", "--roi", "fancy"], "--roi"),
    (["predict", "--family", "pds", "--params", "depth=abc"], "--params"),
    (["predict", "--params", "depth=0.5"], "--params"),
    (["predict", "--out", "/no/such/folder/out.npz"], "--out"),
    (["info", "--roi", "geo:-3"], "--roi"),
    (["info", "--precision", "fp16"], "--precision"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--threads", "-1"], "--threads"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--batch", "0"], "--batch"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--budget", "-1"], "--budget"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--temperature", "0"], "--temperature"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--budget", "1", "--out", "/no/such/folder/p.png"], "--out"),
    (["simulate", "--workers", "0"], "--workers"),
    (["simulate", "--episodes", "-1"], "--episodes"),
    (["simulate", "--episodes", "0"], "--episodes"),
    (["train", "finetune", "--out", "r", "--base", "b", "--horizon", "0"], "--horizon"),
    (["eval", "--checkpoint", "c", "--horizon", "-1"], "--horizon"),
    (["train", "dynamics", "--out", "r", "--steps", "0"], "--steps"),
    (["eval", "--checkpoint", "c", "--z-shift", "-1"], "--z-shift"),
    (["eval", "--checkpoint", "c", "--json", "/no/such/folder/eval.json"], "--json"),
    (["eval", "plan", "--checkpoint", "c", "--trials", "0"], "--trials"),
    (["eval", "plan", "--checkpoint", "c", "--min-gain", "-0.1"], "--min-gain"),
    (["eval", "plan", "--checkpoint", "c", "--excess-share", "1.5"], "--excess-share"),
    (["serve", "--port", "0"], "--port"),
    (["serve", "--threads", "0"], "--threads"),
    (["serve", "--max-wait-ms", "inf"], "--max-wait-ms"),
    (["worker", "--max-deliveries", "0"], "--max-deliveries"),
    (["worker", "--threads", "x"], "--threads"),
    (["terrain", "hole", "--out", "/no/such/folder/t.npz"], "--out"),
    (["terrain", "bumpy", "--out", "t.npz", "--resolution", "0"], "--resolution"),
    (["predict", "--bogus"], "--bogus"),
    # a malformed device: refused when parsed, before torch or a model loads
    (["predict", "--device", "gpu"], "argument --device: expected auto, cpu, cuda or cuda:N, got 'gpu'"),
    (["info", "--device", "cuda:x"], "argument --device: expected auto, cpu, cuda or cuda:N"),
    (["plan", "--terrain", "a.npz", "--target", "b.npz", "--device", "cuda:-1"], "argument --device: expected"),
    (["serve", "--device", "tpu"], "argument --device: expected"),
    (["worker", "--device", "mps"], "argument --device: expected"),
    (["replay", "log.mcap", "--device", "cuda0"], "argument --device: expected"),
]


@pytest.mark.parametrize("argv,mentions", OPTION_ERRORS, ids=[" ".join(a) for a, _ in OPTION_ERRORS])
def test_option_errors_are_one_line_and_exit_2(capsys, argv, mentions):
    one_line_error(capsys, *argv, mentions=mentions)


def test_file_errors_name_the_file(capsys, files):
    one_line_error(capsys, "predict", "--terrain", str(files / "flat.npy"), mentions="flat.npy")
    one_line_error(capsys, "predict", "--terrain", str(files / "missing.npz"), mentions="missing.npz")
    line = one_line_error(capsys, "predict", "--terrain", str(files / "inf.npz"), mentions="inf.npz")
    assert "inf" in line.split("inf.npz", 1)[1] and "not a heightmap" not in line
    one_line_error(capsys, "replay", str(files / "notes.mcap"), mentions="not an MCAP file")
    one_line_error(capsys, "log", "info", str(files / "notes.mcap"), mentions="not an MCAP file")


def test_params_override_defaults_one_by_one(capsys, files):
    rc, out, err = run(capsys, "predict", "--terrain", str(files / "bed.npz"), "--params", "depth=0.02,curl=0")
    assert rc == 0, err
    line = next(l for l in out.splitlines() if l.startswith("trajectory:"))
    assert '"depth": 0.02' in line and '"curl": 0.0' in line and '"attack": 0.3' in line, line
    dump = default_params("dump", (0.0, 0.2, 0.0, 0.2))
    assert set(dump) == {"x", "y", "height", "yaw", "pre_pitch", "post_pitch"}  # --family dump runs a dump, not pds


def test_terrain_command_writes_beds_and_targets(capsys, tmp_path):
    for kind, extra in (("default", []), ("bumpy", ["--seed", "3"]), ("hole", []), ("moat", ["--depth", "0.02"])):
        rc, out, err = run(capsys, "terrain", kind, "--out", str(tmp_path / f"{kind}.npz"), *extra)
        assert rc == 0 and "wrote" in out, err
        with np.load(tmp_path / f"{kind}.npz") as f:
            assert set(f.files) == {"data", "resolution", "origin", "frame_id"}  # the keys the README documents
    bed, hole, moat = (load_heightmap(tmp_path / f"{k}.npz") for k in ("default", "hole", "moat"))
    assert hole.shape == bed.shape and np.nanmax(bed.data - hole.data) == pytest.approx(0.03, abs=1e-6)
    assert np.nanmax(bed.data - moat.data) == pytest.approx(0.02, abs=1e-6)
    run(capsys, "terrain", "bumpy", "--seed", "3", "--out", str(tmp_path / "again.npz"))
    assert np.array_equal(load_heightmap(tmp_path / "again.npz").data, load_heightmap(tmp_path / "bumpy.npz").data)
    rc, out, err = run(capsys, "plan", "--terrain", str(tmp_path / "default.npz"), "--target", str(tmp_path / "hole.npz"),
                       "--planner", "heuristic")
    assert rc == 0, err


def test_families_and_info(capsys):
    rc, out, _ = run(capsys, "families")
    x = next(l for l in out.splitlines() if l.strip().startswith("x "))
    assert "workspace" in x and "10000" not in x, x
    rc, out, err = run(capsys, "info")
    assert rc == 0 and '"terrain_density"' in out and '"precision": "fp32"' in out, err
    from lgbnd.cli.options import checkpoint_folder
    from lgbnd.model.checkpoint import load_checkpoint

    shipped = load_checkpoint(checkpoint_folder(build_parser()[0].parse_args(["info"])))
    assert shipped.plate_collision is not None  # the default checkpoint has solid plates: info must say so
    assert json.loads(out)["plate_collision"] == shipped.plate_collision.to_dict(), out
    rc, out, err = run(capsys, "info", "--random-init")
    assert rc == 0 and json.loads(out)["plate_collision"] is None, out
    rc, out, err = run(capsys, "info", "--precision", "bf16")
    assert rc == 0 and '"precision": "bf16"' in out, err


def test_help_starts_without_torch():
    """`lgbnd --help` lists the service's commands (entry points) without importing torch or FastAPI."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    code = ("import sys; from lgbnd.cli import build_parser; p, _ = build_parser(); p.format_help(); "
            "print(sorted(m for m in ('torch', 'fastapi', 'uvicorn') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.strip() == "[]", f"`lgbnd --help` imports {out.strip()}: seconds paid for nothing"
    help_text = build_parser()[0].format_help()
    assert all(name in help_text for name in ("serve", "worker", "replay", "predict", "plan")), help_text


def test_replay_says_what_it_skipped(capsys, tmp_path):
    from lgbnd_service.session_log import SessionLogManager

    manager = SessionLogManager(tmp_path)
    log = manager.get("plans-only")
    log.log_exchange("plan", {"budget_s": 1.0}, {"score": 0.01}, request_id="p1")
    log.log_exchange("plan_job", {"budget_s": 1.0}, {"score": 0.01}, request_id="p2")
    manager.close_all()
    rc, out, err = run(capsys, "replay", str(log.path))
    assert rc == 0, err
    # a plan logged without its schedule cannot be re-run to the same answer, and says so; jobs are skipped
    assert "1 plan requests, 0 replayed" in out and "not-replayable" in out and "without a schedule" in out, out
    assert "skipped 1 plan_job request(s)" in out, out
    rc, out, err = run(capsys, "replay", str(log.path), "--strict")
    assert rc == 1  # --strict: every request replayed and identical, or a failure


def test_a_checkout_finds_its_shipped_models_from_any_folder(tmp_path):
    """Run from a checkout, the default checkpoint is the checkout's models/ one, whatever the working folder."""
    env = {k: v for k, v in os.environ.items() if k != "LGBND_MODELS_DIR"} | {"PYTHONPATH": os.pathsep.join(sys.path)}
    code = "from lgbnd.model.models_dir import default_checkpoint; print(default_checkpoint())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path, check=True)
    root = Path(__file__).resolve().parents[1]
    assert out.stdout.strip() == str(root / "models" / (root / "models" / "DEFAULT").read_text().strip()), out.stdout


def test_a_models_folder_that_was_asked_for_must_hold_a_checkpoint(capsys, tmp_path, monkeypatch):
    """A missing or empty models folder (LGBND_MODELS_DIR, --models-dir, --checkpoint) is one line naming it,
    not a silently untrained model; random weights only with --random-init, and then the output says so."""
    import json

    empty = tmp_path / "empty"
    empty.mkdir()
    for folder, says in ((tmp_path / "nonexistent", "no such folder"), (empty, "holds no checkpoint")):
        monkeypatch.setenv("LGBND_MODELS_DIR", str(folder))
        line = one_line_error(capsys, "info", mentions=f"LGBND_MODELS_DIR={folder}")
        assert says in line and "--random-init" in line, line
        assert says in one_line_error(capsys, "serve", mentions=str(folder))  # the environment's folder
        monkeypatch.delenv("LGBND_MODELS_DIR")
        assert says in one_line_error(capsys, "serve", "--models-dir", str(folder), mentions=str(folder))
    line = one_line_error(capsys, "info", "--checkpoint", str(tmp_path / "x"), mentions="--checkpoint")
    assert "no such folder" in line, line
    line = one_line_error(capsys, "predict", "--checkpoint", str(empty), mentions="--checkpoint")
    assert "not a checkpoint" in line, line
    monkeypatch.setenv("LGBND_MODELS_DIR", str(empty))
    rc, out, err = run(capsys, "info", "--random-init")
    assert rc == 0 and json.loads(out)["random_init"] is True and "untrained" in err, (out, err)


def test_serve_with_an_unknown_model_is_one_line(capsys, tmp_path):
    """`lgbnd serve --model nosuch` is refused in one line naming the option and what there is, like `lgbnd worker`."""
    (tmp_path / "a-model").mkdir()
    (tmp_path / "a-model" / "config.json").write_text("{}")  # enough to be listed; nothing loads before the refusal
    for name in ("nosuch", "../a-model"):
        line = one_line_error(capsys, "serve", "--models-dir", str(tmp_path), "--model", name, mentions=f"--model {name}")
        assert "a-model" in line.split("available", 1)[1], line


def test_plan_refuses_a_target_in_another_frame(capsys, files):
    """As /v1/plan answers 422 on target.frame_id: a target in another frame than the terrain is one line."""
    bed = load_heightmap(files / "bed.npz")
    save_heightmap(Heightmap(bed.data, bed.resolution, bed.origin, "site-7"), files / "other_frame.npz")
    line = one_line_error(capsys, "plan", "--terrain", str(files / "bed.npz"), "--target", str(files / "other_frame.npz"),
                          "--planner", "heuristic", mentions="--target")
    assert "frame_id is 'site-7'" in line and repr(bed.frame_id) in line, line


def test_plan_holding_needs_a_tool_pose(capsys, files):
    """--state holding without --tool-pose would plan a dump of an empty scoop: one line naming --tool-pose."""
    plan = ("plan", "--terrain", str(files / "bed.npz"), "--target", str(files / "bed.npz"), "--planner", "heuristic")
    one_line_error(capsys, *plan, "--state", "holding", mentions="--tool-pose")
    one_line_error(capsys, *plan, "--state", "holding", "--tool-pose", "0.1,0.1,0.06", mentions="--tool-pose")
    one_line_error(capsys, *plan, "--tool-pose", "0.1,0.1,0.06,0,0,0", mentions="--tool-pose")  # an empty scoop
    rc, out, err = run(capsys, *plan, "--state", "holding", "--tool-pose", "0.1,0.1,0.06,0,0,0")
    assert rc in (0, 1) and "dump" in out, (out, err)  # the pose is accepted: a dump is planned


def test_ship_refuses_a_measured_density_outside_the_range_before_writing(capsys, tmp_path):
    """A sparse dataset measures 0 per m^3 (outside DENSITY_RANGE): ship refuses in one line and writes nothing,
    in place (the checkpoint stays loadable) and into a new folder (none is made)."""
    import shutil

    import torch

    from lgbnd.model.checkpoint import load_checkpoint, save_checkpoint
    from lgbnd.model.dynamics import LGBND
    from lgbnd.sim.dataset import dataset_density
    from lgbnd_types import DENSITY_RANGE

    sparse = tmp_path / "sparse"
    shutil.copytree(Path(__file__).parent / "fixtures" / "tiny_sim", sparse)
    for shard in (sparse / "shards").glob("*.npz"):  # the same beds stretched 3x: cubes 3.75 cm apart
        with np.load(shard) as f:
            arrays = {k: f[k] * 3 if k.endswith("_positions") else f[k] for k in f.files}
        np.savez_compressed(shard, **arrays)
    assert not DENSITY_RANGE[0] <= dataset_density(sparse) <= DENSITY_RANGE[1]
    torch.manual_seed(0)
    models = tmp_path / "models"
    ckpt = save_checkpoint(LGBND(terrain_density=3e5), models / "m")
    before = {f.name: f.read_bytes() for f in ckpt.iterdir()}
    line = one_line_error(capsys, "ship", "--checkpoint", str(ckpt), "--name", "m", "--models-dir", str(models),
                          "--measure-density", str(sparse), mentions="--measure-density")
    assert "outside" in line and "nothing written" in line, line
    assert {f.name: f.read_bytes() for f in ckpt.iterdir()} == before
    assert load_checkpoint(ckpt).terrain_density == 3e5
    one_line_error(capsys, "ship", "--checkpoint", str(ckpt), "--name", "m2", "--models-dir", str(models),
                   "--measure-density", str(sparse), mentions="--measure-density")
    assert not (models / "m2").exists()


def test_plan_out_writes_its_picture_whatever_the_verdict(capsys, tmp_path):
    """--out draws the plan as the demo does, also when the plan is to do nothing (the rejected candidate dashed)."""
    run(capsys, "terrain", "default", "--out", str(tmp_path / "bed.npz"))
    rc, out, err = run(capsys, "plan", "--terrain", str(tmp_path / "bed.npz"), "--target", str(tmp_path / "bed.npz"),
                       "--planner", "heuristic", "--out", str(tmp_path / "plan.png"))
    assert rc == 1 and "rejected candidate (dashed)" in out and "no image written" not in err, (out, err)
    assert (tmp_path / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    one_line_error(capsys, "plan", "--terrain", "a.npz", "--target", "b.npz", "--out", str(tmp_path / "plan.npz"),
                   mentions="--out")  # a format the figure cannot be saved in: refused before planning


# -- devices (issue 34): one resolver; CUDA asked for where there is none is one line, never a quiet CPU -------
@pytest.fixture
def no_cuda(monkeypatch):
    """This machine as one without CUDA, whatever torch build runs the tests."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def two_gpus(monkeypatch):
    """A machine with two GPUs, as far as resolving a device asks (nothing runs on them)."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def test_resolve_device_without_cuda(no_cuda):
    import torch

    from lgbnd.model.machine import DeviceUnavailable, resolve_device

    assert resolve_device("auto") == resolve_device("cpu") == resolve_device(" CPU ") == torch.device("cpu")
    for text in ("cuda", "cuda:0", "cuda:1"):
        with pytest.raises(DeviceUnavailable) as refused:
            resolve_device(text, "--device")
        line = str(refused.value)
        assert line.startswith(f"--device {text}: CUDA is not available here") and "\n" not in line, line
    with pytest.raises(DeviceUnavailable, match=r"^LGBND_DEVICE=cuda: "):  # a variable is named as one
        resolve_device("cuda", "LGBND_DEVICE")


def test_resolve_device_with_gpus(two_gpus):
    import torch

    from lgbnd.model.machine import DeviceUnavailable, parse_device, resolve_device

    assert resolve_device("auto") == resolve_device("cuda") == resolve_device("cuda:0") == torch.device("cuda", 0)
    assert resolve_device("CUDA:1") == torch.device("cuda", 1) and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceUnavailable, match=r"^--device cuda:2: no such GPU \(2 visible: cuda:0 to cuda:1\)$"):
        resolve_device("cuda:2")
    for text in ("gpu", "cuda:", "cuda:a", "cuda:-1", "cuda1", "auto:0", ""):
        with pytest.raises(ValueError, match=r"^--device: expected auto, cpu, cuda or cuda:N"):
            parse_device(text)


def test_cuda_on_a_machine_without_it_is_one_line_on_every_command(capsys, no_cuda, files, monkeypatch):
    """predict, plan, info, replay, serve and worker: exit 2 and one line naming --device (or LGBND_DEVICE),
    before any model loads or anything connects; never a quiet CPU."""
    terrain = ("--terrain", str(files / "bed.npz"), "--target", str(files / "bed.npz"))
    for argv in (["predict"], ["info"], ["plan", *terrain, "--budget", "1"], ["replay", str(files / "notes.mcap")],
                 ["serve", "--port", "1"], ["worker", "--redis", "redis://127.0.0.1:1/0", "--runner", "synthetic",
                                             "--model", "m"]):
        line = one_line_error(capsys, *argv, "--device", "cuda", mentions="--device cuda: CUDA is not available here")
        assert "give cpu, or auto" in line, line
    monkeypatch.setenv("LGBND_DEVICE", "cuda:1")
    for argv in (["serve", "--port", "1"], ["worker", "--runner", "synthetic", "--model", "m"]):
        one_line_error(capsys, *argv, mentions="LGBND_DEVICE=cuda:1: CUDA is not available here")
    monkeypatch.setenv("LGBND_DEVICE", "gpu")  # malformed: the variable is named
    one_line_error(capsys, "serve", mentions="LGBND_DEVICE: expected auto, cpu, cuda or cuda:N, got 'gpu'")
    one_line_error(capsys, "worker", "--runner", "synthetic", "--model", "m", mentions="LGBND_DEVICE: expected")


def test_info_and_predict_say_the_device(capsys, no_cuda):
    import json

    from lgbnd.model.machine import cpu_name

    for device in ("cpu", "auto"):  # auto without CUDA is the CPU
        rc, out, err = run(capsys, "info", "--device", device)
        assert rc == 0, err
        info = json.loads(out)
        assert (info["device"], info["device_name"]) == ("cpu", cpu_name()), info
    rc, out, err = run(capsys, "predict", "--device", "auto")
    assert rc == 0, err
    assert f"on cpu ({cpu_name()})" in next(l for l in out.splitlines() if l.startswith("steps:")), out


def test_plan_shards_are_cpu_processes(capsys, files, two_gpus):
    """--shards / --plan-shards split batches over CPU processes: with a GPU it is one line, before anything loads
    or connects."""
    line = one_line_error(capsys, "plan", "--terrain", str(files / "bed.npz"), "--target", str(files / "bed.npz"),
                          "--budget", "1", "--shards", "2", "--device", "auto", mentions="--shards 2")
    assert "--device auto" in line, line
    line = one_line_error(capsys, "worker", "--redis", "redis://127.0.0.1:1/0", "--runner", "synthetic", "--model", "m",
                          "--plan-shards", "2", "--device", "cuda:1", mentions="--plan-shards 2")
    assert line.endswith("give 1 on cuda:1"), line


def test_serve_device_with_the_redis_queue_is_for_the_workers(capsys):
    """`lgbnd serve --queue redis` runs no model: an explicit --device there is refused, not ignored."""
    line = one_line_error(capsys, "serve", "--queue", "redis", "--device", "cpu", mentions="--device cpu")
    assert "lgbnd worker" in line, line


def test_predict_reads_a_cloud_whatever_the_case_of_its_suffix(capsys, tmp_path):
    """`cloud.NPY` is a particle cloud, as `cloud.npy` is (the one reader decides, not the command)."""
    from lgbnd.model.terrain import TerrainStore  # noqa: F401 - the core is installed
    from lgbnd_types import heightmap_to_particles

    cloud = heightmap_to_particles(Heightmap(np.full((8, 8), 0.05, np.float32), 0.025), 0.03, 2e5, seed=0)
    path = tmp_path / "cloud.NPY"
    with open(path, "wb") as f:  # np.save would append ".npy" to a name that does not end in it
        np.save(f, cloud.positions)
    rc, out, err = run(capsys, "predict", "--terrain", str(path), "--random-init")
    assert rc == 0, err
    assert f"terrain: {len(cloud)} particles" in out


def test_predict_warns_of_an_implausible_terrain_change_not_of_the_raised_scoop(capsys, monkeypatch):
    """The first predict a user runs (the shipped model, the default scoop) must not call the model broken: what
    the scoop holds rides up with its curl and lift, and the plausibility check is of the terrain left behind.
    A terrain dug 30 cm deep by one motion is still flagged."""
    rc, out, err = run(capsys, "predict")
    assert rc == 0 and "warning" not in err, err
    import lgbnd.model.rollout as lr

    real = lr.rollout

    def dig_30_cm(*a, **kw):
        res = real(*a, **kw)
        res.positions[0][:, 2] -= 0.3
        return res

    monkeypatch.setattr(lr, "rollout", dig_30_cm)
    rc, out, err = run(capsys, "predict")
    assert rc == 0 and "more than one motion can make" in err and "held material left out" in err, err


def test_predict_dump_loads_the_scoop_first(capsys, tmp_path):
    """`lgbnd predict --family dump` dumps what the default scoop picked up (it once dumped an empty scoop: nothing
    moved, and it was called the default dump), says so, empties the scoop beside the cut and passes the
    plausibility check with the shipped model."""
    from lgbnd.sim.beds import default_bed

    out_file = tmp_path / "after.npz"
    rc, out, err = run(capsys, "predict", "--family", "dump", "--out", str(out_file))
    assert rc == 0 and "warning" not in err, err
    loaded = next(line for line in out.splitlines() if line.startswith("loaded first by the default scoop: pds"))
    held = int(re.search(r"holds (\d+) particles", loaded).group(1))
    moved = int(re.search(r"particles moved > 1 cm: (\d+)", out).group(1))
    assert held > 20 and moved >= held, out
    assert re.search(r"scoop after the dump holds (\d+) of", out).group(1) == "0", out
    bed, after = default_bed(), load_heightmap(out_file)
    x, y = (json.loads(next(l for l in out.splitlines() if l.startswith("trajectory: dump"))[len("trajectory: dump "):])[k]
            for k in ("x", "y"))
    row, col = int((y - bed.origin[1]) / bed.resolution), int((x - bed.origin[0]) / bed.resolution)
    near = (slice(max(row - 3, 0), row + 4), slice(max(col - 3, 0), col + 4))
    assert np.nanmax(after.data[near] - bed.data[near]) > 0.005  # the load lies where it was dumped


def test_shards_beyond_the_cores_are_refused(capsys, files, monkeypatch):
    """--shards / --plan-shards are at most the cores this process may use (the help says so): more processes
    would take turns on them, so a budget would buy fewer rollouts. One line naming the option, exit 2, before
    any model loads or anything connects."""
    import lgbnd.model.machine as machine

    monkeypatch.setattr(machine, "usable_cores", lambda: 2)
    terrain = ["--terrain", str(files / "bed.npz"), "--target", str(files / "bed.npz")]
    line = one_line_error(capsys, "plan", *terrain, "--budget", "1", "--shards", "3", mentions="--shards 3")
    assert "give 1 to 2, the CPU cores this process may use" in line, line
    one_line_error(capsys, "plan", *terrain, "--planner", "heuristic", "--shards", "3", mentions="--shards 3")
    line = one_line_error(capsys, "worker", "--redis", "redis://127.0.0.1:1/0", "--runner", "synthetic", "--model", "m",
                          "--plan-shards", "3", mentions="--plan-shards 3")
    assert "give 1 to 2" in line, line
    rc, out, err = run(capsys, "plan", *terrain, "--planner", "heuristic", "--shards", "2")
    assert rc in (0, 1), err  # as many shards as cores are fine
    one_line_error(capsys, "eval", "plan", "--shards", "3", "--out", str(files / "run"), mentions="--shards 3")
    assert not (files / "run").exists()  # refused before any trial
