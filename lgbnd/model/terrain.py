"""The terrain store: millions of particles, cropped in O(crop) and updated in place.

Particles are bucketed by x-y cell (CSR layout: ids sorted by cell plus cell offsets),
so cropping a box touches only the cells it covers. Particles that leave their bucket
cell are kept in a small overflow set that every crop also checks; the buckets are
rebuilt only when that set grows large. Velocity history (the last H per-step
displacements) is kept only for particles that moved within the last H steps: every
other particle is static and its history is zero by definition.
"""

from __future__ import annotations

import numpy as np

from lgbnd_types import (
    ENTRY_RADIUS,
    Heightmap,
    ParticleCloud,
    TerrainError,
    heightmap_to_particles,
    particles_to_heightmap,
    surface_height,
)

MOVE_EPS = 1e-6  # m per step; smaller displacements count as "not moving"
# spacings: how far a particle covers the surface when rendered on a fine grid; the farthest a cell centre
# lies from its nearest column of a filled heightmap (jittered lattice, 1.25 cm bumpy bed) is 1.02 spacings
REACH = 1.25
FALLBACK_DENSITY = 5e5  # particles per m^3 (paper: 0.5 per cm^3), for checkpoints that record none


def surface_density(positions: np.ndarray, resolution: float = 0.02, layer: float = 0.03) -> float:
    """Particles per m^3 in the top ``layer`` metres under the surface (max-z per x-y cell).

    Only cells whose material is deeper than the layer count, so the bed's edges and
    thin spots do not bias it; each cell's top particle defines its surface and is not
    counted (counting it would bias a random packing upwards). A heightmap filled at this
    density (``TerrainStore.from_heightmap``) has about the measured particle spacing.
    """
    p = ParticleCloud(positions).positions
    lo = p[:, :2].min(0)
    nx, ny = (np.floor((p[:, :2].max(0) - lo) / resolution).astype(int) + 1).tolist()
    hm = particles_to_heightmap(p, resolution, (float(lo[0]), float(lo[1])), (ny, nx))
    ix, iy, _ = hm.cell_index(p[:, 0], p[:, 1])
    floor = float(p[:, 2].min())
    top = hm.data[iy, ix].astype(np.float64)
    deep = np.isfinite(hm.data) & (hm.data - floor > layer)
    if not deep.any():
        raise TerrainError(f"no cell holds more than {layer} m of material; cannot measure a density")
    counted = deep[iy, ix] & (p[:, 2] > top - layer) & (p[:, 2] < top)  # the top particle only marks the surface
    return float(counted.sum() / (deep.sum() * resolution * resolution * layer))


def particle_spacing(positions: np.ndarray) -> float:
    """The particles' spacing (m): the median distance to the nearest other particle (1.3 cm for SAPIEN's
    cubes and for heightmaps filled at their density); the same wherever the same positions are."""
    pos = np.asarray(positions, np.float64)
    if len(pos) < 2:
        return 0.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos).query(pos, k=2)
    return float(np.median(d[:, 1]))


def render_radius(positions: np.ndarray) -> float:
    """``Grid.render``'s ``radius`` for these particles (``TerrainStore.render_radius`` without a store)."""
    return REACH * particle_spacing(positions)


