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
feasible (direction, lane, line, l, k) with the largest gain, one per direction and
drag length (ties: the shorter drag); the tip must stay in the workspace along the whole
drag, and the scoop's footprint (at every pitch of the motion) inside the tool box.
Cost: O(4 * lanes * lines * columns * l_max) additions.

Each such segment becomes a pds trajectory (entry at the centre of column a in the
lane's middle, fixed attack / curl / lift) and is checked pose by pose against the
workspace (``Workspace.admits``); its prediction and score are recomputed from the
trajectory's actual tip line (its depth is relative to the store's surface height under
the entry, as for every pds). The plan is the candidate with the best recomputed score
if it beats doing nothing (``lgbnd.plan.scene.beats_doing_nothing``), else doing nothing.
:func:`heuristic_candidates` hands the ranked candidates to MPPI as proposals.
"""

from __future__ import annotations

import math
import time
from itertools import islice
from typing import Iterator

import numpy as np

from lgbnd.plan.result import Candidate, PlanDecision, decide
from lgbnd.plan.scene import (
    LocalFrame,
    DEFAULT_DEPTH,
    PlanningError,
    Workspace,
    beats_doing_nothing,
    carried_particles,
    check_state,
    entry_surface,
    planning_terrain,
    tool_path,
)
from lgbnd.model.terrain import TerrainStore
from lgbnd.model.tool import ScoopGeometry, tool_particles
from lgbnd.model.trajectory import trajectory_poses
from lgbnd_types import PDS_PARAMS, Grid, Heightmap, TrajectoryParams

YAWS = (0.0, math.pi, math.pi / 2, -math.pi / 2)  # direction d of _view: +x, -x, +y, -y
GRADES = (-0.2, -0.1, 0.0, 0.1, 0.2)  # tip-line slope, metres of height per metre along the drag
DUMP_HEIGHT = 0.06  # m, tip above the surface when dumping: low, so the material lands where aimed
MAX_CANDIDATES = 64  # ranked candidates whose prediction is recomputed
_SPEC = {s.name: s for s in PDS_PARAMS}


def _view(a: np.ndarray, d: int) -> np.ndarray:
    """Array seen with direction d along +columns (rows = lanes)."""
    return (a, a[:, ::-1], a.T, a.T[:, ::-1])[d]


def _unview(a: np.ndarray, d: int) -> np.ndarray:
    """Inverse of _view."""
    return (a, a[:, ::-1], a.T, a[:, ::-1].T)[d]


def _to_world(grid: Grid, d: int, row, col):
    """World (x, y) of (fractional, cell-centred) positions (row, col) of direction d's view."""
    ny, nx = grid.shape
    ox, oy = grid.origin
    r = grid.resolution
    iy, ix = ((row, col), (row, nx - 1 - col), (col, row), (ny - 1 - col, row))[d]
    return ox + (ix + 0.5) * r, oy + (iy + 0.5) * r


def _footprint(scoop: ScoopGeometry, attack: float, curl: float, lift: float) -> tuple[float, float, float, float]:
    """Along-heading extent of the scoop relative to the tip: (lo, hi) while dragging, (lo, hi) while curling/lifting.

    The heuristic's drags are axis-aligned with zero roll, so across the heading the scoop
    spans exactly +-width/2; along it, the extent depends only on the pitch.
    """
    params = TrajectoryParams.from_dict("pds", dict(x=0.0, y=0.0, yaw=0.0, depth=0.0, attack=attack, drag_length=0.0,
                                                    drag_dz=0.0, curl=curl, lift=lift))
    poses = trajectory_poses(params, 0.0)
    along = tool_particles(scoop.corner_points(), poses)[..., 0] - poses[:, :1]  # (T+1, 8)
    drag = along[poses[:, 4] == attack]
    return float(drag.min()), float(drag.max()), float(along.min()), float(along.max())


def _inside(x, y, box: tuple[float, float, float, float], tol: float = 1e-9):
    x0, x1, y0, y1 = box
    return (x >= x0 - tol) & (x <= x1 + tol) & (y >= y0 - tol) & (y <= y1 + tol)


