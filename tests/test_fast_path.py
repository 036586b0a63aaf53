"""The CPU fast path (issue 12) computes today's step: tested against the frozen copy in lgbnd.model.reference.

"Within 1e-6" below means max |new - reference| <= 1e-6 * max |reference| over the tensor.
That holds on the shipped checkpoint (measured 1e-7..4e-7). Random untrained models sit at
fp32's noise floor: the reference itself is 5e-7..1e-6 away from an fp64 evaluation, and the
fast path as close or closer, so there the two fp32 results are allowed 2e-6 apart and the
fast path must be as near to fp64 as the reference.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import bumpy_heightmap, random_model, scoop_path
from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.model.features import estimate_normals, smallest_eigenvectors
from lgbnd.model.graph import knn_graph, knn_graph_and_neighbours
from lgbnd.model.machine import cpu_flags
from lgbnd.model.reference import reference_estimate_normals, reference_gnn_forward, reference_prepare, reference_step
from lgbnd.model.rollout import _pack, working_set
from lgbnd.model.terrain import TerrainStore

ROOT = Path(__file__).resolve().parent.parent
LEGACY = ROOT / "tests" / "fixtures" / "lgbnd-sapien-v0"  # saved by the code before the fast path and the v1 recipe
SHIPPED = ROOT / "models" / "lgbnd-sapien-v1"  # the default checkpoint (carried-load prior)
RTOL = 1e-6
RTOL_RANDOM = 2e-6


def assert_close(new: torch.Tensor, ref: torch.Tensor, rtol: float = RTOL) -> None:
    scale = ref.abs().max().item()
    assert scale > 0
    err = (new - ref).abs().max().item()
    assert err <= rtol * scale, f"max error {err:.3e} > {rtol:g} * {scale:.3e}"


def _covariances(points: torch.Tensor) -> torch.Tensor:
    rel = points - points.mean(1, keepdim=True)
    return torch.einsum("npi,npj->nij", rel, rel) / points.shape[1]


def test_smallest_eigenvectors_match_eigh_where_well_posed():
    torch.manual_seed(0)
    x = torch.randn(4000, 13, 3, dtype=torch.float64)
    rotations = torch.linalg.qr(torch.randn(4000, 3, 3, dtype=torch.float64))[0]
    cases = {
        "random": _covariances(x),
        "flat": _covariances(x * torch.tensor([1.0, 1.0, 1e-3], dtype=torch.float64)),
        "planar": _covariances(torch.cat([x[..., :2], torch.zeros_like(x[..., :1])], -1)),
        "disc (two equal largest)": rotations @ torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)) @ rotations.mT,
        "close gap": rotations @ torch.diag(torch.tensor([1.0, 1e-3, 0.0], dtype=torch.float64)) @ rotations.mT,
    }
    for name, cov in cases.items():
        vec, well_posed = smallest_eigenvectors(cov)
        assert well_posed.all(), name
        ref = torch.linalg.eigh(cov)[1][:, :, 0]
        err = torch.minimum((vec - ref).norm(dim=-1), (vec + ref).norm(dim=-1)).max().item()
        assert err < 1e-10, (name, err)
    # ill-posed: collinear, duplicate (zero) and isotropic covariances are flagged, not guessed
    degenerate = torch.cat([
        _covariances(x[..., :1] * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)),
        torch.zeros(5, 3, 3, dtype=torch.float64),
        torch.eye(3, dtype=torch.float64).expand(5, 3, 3) * 2.5,
    ])
    assert not smallest_eigenvectors(degenerate)[1].any()


def _cloud(kind: str, n: int = 300, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    if kind == "random":
        p = rng.uniform(0, 0.1, (n, 3))
    elif kind == "planar grid":  # symmetric neighbourhoods: points at their centroid
        g = np.arange(18) * 0.01
        p = np.stack(np.meshgrid(g, g, [0.05]), -1).reshape(-1, 3)
    elif kind == "collinear":
        p = np.outer(rng.uniform(0, 0.3, n), [1.0, 0.5, 0.2])
    else:  # duplicates: clusters of identical points
        p = np.repeat(rng.uniform(0, 0.1, (n // 6, 3)), 6, axis=0)
    return torch.from_numpy(p).float()


@pytest.mark.parametrize("kind", ["random", "planar grid", "collinear", "duplicates"])
def test_normals_match_the_eigh_reference(kind):
    pos = _cloud(kind)
    batch = torch.zeros(len(pos), dtype=torch.long)
    batch[len(pos) // 2 :] = 1
    new = estimate_normals(pos, batch, 12, 0.03)
    ref = reference_estimate_normals(pos, batch, 12, 0.03)
    assert (ref.norm(dim=-1) > 0).sum() > len(pos) // 2  # most points have a normal
    torch.testing.assert_close(new, ref, rtol=0, atol=RTOL)


def test_one_search_gives_both_graphs():
    rng = np.random.default_rng(3)
    pos = torch.from_numpy(rng.uniform(0, 0.12, (900, 3))).float()
    batch = torch.from_numpy(np.repeat(np.arange(3), 300))
    is_tool = torch.from_numpy(rng.uniform(size=900) < 0.15)
    for (radius, k), (n_radius, n_k) in [((0.03, 8), (0.03, 12)), ((0.02, 10), (0.035, 6))]:
        (s, r), (ns, nr) = knn_graph_and_neighbours(pos, batch, radius, k, is_tool, n_radius, n_k)
        torch.testing.assert_close((s, r), knn_graph(pos, batch, radius, k, is_tool), rtol=0, atol=0)
        terrain = (~is_tool).nonzero().squeeze(1)
        ts, tr = knn_graph(pos[terrain], batch[terrain], n_radius, n_k)
        torch.testing.assert_close((ns, nr), (terrain[ts], terrain[tr]), rtol=0, atol=0)
        assert len(ns) > 3 * len(terrain)


_CPU_HAS_AVX2 = {"avx2", "fma"} <= cpu_flags()  # lgbnd.model.fused's builds are -march=native
_CPU_HAS_AVX512 = "avx512f" in cpu_flags()


def _compiled_kernels(otherwise: str):
    """lgbnd.model.fused's compiled module; the test fails without it under CI=true (g++ and ninja are on the CI
    machine) and is skipped elsewhere, where ``otherwise`` is the only path."""
    from lgbnd.model.fused import cpu_kernels

    kernels = cpu_kernels()
    if kernels is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("the compiled CPU kernels did not build (g++ and ninja are on the CI machine)")
        pytest.skip(f"no compiler here: {otherwise} is the only one")
    return kernels


def test_the_compiled_neighbourhood_moments_are_the_torch_ones(monkeypatch):
    """lgbnd.model.fused's one-pass sums behind the normals give exactly the torch code's values (the same float32
    operations in index_add_'s order), for a step's graph and for a shuffled, unsorted one."""
    import lgbnd.model.features
    from lgbnd.model.features import neighbourhood_moments

    _compiled_kernels("the torch code")
    rng = np.random.default_rng(5)
    pos = torch.from_numpy(rng.uniform(0, 0.1, (900, 3))).float()
    batch = torch.from_numpy(np.repeat(np.arange(3), 300))
    senders, receivers = knn_graph(pos, batch, 0.03, 12)
    shuffled = torch.from_numpy(rng.permutation(senders.shape[0]))
    for graph in ((senders, receivers), (senders[shuffled], receivers[shuffled])):
        compiled = neighbourhood_moments(pos, *graph)
        with monkeypatch.context() as patch:
            patch.setattr(lgbnd.model.features, "cpu_kernels", lambda: None)
            torch_code = neighbourhood_moments(pos, *graph)
        assert compiled[0].max() > 5  # real neighbourhoods
        for a, b in zip(compiled, torch_code):
            assert torch.equal(a, b)


def test_the_compiled_eigenvectors_are_the_torch_ones(monkeypatch):
    """lgbnd.model.fused's closed-form eigenvectors do the torch code's operations row by row: the same
    well-posed flags and vectors within one float64 rounding (acos and cos differ by an ulp), also on
    degenerate rows (zero, isotropic, collinear)."""
    import lgbnd.model.features
    from lgbnd.model.features import _smallest_eigenvectors

    _compiled_kernels("the torch code")
    rng = np.random.default_rng(6)
    pts = torch.from_numpy(rng.normal(size=(2000, 13, 3)) * np.array([1.0, 0.7, 0.05]))
    rel = pts - pts.mean(1, keepdim=True)
    cov = torch.einsum("nki,nkj->nij", rel, rel) / 13
    line = torch.outer(torch.tensor([1.0, 2.0, 0.5]), torch.tensor([1.0, 2.0, 0.5]))
    cov = torch.cat([cov, torch.zeros(1, 3, 3), torch.eye(3)[None], line[None]])
    upper = cov.reshape(-1, 9)[:, [0, 1, 2, 4, 5, 8]].contiguous()
    compiled = _smallest_eigenvectors(upper)
    monkeypatch.setattr(lgbnd.model.features, "cpu_kernels", lambda: None)
    torch_code = _smallest_eigenvectors(upper)
    assert torch.equal(compiled[1], torch_code[1]) and not compiled[1][-3:].any() and compiled[1][:-3].all()
    torch.testing.assert_close(compiled[0], torch_code[0], rtol=0, atol=1e-15)


def test_the_grid_search_gives_the_kd_trees_graphs(monkeypatch):
    """With the step's layout (terrain first, then tool), lgbnd.model.fused's C++ grid search answers
    knn_graph_and_neighbours: the same graphs, edge for edge, as the KD-tree path."""
    import lgbnd.model.graph
    kernels = _compiled_kernels("the KD-tree path")
    rng = np.random.default_rng(4)
    batch = torch.from_numpy(np.r_[np.repeat(np.arange(3), 280), np.repeat(np.arange(3), 40)])
    pos = torch.from_numpy(rng.uniform(0, 0.12, (960, 3))).float()
    is_tool = torch.arange(960) >= 840
    for (radius, k), (n_radius, n_k), tool in [((0.03, 8), (0.03, 12), is_tool), ((0.02, 10), (0.035, 6), is_tool),
                                               ((0.03, 8), (0.03, 12), torch.zeros(960, dtype=torch.bool))]:
        shifted = lgbnd.model.graph._packed_coordinates(pos, batch, max(radius, n_radius))
        assert len(kernels.knn_step_graphs(torch.from_numpy(shifted), int((~tool).sum()), radius, k,
                                           n_radius, n_k, 1 << 22)) == 4  # the grid search ran
        grid = knn_graph_and_neighbours(pos, batch, radius, k, tool, n_radius, n_k)
        with monkeypatch.context() as m:
            m.setattr(lgbnd.model.graph, "cpu_kernels", lambda: None)
            trees = knn_graph_and_neighbours(pos, batch, radius, k, tool, n_radius, n_k)
        assert len(grid[0][0]) > 4 * 840 and len(grid[1][0]) > 3 * 840
        for ours, theirs in zip(grid, trees):
            torch.testing.assert_close(ours, theirs, rtol=0, atol=0)


def _windows(store: TerrainStore, count: int, history: int) -> np.ndarray:
    """(count, H+2, 6) windows of scoops dragging through the bed at different spots and headings."""
    out = []
    for i in range(count):
        yaw = -2.0 + 1.3 * i
        path = scoop_path(x=0.16 + 0.02 * (i % 4), y=0.2 - 0.02 * (i % 3), yaw=yaw, steps=history + 1, z=0.05)
        out.append(path)
    return np.stack(out)


def _batch(model, count: int):
    store = TerrainStore.from_heightmap(bumpy_heightmap(20), depth=0.04, density=5e5, seed=2)
    windows = _windows(store, count, model.history)
    ids = [working_set(store, w[-2:], model.proposer.reach) for w in windows]
    return _pack([store.positions[i] for i in ids], [store.history(i) for i in ids], "cpu"), torch.from_numpy(windows)


@pytest.mark.parametrize("model_name", ["legacy", "shipped", "random", "random z"])
def test_step_matches_todays_step(model_name):
    if model_name in ("legacy", "shipped"):
        model = load_checkpoint(LEGACY if model_name == "legacy" else SHIPPED).eval()
    else:
        model = random_model("geo", node_features="z" if model_name == "random z" else "normals", diameter=0.12)
    state, windows = _batch(model, 5)
    with torch.no_grad():
        new_g, ref_g = model.prepare(state, windows), reference_prepare(model, state, windows)
    torch.testing.assert_close((new_g.senders, new_g.receivers), (ref_g.senders, ref_g.receivers), rtol=0, atol=0)
    assert_close(new_g.node_x, ref_g.node_x)
    new, ref = model.step(state, windows), reference_step(model, state, windows)
    assert torch.equal(new.active, ref.active) and len(ref.active) > 100
    rtol = RTOL if model_name in ("legacy", "shipped") else RTOL_RANDOM
    assert_close(new.state.pos - state.pos, ref.state.pos - state.pos, rtol)
    assert_close(new.state.hist, ref.state.hist, rtol)


@pytest.mark.parametrize("chunk", [None, 100])  # the whole edge set at once, and in slices
def test_gnn_matches_reference_with_gradients(monkeypatch, chunk):
    import lgbnd.model.gnn

    if chunk:
        monkeypatch.setattr(lgbnd.model.gnn, "EDGE_CHUNK", chunk)
    model = random_model("geo", diameter=0.12, seed=4)
    state, windows = _batch(model, 3)
    with torch.no_grad():
        g = model.prepare(state, windows)
    args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
    with torch.no_grad():
        new, ref = model.gnn(*args), reference_gnn_forward(model.gnn, *args)
        exact = reference_gnn_forward(model.gnn.double(), *(a.double() if a.is_floating_point() else a for a in args))
        model.gnn.float()
    assert_close(new, ref, RTOL_RANDOM)
    assert (new - exact).abs().max() <= 1.25 * (ref - exact).abs().max()
    model.train()

    def gradients(forward, inputs) -> dict:
        model.zero_grad()
        out = forward(*inputs)
        (out.square().mean() + out[:, 0].sum()).backward()
        return {k: p.grad.clone() for k, p in model.gnn.named_parameters()}

    grads = [gradients(model.gnn, args), gradients(lambda *a: reference_gnn_forward(model.gnn, *a), args)]
    model.gnn.double()
    exact = gradients(lambda *a: reference_gnn_forward(model.gnn, *a),
                      tuple(a.double() if a.is_floating_point() else a for a in args))
    model.gnn.float()
    # Each parameter's gradient against fp64, as a relative L2 error. Both fp32 paths are ~4e-6 off,
    # except where a pre-activation within fp32 noise of 0 lands on the other side of a ReLU in one
    # path's summation order: its upstream gradients then all shift a little (this seed on an AMD EPYC:
    # 2.2e-4 for the current path against 3.7e-6 for the reference; seeds 5 and 7: 4.3e-6 and 2.0e-5).
    # A wrong backward is off by 1e-2 and more.
    for name, ref in grads[1].items():
        err = float((grads[0][name].double() - exact[name]).norm() / exact[name].norm())
        ref_err = float((ref.double() - exact[name]).norm() / exact[name].norm())
        assert err <= max(1e-3, 1.25 * ref_err), f"{name}: {err:.3e} from fp64 (relative L2), reference {ref_err:.3e}"


def test_the_decoder_is_the_eager_module_bit_for_bit():
    """The inference decoder (``run_mlp``) gives exactly what ``nn.Sequential`` gives, at every row
    count: oneDNN's fused linear, used here before, differed in the last bit for the 3-wide output
    layer (and rebuilt its primitive for every new row count)."""
    from lgbnd.model.gnn import run_mlp

    decoder = load_checkpoint(SHIPPED).gnn.decoder
    with torch.no_grad():
        for rows in (1, 7, 300, 301, 2049):
            x = torch.randn(rows, decoder[0].in_features, generator=torch.Generator().manual_seed(rows))
            assert torch.equal(run_mlp(decoder, x), decoder(x))


def test_gnn_outputs_skips_only_what_the_tool_rows_need():
    """``outputs=n`` (the terrain rows) gives the first n rows of the full forward, with the same
    gradients, and falls back to the full computation when the receivers are not sorted."""
    model = random_model("geo", diameter=0.12, seed=5)
    state, windows = _batch(model, 3)
    with torch.no_grad():
        g = model.prepare(state, windows)
    n = g.active.shape[0]
    assert int((g.receivers >= n).sum()) > 0  # some edges go into tool nodes: there is something to skip
    args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
    shuffled = torch.randperm(g.senders.shape[0], generator=torch.Generator().manual_seed(0))
    unsorted = (g.node_x, g.node_class, g.edge_x[shuffled], g.senders[shuffled], g.receivers[shuffled])
    with torch.no_grad():
        full = model.gnn(*args)
        assert model.gnn(*args, outputs=n).shape == (n, 3)
        assert_close(model.gnn(*args, outputs=n), full[:n], RTOL_RANDOM)
        assert_close(model.gnn(*unsorted, outputs=n), full[:n], RTOL_RANDOM)
    model.train()
    grads = []
    for outputs in (None, n):
        model.zero_grad()
        out = model.gnn(*args, outputs=outputs)[:n]
        (out.square().mean() + out[:, 0].sum()).backward()
        grads.append({k: p.grad.clone() for k, p in model.gnn.named_parameters()})
    for name, ref in grads[0].items():
        assert_close(grads[1][name], ref, rtol=1e-4)


def test_bf16_is_opt_in_and_close_to_fp32():
    """precision="bf16" really runs the GNN's products in bfloat16 (different rounding from fp32,
    the fused fp32 kernel bypassed) and stays within bf16's error on one step; fp32 is the default."""
    model = load_checkpoint(SHIPPED).eval()
    assert model.precision == "fp32"
    state, windows = _batch(model, 3)
    exact = model.step(state, windows)
    model.precision = "bf16"
    low = model.step(state, windows)
    assert torch.equal(low.active, exact.active) and len(exact.active) > 100
    moved_exact, moved_low = exact.state.pos - state.pos, low.state.pos - state.pos
    assert low.state.hist.dtype == torch.float32 and moved_low.dtype == torch.float64
    err = (moved_low - moved_exact).abs().max().item()
    scale = moved_exact.abs().max().item()
    assert 1e-6 * scale < err <= 0.03 * scale, (err, scale)  # bf16 has an 8-bit mantissa: ~0.4% per product
    assert model.with_proposer(model.roi_config).precision == "bf16"
    model.precision = "fp16"
    with pytest.raises(ValueError, match="precision must be one of"):
        model.step(state, windows)


