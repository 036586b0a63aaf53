"""One implementation of each shared conversion, and the paths that must agree through it (fast)."""

import numpy as np
import pytest

from lgbnd.plan import Carried, entry_surface
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import rotation_matrices
from lgbnd.model.trajectory import trajectory_poses
from lgbnd_client import predict_request
from lgbnd_client.wire import PoseMsg, poses_to_array, poses_to_msgs
from lgbnd_service.config import Settings
from lgbnd_service.engine import terrain_cloud, trajectory_path
from lgbnd_types import (
    ENTRY_RADIUS,
    Grid,
    Heightmap,
    Pose,
    TrajectoryParams,
    euler_to_quaternion,
    fill_count,
    heightmap_to_particles,
    particles_to_heightmap,
    surface_height,
)


def bumpy(n: int = 16, res: float = 0.025) -> Heightmap:
    x = np.linspace(0, 3, n)
    data = 0.05 + 0.01 * np.sin(2 * x)[None] * np.cos(x)[:, None]
    data[0, :3] = np.nan
    return Heightmap(data.astype(np.float32), res, (1.5, -0.25))


def test_predict_and_plan_turn_the_same_parameters_into_the_same_pose():
    """/v1/predict (engine.trajectory_path) and /v1/plan (the planners' entry_surface) share one surface rule."""
    hm = bumpy()
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = hm.extent
    store = None
    for _ in range(40):
        values = dict(x=rng.uniform(x0 + 0.02, x1 - 0.02), y=rng.uniform(y0 + 0.02, y1 - 0.02), yaw=rng.uniform(-3, 3),
                      depth=0.02, attack=0.3, drag_length=0.1, drag_dz=0.0, curl=0.8, lift=0.03)
        params = TrajectoryParams.from_dict("pds", values)
        req = predict_request(hm, params, density=2e5, seed=3)
        if store is None:  # the terrain both endpoints fill from the heightmap
            cloud, _ = terrain_cloud(req.terrain, Settings(), fill_density=2e5)
            store = TerrainStore(cloud.positions)
        predicted = trajectory_path(req, cloud.positions, Settings())
        planned = trajectory_poses(params, entry_surface(store, values["x"], values["y"], fallback=np.nan))
        np.testing.assert_array_equal(predicted, planned)


def test_the_surface_rule_leaves_held_material_out_and_falls_back_only_off_the_terrain():
    pos = np.array([[0.0, 0.0, 0.05], [0.01, 0.0, 0.12], [0.0, 0.02, 0.06], [0.5, 0.5, 0.3]])
    store = TerrainStore(pos)
    assert surface_height(pos, 0.0, 0.0) == store.surface_height(0.0, 0.0) == pytest.approx(0.12)
    held = Carried(np.array([1]), np.zeros(6))  # the 12 cm particle sits in the scoop
    assert entry_surface(store, 0.0, 0.0, fallback=-1.0, carried=held) == pytest.approx(0.06)
    assert np.isnan(surface_height(pos, 0.2, 0.2)) and entry_surface(store, 0.2, 0.2, fallback=-1.0) == -1.0
    assert surface_height(pos, 0.0, 0.0 - ENTRY_RADIUS + 0.02) == pytest.approx(0.12)


def test_grid_renders_as_particles_to_heightmap_and_covers_clouds():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.2, 0.3, 0.0], [0.2, 0.6, 0.1], (400, 3))
    grid = Grid.covering(pts, 0.02)
    hm = particles_to_heightmap(pts, grid.resolution, grid.origin, grid.shape)
    np.testing.assert_array_equal(grid.render(pts), hm.data)
    assert Grid.of(hm) == grid == hm.grid
    assert (grid.lo <= pts[:, :2].min(0)).all() and (grid.hi >= pts[:, :2].max(0)).all()
    snapped = Grid.covering(pts, 0.0125, margin=0.25, snap=True)
    assert np.allclose(np.round(np.asarray(snapped.origin) / 0.0125), np.asarray(snapped.origin) / 0.0125)


@pytest.mark.parametrize("density", [1e4, 2e5, 5e5, 3e6])
def test_fill_count_is_what_filling_makes(density):
    hm = bumpy()
    assert fill_count(hm, 0.04, density) == len(
        heightmap_to_particles(hm, 0.04, density))


def test_one_euler_to_quaternion_for_sapien_and_foxglove():
    rng = np.random.default_rng(2)
    for yaw, pitch, roll in rng.uniform(-3, 3, (20, 3)):
        q = euler_to_quaternion(yaw, pitch, roll)
        w, x, y, z = q
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(r, rotation_matrices(yaw, pitch, roll), atol=1e-12)
        assert q.xyzw == (x, y, z, w)


def test_pose_messages_round_trip():
    poses = np.random.default_rng(3).normal(size=(5, 6))
    msgs = poses_to_msgs(poses)
    assert all(isinstance(m, PoseMsg) for m in msgs)
    np.testing.assert_array_equal(poses_to_array(msgs), poses)
    np.testing.assert_array_equal(poses_to_array(poses_to_msgs([Pose.from_array(p) for p in poses])), poses)
    assert poses_to_array([]).shape == (0, 6)