class _Setup:
    """What both heuristic entry points derive from their input."""

    def __init__(self, terrain, target, mask, state, scoop, workspace, tool_pose, empty_height, depth, density,
                 reference):
        self.state = check_state(state)
        self.scoop = scoop or ScoopGeometry()
        # the store and scorer as MPPI builds them (one function): the same input, the same "now"
        self.store, self.scorer = planning_terrain(terrain, target, mask, depth=depth, density=density,
                                                   empty_height=empty_height, reference=reference)
        self.grid = self.scorer.grid
        self.ws = workspace or Workspace.of(target)
        self.carried = carried_particles(self.store, self.state, tool_pose, self.scoop)
        self.floor = self.scorer.empty_height
        self.now, self.current = self.scorer.now(self.store, self.carried)
        self.h = np.where(np.isnan(self.now), self.floor, self.now).astype(np.float64)
        self.t = np.asarray(target.data, np.float64)
        self.capacity = self.scoop.width * self.scoop.length * self.scoop.wall_height

    def ranked(self, levels, attack, curl, lift, held_volume) -> Iterator[tuple[TrajectoryParams, np.ndarray]]:
        """(trajectory, predicted heights) of the admitted candidates, best first by the DP's own measure."""
        if self.state == "empty":
            return _ranked_scoops(self, levels, attack, curl, lift)
        vol = 0.5 * self.capacity if held_volume is None else float(held_volume)
        return _ranked_dumps(self, vol)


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
    reference: Heightmap | None = None,
) -> PlanDecision:
    """The baseline's next trajectory (pds when ``state='empty'``, dump when ``'holding'``), or doing nothing.

    ``held_volume`` (m^3) is what the scoop carries when dumping (default: half its
    capacity). Other arguments as for :func:`lgbnd.plan.mppi.plan_mppi`, but for ``density``: the
    heuristic has no model, so a Heightmap terrain is filled at 5e5 per m^3 unless told; give it the
    model's ``fill_density`` (as ``lgbnd plan`` does) to plan on the particles MPPI plans on (the
    entry depth of every scoop is measured from their surface).
    """
    frame = LocalFrame.of(target) if isinstance(target, Heightmap) else None
    if frame is not None:  # a map frame far from 0: plan next to it, move the plan back
        return frame.decision_out(plan_heuristic(
            frame.terrain(terrain), frame.heightmap(target), mask=mask, state=state, scoop=scoop,
            workspace=frame.workspace(workspace), tool_pose=frame.poses(tool_pose), held_volume=held_volume,
            levels=levels, attack=attack, curl=curl, lift=lift, empty_height=empty_height, depth=depth,
            density=density, reference=frame.heightmap(reference)))
    t0 = time.perf_counter()
    s = _Setup(terrain, target, mask, state, scoop, workspace, tool_pose, empty_height, depth, density, reference)
    family = "pds" if s.state == "empty" else "dump"
    state_after = "holding" if family == "pds" else "empty"  # what its open-loop model assumes
    best: Candidate | None = None
    for params, pred in islice(s.ranked(levels, attack, curl, lift, held_volume), MAX_CANDIDATES):
        predicted = np.where(np.isnan(s.now) & (pred <= s.floor), np.nan, pred).astype(np.float32)
        score = float(s.scorer.l1(predicted))
        if best is None or score < best.score:
            best = Candidate(params, tool_path(s.store, params, s.floor, s.carried), s.grid.heightmap(predicted), score,
                             state_after)
    if best is None:
        what = "axis-aligned scoop" if family == "pds" else "dump window"
        raise PlanningError(f"heuristic: no {what} keeps the tip in the workspace and the scoop in its tool box "
                            "(is the terrain larger than the scoop?)")
    ok = bool(beats_doing_nothing(family, np.array([best.score]), np.array([False]), s.current)[0])
    return decide("heuristic", family, s.state, s.grid, s.now, s.current, best, best if ok else None, rollouts=0,
                  iterations=1, elapsed=time.perf_counter() - t0, history=[best.score], stopped_by="iterations")


