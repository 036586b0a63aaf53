"""Heuristic baseline planner after Yang et al. (paper Sec. V-D): volume maximisation by DP.

With an empty scoop it picks the axis-aligned scoop (yaw in {0, pi/2, pi, -pi/2}) whose
swept volume, intersected with the material above the target, improves the L1 to the
target the most; with a full scoop it dumps where that helps the L1 most (where material
is missing, or off the scored cells). It needs no
dynamics model: its own prediction is the current heightmap with the swept material
removed (or the held material spread into the dump footprint). It knows nothing about
settling, spill or flow, which is the point of the comparison in the paper.

Geometry of a scoop, on the target's grid (resolution ``res``):

* a *direction* (one of the four yaws) and a *lane*: a band of ``w = round(width/res)``
  grid lines across the direction (the scoop's width);
* a straight *tip line* ``z(k) = z_mid - s * (k - k_mid)`` over the columns ``k`` along the
  direction (``s`` metres per cell from a small set of grades, ``z_mid`` from a set of
  levels spanning the target and current heights);
* a *segment* of columns ``a .. b`` the tip is dragged through (``drag_length = (b-a) res``).

The scoop removes everything above the tip line in the lane cells of columns a..b. For
a cell of height h (NaN: the floor, i.e. nothing to remove) and target t, the L1 change
is exact: ``gain = |h - t| - |min(h, z) - t|`` (positive for excess above the target,
negative where the tip cuts below it); the volume taken in is ``max(0, h - z) * res^2``.
Per column, ``g[k]`` and ``v[k]`` sum these over the lane (gain only on scored cells).

DP (vectorised over all lanes and tip lines of a direction): ``G[l, k]`` is the gain of
the segment of ``l`` columns ending at column ``k`` and ``V[l, k]`` its volume::

    G[1, k] = g[k],   G[l, k] = G[l-1, k-1] + g[k]
    V[1, k] = v[k],   V[l, k] = V[l-1, k-1] + v[k]

for l up to the longest drag (0.30 m). A segment is feasible when its volume fits the
scoop (``V <= width * length * wall_height``), the entry depth below the surface lies in
[0, 0.08] m and the depth change in [-0.04, 0.04] m (the pds ranges). The answer is the
feasible (direction, lane, line, l, k) with the largest gain (ties: the shorter drag).
Cost: O(4 * lanes * lines * columns * l_max) additions.

The best segment becomes a pds trajectory (entry at the centre of column a in the lane's
middle, fixed attack / curl / lift); the prediction and score are then recomputed from
that trajectory's actual tip line (its depth is relative to the store's surface height
under the entry, as for every pds).
"""

from __future__ import annotations

import math
import time

import numpy as np

from lgbnd.planner import (
    DEFAULT_DEPTH,
    Grid,
    PlanResult,
    Workspace,
    as_store,
    carried_particles,
    check_state,
    current_heightmap,
    entry_surface,
    heightmap_l1,
    scored_cells,
)
from lgbnd.terrain import TerrainStore
from lgbnd.tool import ScoopGeometry
from lgbnd.trajectory import trajectory_poses
from lgbnd_types import PDS_PARAMS, Heightmap, TrajectoryParams

YAWS = (0.0, math.pi, math.pi / 2, -math.pi / 2)  # direction d of _view: +x, -x, +y, -y
GRADES = (-0.2, -0.1, 0.0, 0.1, 0.2)  # tip-line slope, metres of height per metre along the drag
DUMP_HEIGHT = 0.06  # m, tip above the surface when dumping: low, so the material lands where aimed
_SPEC = {s.name: s for s in PDS_PARAMS}


def _view(a: np.ndarray, d: int) -> np.ndarray:
    """Array seen with direction d along +columns (rows = lanes)."""
    return (a, a[:, ::-1], a.T, a.T[:, ::-1])[d]


def _unview(a: np.ndarray, d: int) -> np.ndarray:
    """Inverse of _view."""
    return (a, a[:, ::-1], a.T, a[:, ::-1].T)[d]


def _to_world(grid: Grid, d: int, row: float, col: float) -> tuple[float, float]:
    """World (x, y) of a (fractional, cell-centred) position (row, col) of direction d's view."""
    ny, nx = grid.shape
    ox, oy = grid.origin
    r = grid.resolution
    iy, ix = ((row, col), (row, nx - 1 - col), (col, row), (ny - 1 - col, row))[d]
    return ox + (ix + 0.5) * r, oy + (iy + 0.5) * r