@pytest.mark.parametrize("native", [False, True])
def test_bf16_on_a_cpu_without_bfloat16_instructions_warns_once(monkeypatch, caplog, native):
    """Emulated bfloat16 is many times slower than fp32 (docs/performance.md): the first bf16 step on such a
    CPU says so in the log, later ones stay quiet; where the CPU has AMX or AVX-512 BF16 nothing is said."""
    import lgbnd.model.dynamics

    monkeypatch.setattr(lgbnd.model.dynamics, "cpu_multiplies_bf16", lambda: native)
    monkeypatch.setattr(lgbnd.model.dynamics, "_warned_emulated_bf16", False)
    model = random_model("geo", diameter=0.12, seed=4)
    state, windows = _batch(model, 1)
    model.precision = "bf16"
    with caplog.at_level("WARNING", logger="lgbnd.model.dynamics"):
        model.step(state, windows)
        model.step(state, windows)
    warned = [r for r in caplog.records if "slower than fp32" in r.getMessage()]
    assert len(warned) == (0 if native else 1)


def test_bf16_on_amx_runs_the_fused_tile_kernel_closer_than_autocast(monkeypatch):
    """On a CPU with AMX, bf16 runs the fused MLPs with bfloat16 tile products (lgbnd.model.fused.mlp_rows_bf16):
    one step is nearer fp32 than torch's bf16 autocast of the same GNN, and really another computation."""
    import lgbnd.model.gnn
    from lgbnd.model.fused import cpu_kernels

    kernels = cpu_kernels()
    if kernels is None or not kernels.has_mlp_rows_bf16():
        pytest.skip("no AMX on this CPU (or no compiler): bf16 runs as torch autocast")
    model = load_checkpoint(SHIPPED).eval()
    state, windows = _batch(model, 4)
    moved = {}
    for name, precision in (("fp32", "fp32"), ("tiles", "bf16"), ("autocast", "bf16")):
        if name == "autocast":  # no fused kernels: predict_normalized falls back to autocast
            monkeypatch.setattr(lgbnd.model.gnn, "kernels_for", lambda x: None)
        model.precision = precision
        out = model.step(state, windows)
        moved[name] = out.state.pos - state.pos
    scale = moved["fp32"].abs().max().item()
    err = {k: (moved[k] - moved["fp32"]).abs().max().item() for k in ("tiles", "autocast")}
    assert 1e-6 * scale < err["tiles"] < err["autocast"] <= 0.03 * scale, (err, scale)