class TerrainStore:
    def __init__(self, positions: np.ndarray, history: int = 3, bucket_size: float = 0.05, frame_id: str = "world"):
        cloud = ParticleCloud(positions, frame_id)  # validates shape / finiteness
        if history < 1:
            raise TerrainError(f"history must be >= 1 step, got {history}")
        self.positions = np.array(cloud.positions, dtype=np.float64)
        self.history_length = int(history)
        self.frame_id = frame_id
        self.bucket_size = float(bucket_size)
        self._moved_ids = np.empty(0, np.int64)
        self._moved_disp = np.empty((0, self.history_length, 3), np.float32)
        self._spacing: float | None = None
        self._rebuild_buckets()

    @classmethod
    def from_heightmap(
        cls, heightmap: Heightmap, depth: float, density: float, history: int = 3, seed: int = 0, jitter: float = 0.25
    ) -> "TerrainStore":
        cloud = heightmap_to_particles(heightmap, depth, density, jitter=jitter, seed=seed)
        return cls(cloud.positions, history=history, frame_id=heightmap.frame_id)

    def translated(self, dx: float, dy: float) -> "TerrainStore":
        """A copy moved by (dx, dy), its motion history kept (the history is of displacements)."""
        out = TerrainStore(self.positions + np.array([dx, dy, 0.0]), self.history_length, self.bucket_size, self.frame_id)
        out._moved_ids, out._moved_disp = self._moved_ids.copy(), self._moved_disp.copy()
        out._spacing = self._spacing
        return out

    @property
    def spacing(self) -> float:
        """:func:`particle_spacing` of the particles as the store was made (measured once)."""
        if self._spacing is None:
            self._spacing = particle_spacing(self.positions)
        return self._spacing

    @property
    def render_radius(self) -> float:
        """``Grid.render``'s ``radius`` for this store's particles (``REACH`` spacings): on grids finer
        than the particles a cell shows the surface they cover, not a hole or a speck by chance."""
        return REACH * self.spacing


    def __len__(self) -> int:
        return int(self.positions.shape[0])

    # -- spatial index -------------------------------------------------------------
    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.floor((xy - self._grid_origin) / self.bucket_size).astype(np.int64)
        return c[:, 0], c[:, 1]

    def _rebuild_buckets(self) -> None:
        """Index the occupied cells only (sorted keys + offsets), so memory grows with the
        particles, never with the extent: one outlier 10 km away adds one cell, not 4e10."""
        xy = self.positions[:, :2]
        self._grid_origin = xy.min(axis=0)
        cx, cy = self._cells(xy)
        self._nx, self._ny = int(cx.max()) + 1, int(cy.max()) + 1
        if self._nx * self._ny >= 2**62:  # the int64 cell key would overflow
            raise TerrainError(f"particles span {self._nx} x {self._ny} cells of {self.bucket_size} m; too large to index")
        key = cy * self._nx + cx
        self._bucket_key = key
        self._order = np.argsort(key, kind="stable")
        self._cell_keys, starts = np.unique(key[self._order], return_index=True)
        self._cell_start = np.append(starts, key.size)
        self._overflow = np.empty(0, np.int64)

    def crop(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Sorted ids of particles with lo <= (x, y) <= hi."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        (cx0, cx1), (cy0, cy1) = self._cells(np.stack([lo, hi]))
        cx0, cy0 = max(cx0, 0), max(cy0, 0)
        cx1, cy1 = min(cx1, self._nx - 1), min(cy1, self._ny - 1)
        parts = [self._overflow]
        if cx0 <= cx1 and cy0 <= cy1:
            keys = self._cell_keys
            if cy1 - cy0 + 1 <= keys.size:  # few rows: the cells of each row are one run of keys
                rows = np.arange(cy0, cy1 + 1, dtype=np.int64) * self._nx
                first = np.searchsorted(keys, rows + cx0, "left")
                last = np.searchsorted(keys, rows + cx1, "right")
            else:  # a box taller than the occupied cells are many: test those cells instead
                kx, ky = keys % self._nx, keys // self._nx
                first = np.flatnonzero((kx >= cx0) & (kx <= cx1) & (ky >= cy0) & (ky <= cy1))
                last = first + 1
            for a, b in zip(self._cell_start[first], self._cell_start[last]):
                if b > a:
                    parts.append(self._order[a:b])
        ids = np.unique(np.concatenate(parts))
        xy = self.positions[ids, :2]
        inside = np.all((xy >= lo) & (xy <= hi), axis=1)
        return ids[inside]

    # -- history -------------------------------------------------------------------
    def history(self, ids: np.ndarray) -> np.ndarray:
        """(n, H, 3) last H per-step displacements of ``ids`` (oldest first); zero if static."""
        out = np.zeros((len(ids), self.history_length, 3), np.float32)
        if self._moved_ids.size:
            pos = np.searchsorted(self._moved_ids, ids)
            pos = np.minimum(pos, self._moved_ids.size - 1)
            hit = self._moved_ids[pos] == ids
            out[hit] = self._moved_disp[pos[hit]]
        return out

    @property
    def tracked_count(self) -> int:
        """How many particles currently carry a (non-zero) velocity history."""
        return int(self._moved_ids.size)

    # -- update --------------------------------------------------------------------
    def apply(self, ids: np.ndarray, new_positions: np.ndarray) -> None:
        """Advance one step: particles ``ids`` move to ``new_positions``, all others stay."""
        ids = np.asarray(ids, np.int64)
        new_positions = np.asarray(new_positions, np.float64)
        if new_positions.shape != (ids.size, 3) or not np.isfinite(new_positions).all():
            raise TerrainError("apply: new_positions must be finite with shape (len(ids), 3)")
        disp = (new_positions - self.positions[ids]).astype(np.float32)
        self.positions[ids] = new_positions
        moving = np.abs(disp).max(axis=1) > MOVE_EPS
        tracked = np.union1d(self._moved_ids, ids[moving])
        hist = np.zeros((tracked.size, self.history_length, 3), np.float32)
        if self._moved_ids.size:
            hist[np.searchsorted(tracked, self._moved_ids), :-1] = self._moved_disp[:, 1:]
        in_tracked = np.searchsorted(tracked, ids)
        hit = (in_tracked < tracked.size) & (tracked[np.minimum(in_tracked, tracked.size - 1)] == ids)
        hist[in_tracked[hit], -1] = disp[hit]
        still_moving = np.abs(hist).max(axis=(1, 2)) > MOVE_EPS
        self._moved_ids, self._moved_disp = tracked[still_moving], hist[still_moving]
        cx, cy = self._cells(new_positions[:, :2])
        inside = (cx >= 0) & (cx < self._nx) & (cy >= 0) & (cy < self._ny)
        left = ~inside | (cy * self._nx + cx != self._bucket_key[ids])
        if left.any():
            self._overflow = np.union1d(self._overflow, ids[left])
            if self._overflow.size > max(10_000, len(self) // 10):
                self._rebuild_buckets()

    # -- views ---------------------------------------------------------------------
    def heightmap(self, resolution: float, origin: tuple[float, float], shape: tuple[int, int]) -> Heightmap:
        ox, oy = origin
        ny, nx = shape
        ids = self.crop(np.array([ox, oy]), np.array([ox + nx * resolution, oy + ny * resolution]))
        return particles_to_heightmap(self.positions[ids], resolution, origin, shape, self.frame_id)

    def surface_height(self, x: float, y: float, radius: float = ENTRY_RADIUS, exclude: np.ndarray | None = None) -> float:
        """The surface under (x, y) by the one rule (``lgbnd_types.surface_height``): the highest
        particle within ``radius`` (x-y), leaving out the ids in ``exclude`` (material held in the
        scoop is no surface); NaN where there is none."""
        ids = self.crop(np.array([x - radius, y - radius]), np.array([x + radius, y + radius]))
        if exclude is not None and len(exclude):
            ids = np.setdiff1d(ids, exclude, assume_unique=True)
        return surface_height(self.positions[ids], x, y, radius) if ids.size else float("nan")