def heuristic_candidates(
    terrain: TerrainStore | Heightmap,
    target: Heightmap,
    *,
    mask: np.ndarray | None = None,
    state: str = "empty",
    scoop: ScoopGeometry | None = None,
    workspace: Workspace | None = None,
    tool_pose: np.ndarray | None = None,
    limit: int = 8,
    held_volume: float | None = None,
    levels: int = 24,
    attack: float = 0.2,
    curl: float = 1.2,
    lift: float = 0.05,
    empty_height: float | None = None,
    depth: float = DEFAULT_DEPTH,
    density: float | None = None,
    reference: Heightmap | None = None,
) -> list[TrajectoryParams]:
    """The heuristic's ``limit`` best admitted trajectories (its DP's ranking), e.g. as MPPI proposals."""
    s = _Setup(terrain, target, mask, state, scoop, workspace, tool_pose, empty_height, depth, density, reference)
    return [params for params, _ in islice(s.ranked(levels, attack, curl, lift, held_volume), int(limit))]


def _ranked_scoops(s: _Setup, n_levels: int, attack: float, curl: float, lift: float):
    grid, h, t, cells, ws, floor = s.grid, s.h, s.t, s.scorer.cells, s.ws, s.floor
    res = grid.resolution
    area = res * res
    w = max(1, int(round(s.scoop.width / res)))
    half_w = s.scoop.width / 2 / res  # scoop half width in cells
    drag_lo, drag_hi, end_lo, end_hi = (v / res for v in _footprint(s.scoop, attack, curl, lift))
    l_max = int(math.floor(_SPEC["drag_length"].high / res + 1e-9)) + 1
    lo = max(floor, float(t[cells].min()) - _SPEC["depth"].high)
    hi = float(h.max())
    z_levels = np.unique(np.concatenate([np.linspace(lo, hi, n_levels), np.quantile(t[cells], [0, 0.25, 0.5, 0.75, 1])]))
    z_levels = z_levels[z_levels >= floor]
    found = []  # (gain, length, d, lane, z_mid, grade, a, b, kc)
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
        entry_ok = (depth_at >= 0) & (depth_at <= _SPEC["depth"].high)
        centre = (lanes + (w - 1) / 2)[:, None]  # (L, 1) lane middle, in rows
        G, V = gain.copy(), vol.copy()
        for length in range(1, min(l_max, n_cols) + 1):
            if length > 1:  # the DP step: extend every segment ending at k-1 by column k
                G = G[..., :-1] + gain[..., length - 1:]
                V = V[..., :-1] + vol[..., length - 1:]
            # segments of `length` columns ending at k = length-1 .. C-1, starting at a = k-length+1
            a_idx = np.arange(G.shape[-1])
            b_idx = a_idx + length - 1
            # the tip stays in the workspace from entry to end (a straight drag in a box)
            tip_ok = (_inside(*_to_world(grid, d, centre, a_idx[None]), (ws.x_min, ws.x_max, ws.y_min, ws.y_max))
                      & _inside(*_to_world(grid, d, centre, b_idx[None]), (ws.x_min, ws.x_max, ws.y_min, ws.y_max)))
            if ws.tool_box is not None:  # the footprint over the whole motion: rows +-half_w, columns lo..hi
                col_lo = np.minimum(a_idx + drag_lo, b_idx + end_lo)[None]
                col_hi = np.maximum(b_idx + drag_hi, b_idx + end_hi)[None]
                tip_ok &= (_inside(*_to_world(grid, d, centre - half_w, col_lo), ws.tool_box)
                           & _inside(*_to_world(grid, d, centre + half_w, col_hi), ws.tool_box))
            dz = grades * (length - 1)  # extra depth gained over the drag
            ok = ((V <= s.capacity) & entry_ok[..., a_idx] & tip_ok[:, None, None, :]
                  & (np.abs(dz) <= _SPEC["drag_dz"].high + 1e-12)[None, None, :, None])
            cand = np.where(ok, G, -np.inf)
            i = np.unravel_index(int(np.argmax(cand)), cand.shape)
            g = float(cand[i])
            if np.isfinite(g):
                li, zi, gi, a = (int(v) for v in i)
                found.append((g, length, d, int(lanes[li]), float(z_levels[zi]), float(grades[gi]), a, a + length - 1, kc))
    found.sort(key=lambda f: (-f[0], f[1]))
    for _, _, d, lane, z_mid, grade, a, b, kc in found:
        x, y = _to_world(grid, d, lane + (w - 1) / 2, a)
        surface = entry_surface(s.store, x, y, floor, s.carried)
        z_a = z_mid - grade * (a - kc)
        drag_dz = grade * (b - a)
        values = dict(
            x=float(x), y=float(y), yaw=YAWS[d],
            depth=float(np.clip(surface - z_a, _SPEC["depth"].low, _SPEC["depth"].high)),
            attack=attack, drag_length=min((b - a) * res, _SPEC["drag_length"].high),
            drag_dz=float(np.clip(drag_dz, _SPEC["drag_dz"].low, _SPEC["drag_dz"].high)),
            curl=curl, lift=lift,
        )
        params = TrajectoryParams.from_dict("pds", values)
        if not ws.admits(trajectory_poses(params, surface), s.scoop):
            continue
        # prediction from the trajectory's actual tip line: z = surface - depth - drag_dz * s
        z_start = surface - values["depth"]
        hv = _view(h, d).copy()
        cols = np.arange(a, b + 1)
        frac = (cols - a) / max(b - a, 1)
        z_line = z_start - values["drag_dz"] * frac
        hv[lane : lane + w, a : b + 1] = np.minimum(hv[lane : lane + w, a : b + 1], z_line[None, :])
        yield params, _unview(hv, d)