_FAULTS_PER_STEP = """
import resource, sys
sys.path.insert(0, {tests!r})
from lgbnd.model.checkpoint import load_checkpoint
from lgbnd.model.machine import keep_freed_memory
from test_fast_path import SHIPPED, _batch
model = load_checkpoint(SHIPPED).eval()  # sets the allocator unless LGBND_KEEP_FREED_MEMORY=0
state, windows = _batch(model, 1)
model.step(state, windows)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    model.step(state, windows)
print(keep_freed_memory(), (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_kept_freed_memory_stops_the_steps_page_faults():
    """Loading a checkpoint has glibc keep freed blocks, so a repeated step stops faulting its tensors'
    memory in; LGBND_KEEP_FREED_MEMORY=0 leaves the allocator alone. Measured on the eager round (the
    fused kernels off), whose (edges, hidden) temporaries are the allocator's hardest case."""
    code = _FAULTS_PER_STEP.format(tests=str(ROOT / "tests"))
    runs = {}
    for flag in ("1", "0"):
        env = {**os.environ, "LGBND_KEEP_FREED_MEMORY": flag, "LGBND_FUSED_KERNELS": "0"}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                             cwd=ROOT).stdout.split()
        runs[flag] = (out[0] == "True", float(out[1]))
    assert runs["1"][0] and not runs["0"][0]
    assert runs["0"][1] > 200, runs  # glibc's default hands the step's blocks back and faults them in again
    assert runs["1"][1] < 0.2 * runs["0"][1], runs