def plan_heuristic(
    terrain: TerrainStore | Heightmap,
    target: Heightmap,
    *,
    mask: np.ndarray | None = None,
    state: str = "empty",
    scoop: ScoopGeometry | None = None,
    workspace: Workspace | None = None,
    tool_pose: np.ndarray | None = None,
    held_volume: float | None = None,
    levels: int = 24,
    attack: float = 0.2,
    curl: float = 1.2,
    lift: float = 0.05,
    empty_height: float | None = None,
    depth: float = DEFAULT_DEPTH,
    density: float | None = None,
) -> PlanResult:
    """The baseline's next trajectory (pds when ``state='empty'``, dump when ``'holding'``).

    ``held_volume`` (m^3) is what the scoop carries when dumping (default: half its
    capacity). Other arguments as for :func:`lgbnd.planner.plan_mppi`.
    """
    t0 = time.perf_counter()
    state = check_state(state)
    scoop = scoop or ScoopGeometry()
    store = as_store(terrain, depth, density)
    grid = Grid.of(target)
    cells = scored_cells(target, mask)
    ws = workspace or Workspace.of(target)
    carried = carried_particles(store, state, tool_pose, scoop)
    floor = float(store.positions[:, 2].min()) if empty_height is None else float(empty_height)
    now = current_heightmap(store, grid, carried)
    current = float(heightmap_l1(now, target.data, cells, floor))
    h = np.where(np.isnan(now), floor, now).astype(np.float64)
    t = np.asarray(target.data, np.float64)
    capacity = scoop.width * scoop.length * scoop.wall_height
    if state == "empty":
        params, pred = _best_scoop(store, grid, h, t, cells, ws, scoop, capacity, levels, floor, carried,
                                   attack, curl, lift)  # fmt: skip
        state_after = "holding"
    else:
        vol = 0.5 * capacity if held_volume is None else float(held_volume)
        params, pred = _best_dump(store, grid, h, t, cells, ws, scoop, vol, floor, carried)
        state_after = "empty"
    predicted = np.where(np.isnan(now) & (pred <= floor), np.nan, pred).astype(np.float32)
    score = float(heightmap_l1(predicted, t, cells, floor))
    z = entry_surface(store, params.values[0], params.values[1], floor, carried)
    return PlanResult(
        planner="heuristic",
        family=params.family,
        params=params,
        poses=trajectory_poses(params, z),
        predicted=grid.heightmap(predicted),
        score=score,
        current_score=current,
        rollouts=0,
        iterations=1,
        elapsed=time.perf_counter() - t0,
        history=[score],
        stopped_by="iterations",
        state_after=state_after,
        seed=None,
    )