def _ranked_dumps(s: _Setup, volume: float):
    """Dump windows, best first: spreading the held volume over a scoop-sized window helps the L1 most.

    Where material is missing the fill lowers the error; over cells that are not scored
    (a spoil area) it costs nothing; elsewhere it raises the error. Ties go to the
    window with fewer scored cells.
    """
    grid, h, t, cells, ws = s.grid, s.h, s.t, s.scorer.cells, s.ws
    res = grid.resolution
    ny, nx = h.shape
    w = min(max(1, int(round(s.scoop.width / res))), ny, nx)
    lift = volume / (w * w * res * res)  # the held volume spread evenly over the window
    change = np.where(cells, np.abs(h - t) - np.abs(h + lift - t), 0.0)

    def window_sums(a: np.ndarray) -> np.ndarray:
        c = np.pad(a, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
        return c[w:, w:] - c[:-w, w:] - c[w:, :-w] + c[:-w, :-w]  # (ny-w+1, nx-w+1)

    iy0, ix0 = np.meshgrid(np.arange(ny - w + 1), np.arange(nx - w + 1), indexing="ij")
    cx = grid.origin[0] + (ix0 + w / 2) * res
    cy = grid.origin[1] + (iy0 + w / 2) * res
    inside = _inside(cx, cy, (ws.x_min, ws.x_max, ws.y_min, ws.y_max))
    score = np.where(inside, window_sums(change) - 1e-9 * window_sums(cells.astype(float)), -np.inf)
    for flat in np.argsort(-score, axis=None, kind="stable"):
        iy, ix = np.unravel_index(int(flat), score.shape)
        if not np.isfinite(score[iy, ix]):
            break
        x, y = float(cx[iy, ix]), float(cy[iy, ix])
        params = TrajectoryParams.from_dict("dump", dict(x=x, y=y, height=DUMP_HEIGHT, yaw=0.0, pre_pitch=-0.6, post_pitch=1.2))
        if ws.admits(tool_path(s.store, params, s.floor, s.carried), s.scoop):
            out = h.copy()
            out[iy : iy + w, ix : ix + w] += lift
            yield params, out