def test_fused_round_matches_the_eager_round(monkeypatch):
    """The fused CPU kernels (lgbnd.model.fused) give the eager round's result within float rounding; without
    them (no compiler, or LGBND_FUSED_KERNELS=0) the eager round runs. CI has g++ and ninja: built there."""
    import lgbnd.model.gnn
    kernels = _compiled_kernels("the eager round")
    model = load_checkpoint(SHIPPED).eval()
    state, windows = _batch(model, 4)
    with torch.no_grad():
        g = model.prepare(state, windows)
        args = (g.node_x, g.node_class, g.edge_x, g.senders, g.receivers)
        fused = model.gnn(*args, outputs=g.active.shape[0])  # whole MLPs in one pass, where AVX-512 or AVX2 is
        with monkeypatch.context() as patch:  # the AVX2 kernel, also where the default is the AVX-512 one
            patch.setattr(lgbnd.model.gnn, "mlp_kernel", lambda kernels: kernels.mlp_rows_avx2)
            avx2 = model.gnn(*args, outputs=g.active.shape[0]) if _CPU_HAS_AVX2 else None
        monkeypatch.setattr(lgbnd.model.gnn, "FUSED_WIDTH", 0)  # no whole-MLP kernel: the two loops around oneDNN
        two_loops = model.gnn(*args, outputs=g.active.shape[0])
        monkeypatch.setattr(lgbnd.model.gnn, "EDGE_CHUNK", 100)  # several slices, each scattering into shared receivers
        sliced = model.gnn(*args, outputs=g.active.shape[0])
        monkeypatch.setattr(lgbnd.model.gnn, "kernels_for", lambda x: None)
        eager = model.gnn(*args, outputs=g.active.shape[0])
    if kernels.has_mlp_rows():
        assert not torch.equal(fused, two_loops)  # really another computation
    if _CPU_HAS_AVX512:
        assert not torch.equal(fused, avx2)
    for other in (fused, two_loops, sliced) + ((avx2,) if _CPU_HAS_AVX2 else ()):
        assert not torch.equal(other, eager)
        assert_close(other, eager)