def _best_scoop(store, grid, h, t, cells, ws, scoop, capacity, n_levels, floor, carried, attack, curl, lift):
    res = grid.resolution
    area = res * res
    w = max(1, int(round(scoop.width / res)))
    l_max = int(math.floor(_SPEC["drag_length"].high / res + 1e-9)) + 1
    lo = max(floor, float(t[cells].min()) - _SPEC["depth"].high)
    hi = float(h.max())
    z_levels = np.unique(np.concatenate([np.linspace(lo, hi, n_levels), np.quantile(t[cells], [0, 0.25, 0.5, 0.75, 1])]))
    z_levels = z_levels[z_levels >= floor]
    best = None  # (gain, -length, d, lane, z_mid, grade, a, b)
    for d in range(4):
        hv, tv, cv = _view(h, d), _view(t, d), _view(cells, d)
        n_rows, n_cols = hv.shape
        if n_rows < w:
            continue
        lanes = np.arange(n_rows - w + 1)
        band = np.arange(w)
        H = hv[lanes[:, None] + band]  # (L, w, C)
        T = tv[lanes[:, None] + band]
        S = cv[lanes[:, None] + band]
        k = np.arange(n_cols)
        kc = (n_cols - 1) / 2
        grades = np.array(GRADES) * res  # m per cell
        z = z_levels[:, None, None] - grades[None, :, None] * (k - kc)  # (Z, G, C)
        zb = z[None, :, :, None, :]  # (1, Z, G, 1, C)
        Hb, Tb, Sb = H[:, None, None], T[:, None, None], S[:, None, None]  # (L, 1, 1, w, C)
        cut = np.minimum(Hb, zb)
        gain = (np.where(Sb, np.abs(Hb - Tb) - np.abs(cut - Tb), 0.0)).sum(3) * area  # (L, Z, G, C)
        vol = np.maximum(Hb - zb, 0.0).sum(3) * area
        surf = H.max(1)[:, None, None, :]  # (L, 1, 1, C) surface at each entry column
        depth_at = surf - z[None]  # entry depth if the drag starts at column a
        ex, ey = _to_world(grid, d, lanes[:, None] + (w - 1) / 2, k[None, :])
        x_ok = (ex >= ws.x_min) & (ex <= ws.x_max) & (ey >= ws.y_min) & (ey <= ws.y_max)
        entry_ok = (depth_at >= 0) & (depth_at <= _SPEC["depth"].high) & x_ok[:, None, None, :]
        G, V = gain.copy(), vol.copy()
        for length in range(1, min(l_max, n_cols) + 1):
            if length > 1:  # the DP step: extend every segment ending at k-1 by column k
                G = G[..., :-1] + gain[..., length - 1:]
                V = V[..., :-1] + vol[..., length - 1:]
            # segments of `length` columns ending at k = length-1 .. C-1, starting at a = k-length+1
            a_idx = np.arange(G.shape[-1])
            dz = grades * (length - 1)  # extra depth gained over the drag
            ok = (V <= capacity) & entry_ok[..., a_idx] & (np.abs(dz) <= _SPEC["drag_dz"].high + 1e-12)[None, None, :, None]
            cand = np.where(ok, G, -np.inf)
            i = np.unravel_index(int(np.argmax(cand)), cand.shape)
            g = float(cand[i])
            if np.isfinite(g) and (best is None or g > best[0] + 1e-15):
                li, zi, gi, a = (int(v) for v in i)
                best = (g, d, int(lanes[li]), float(z_levels[zi]), float(grades[gi]), a, a + length - 1, kc)
    if best is None:
        raise ValueError("heuristic: no feasible axis-aligned scoop (is the terrain larger than the scoop?)")
    _, d, lane, z_mid, grade, a, b, kc = best
    x, y = _to_world(grid, d, lane + (w - 1) / 2, a)
    surface = entry_surface(store, x, y, floor, carried)
    z_a = z_mid - grade * (a - kc)
    drag_dz = grade * (b - a)
    values = dict(
        x=x, y=y, yaw=YAWS[d],
        depth=float(np.clip(surface - z_a, _SPEC["depth"].low, _SPEC["depth"].high)),
        attack=attack, drag_length=(b - a) * res,
        drag_dz=float(np.clip(drag_dz, _SPEC["drag_dz"].low, _SPEC["drag_dz"].high)),
        curl=curl, lift=lift,
    )  # fmt: skip
    params = TrajectoryParams.from_dict("pds", values)
    # prediction from the trajectory's actual tip line: z = surface - depth - drag_dz * s
    z_start = surface - values["depth"]
    hv = _view(h, d).copy()
    cols = np.arange(a, b + 1)
    frac = (cols - a) / max(b - a, 1)
    z_line = z_start - values["drag_dz"] * frac
    hv[lane : lane + w, a : b + 1] = np.minimum(hv[lane : lane + w, a : b + 1], z_line[None, :])
    return params, _unview(hv, d)


def _best_dump(store, grid, h, t, cells, ws, scoop, volume, floor, carried):
    """Dump where spreading the held volume over a scoop-sized window helps the L1 most.

    Where material is missing the fill lowers the error; over cells that are not scored
    (a spoil area) it costs nothing; elsewhere it raises the error. Ties go to the
    window with fewer scored cells.
    """
    res = grid.resolution
    ny, nx = h.shape
    w = min(max(1, int(round(scoop.width / res))), ny, nx)
    lift = volume / (w * w * res * res)  # the held volume spread evenly over the window
    change = np.where(cells, np.abs(h - t) - np.abs(h + lift - t), 0.0)

    def window_sums(a: np.ndarray) -> np.ndarray:
        c = np.pad(a, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
        return c[w:, w:] - c[:-w, w:] - c[w:, :-w] + c[:-w, :-w]  # (ny-w+1, nx-w+1)

    iy0, ix0 = np.meshgrid(np.arange(ny - w + 1), np.arange(nx - w + 1), indexing="ij")
    cx = grid.origin[0] + (ix0 + w / 2) * res
    cy = grid.origin[1] + (iy0 + w / 2) * res
    inside = (cx >= ws.x_min) & (cx <= ws.x_max) & (cy >= ws.y_min) & (cy <= ws.y_max)
    if not inside.any():
        raise ValueError("heuristic: no dump window inside the workspace")
    score = np.where(inside, window_sums(change) - 1e-9 * window_sums(cells.astype(float)), -np.inf)
    for flat in np.argsort(-score, axis=None, kind="stable"):
        iy, ix = np.unravel_index(int(flat), score.shape)
        if not np.isfinite(score[iy, ix]):
            break
        x, y = float(cx[iy, ix]), float(cy[iy, ix])
        params = TrajectoryParams.from_dict("dump", dict(x=x, y=y, height=DUMP_HEIGHT, yaw=0.0, pre_pitch=-0.6, post_pitch=1.2))
        if ws.admits(trajectory_poses(params, entry_surface(store, x, y, floor, carried)), scoop):
            out = h.copy()
            out[iy : iy + w, ix : ix + w] += lift
            return params, out
    raise ValueError("heuristic: no dump window keeps the scoop inside the workspace's tool box")