def _readme_section(title: str) -> str:
    """The python block of README.md's section ``title``."""
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_sdk_alone_reads_terrain_files_and_its_async_client_has_every_method(tmp_path):
    """`AsyncClient` lacked `wait_plan` (the README says it has the same methods as `Client`); an SDK-only
    install could not read `lgbnd terrain` files; the README's SDK example runs as written."""
    import asyncio
    import contextlib
    import inspect
    import io
    import subprocess
    import sys

    import torch

    from lgbnd.model.checkpoint import save_checkpoint
    from lgbnd.model.dynamics import LGBND
    from lgbnd.sim.beds import bumpy_bed
    from lgbnd.sim.episode import generator_motions
    from lgbnd_client import AsyncClient, Client
    from lgbnd_service.server import running_server
    from lgbnd_types import VERDICTS

    def methods(cls, leave_out: str) -> set[str]:
        return {n for n, f in inspect.getmembers(cls, inspect.isfunction) if not n.startswith("_")} - {leave_out}

    assert methods(AsyncClient, "aclose") == methods(Client, "close")
    assert all(inspect.iscoroutinefunction(getattr(AsyncClient, n)) for n in methods(AsyncClient, "aclose"))

    # the reader with neither the core nor torch importable: what `pip install ./client` has
    from lgbnd.io import save_heightmap

    save_heightmap(bumpy_bed(3), tmp_path / "bed.npz")
    sdk_only = ("import sys; sys.modules['lgbnd'] = sys.modules['torch'] = None\n"
                "from lgbnd_client import load_heightmap\n"
                f"hm = load_heightmap({str(tmp_path / 'bed.npz')!r}); print(hm.shape, hm.resolution)")
    read = subprocess.run([sys.executable, "-c", sdk_only], capture_output=True, text=True)
    assert read.returncode == 0 and read.stdout.strip() == "(32, 32) 0.0125", read.stderr

    torch.manual_seed(0)
    save_checkpoint(LGBND(terrain_density=2e5, trained_motions=generator_motions(1)), tmp_path / "models" / "tiny")
    # the README's example plans with the server's default budget: here a short one (a random-weight model)
    with running_server(Settings(models_dir=tmp_path / "models", max_plan_budget_s=30.0, plan_budget_s=0.5)) as url:
        example = _readme_section("The SDK in ten lines").replace("http://127.0.0.1:8000", url)
        assert "budget=" not in example.split("c.plan(")[1].split(")")[0]
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            exec(compile(example, "README.md", "exec"), {})
        assert printed.getvalue().split()[0] in VERDICTS, printed.getvalue()

        async def job() -> tuple:
            async with AsyncClient(url) as c:
                hm = bumpy_bed(3)
                started = await c.start_plan(hm, Heightmap(hm.data - 0.01, hm.resolution), budget=30.0,
                                             batch_size=2, iterations=1, seed=1)
                return started, await c.wait_plan(started.id, poll=0.05)

        started, plan = asyncio.run(job())
        assert started.state in ("queued", "running") and plan.verdict in VERDICTS and plan.iterations == 1


def _wire_fields(model, seen=None) -> set[str]:
    """Every field name of a request model and of the request models inside it."""
    import typing

    from pydantic import BaseModel

    seen = set() if seen is None else seen
    names = set()
    for name, info in model.model_fields.items():
        names.add(name)
        stack = [info.annotation]
        while stack:  # look inside Optional[...], list[...], unions
            t = stack.pop()
            if isinstance(t, type) and issubclass(t, BaseModel):
                if t not in seen:
                    seen.add(t)
                    names |= _wire_fields(t, seen)
            else:
                stack.extend(typing.get_args(t))
    return names


def test_docs_api_names_every_request_field_and_its_curl_requests_run(tmp_path):
    """docs/api.md documents every field of the predict and plan requests (origin an object, tool_pose,
    ...); its bodies are valid requests, and its curl commands run against a server as written."""
    import json
    import re
    import shutil
    import subprocess
    from pathlib import Path

    import torch

    from lgbnd.model.checkpoint import save_checkpoint
    from lgbnd.model.dynamics import LGBND
    from lgbnd.sim.episode import generator_motions
    from lgbnd_client.wire import PlanRequest, PredictRequest
    from lgbnd_service.server import running_server

    page = (Path(__file__).resolve().parent.parent / "docs" / "api.md").read_text()
    for request in (PredictRequest, PlanRequest):
        undocumented = sorted(f for f in _wire_fields(request) if f"`{f}`" not in page and f"`output.{f}`" not in page)
        assert not undocumented, (request.__name__, undocumented)
    bodies = re.findall(r"<<'JSON'.*?\n(\{\n.*?)\nJSON\n", page, re.S)  # a heredoc's JSON, from its first "{"
    assert len(bodies) == 3
    PredictRequest.model_validate_json(bodies[0])
    assert PredictRequest.model_validate_json(bodies[1]).terrain.cloud is not None
    plan = PlanRequest.model_validate_json(bodies[2])
    assert plan.workspace is not None and plan.target.origin.x == 0.0  # the fields the examples show
    assert json.loads(bodies[2])["target"]["origin"] == {"x": 0.0, "y": 0.0}

    if shutil.which("curl") is None:
        pytest.skip("no curl here")
    torch.manual_seed(0)
    save_checkpoint(LGBND(terrain_density=2e5, trained_motions=generator_motions(1)), tmp_path / "models" / "tiny")
    blocks = re.findall(r"```bash\n(.*?)```", page, re.S)
    with running_server(Settings(models_dir=tmp_path / "models", max_plan_budget_s=30.0)) as url:
        for i, block in enumerate(blocks):
            ran = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", block.replace("http://127.0.0.1:8000", url)],
                                 cwd=tmp_path, capture_output=True, text=True, timeout=120)
            assert ran.returncode == 0 and "Traceback" not in ran.stderr, (i, block, ran.stdout, ran.stderr)
            if "tool_pose" in block:  # the holding example: a dump, then the refusal naming the field
                assert ran.stdout.split()[1] == "dump" and '"field":"tool_pose"' in ran.stdout, ran.stdout
