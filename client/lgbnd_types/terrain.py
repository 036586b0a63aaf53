"""Terrain representations shared by the core library, the service and the client.

Only numpy is needed here, so the client SDK can use these types without torch.

Conventions (SI units, z up, right-handed):

* ``Heightmap.data[iy, ix]`` is the highest surface point in the cell
  ``x in [ox + ix*res, ox + (ix+1)*res)``, ``y in [oy + iy*res, oy + (iy+1)*res)``,
  where ``(ox, oy) = origin`` is the grid's *corner* (minimum x, minimum y), not its
  centre (ROS grid_map uses the centre; convert at the boundary). Rows run along y,
  columns along x. NaN marks an unknown or empty cell.
* ``ParticleCloud.positions`` is ``(N, 3)`` metres in ``frame_id``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# Physical limits for inputs from outside (files, requests). A fill density outside this range
# either puts the second particle layer metres below the surface (too low) or is far finer than
# any granular bed a model is trained on (too high: 1e7/m^3 is a 4.6 mm spacing). Coordinates
# beyond MAX_COORD (more than any UTM easting / northing) are no worksite, and far out float64
# cannot tell particles millimetres apart (at 1e300 m a whole bed collapses into one cell).
DENSITY_RANGE = (1e4, 1e7)  # particles per m^3 (sand beds: ~3e5..5e5)
MAX_COORD = 1e7  # m, |x|, |y|, |z| of any point, origin or box
MIN_RESOLUTION = 1e-3  # m per heightmap cell


class TerrainError(ValueError):
    """Raised for malformed terrain input; the message names the offending field."""


@dataclass(frozen=True)
class Heightmap:
    data: np.ndarray  # (ny, nx) float32, NaN = unknown
    resolution: float  # metres per cell
    origin: tuple[float, float] = (0.0, 0.0)  # corner (min x, min y)
    frame_id: str = "world"

    def __post_init__(self) -> None:
        data = np.asarray(self.data, dtype=np.float32)
        if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] == 0:
            raise TerrainError(f"heightmap.data must be a non-empty 2-D array, got shape {data.shape}")
        if np.isinf(data).any():
            raise TerrainError("heightmap.data contains inf (use NaN for unknown cells)")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise TerrainError(f"heightmap.resolution must be a positive number, got {self.resolution}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 2 or not all(np.isfinite(origin)):
            raise TerrainError(f"heightmap.origin must be two finite numbers, got {self.origin}")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", origin)

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in metres."""
        ny, nx = self.shape
        ox, oy = self.origin
        return ox, ox + nx * self.resolution, oy, oy + ny * self.resolution

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """x of each column centre and y of each row centre."""
        ny, nx = self.shape
        ox, oy = self.origin
        return ox + (np.arange(nx) + 0.5) * self.resolution, oy + (np.arange(ny) + 0.5) * self.resolution

    @property
    def grid(self) -> "Grid":
        return Grid.of(self)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ix, iy, inside) of the cells containing points (x, y)."""
        return self.grid.cell_index(x, y)

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Cell height at points (x, y); NaN outside the grid or in unknown cells."""
        ix, iy, inside = self.cell_index(x, y)
        out = np.full(np.shape(ix), np.nan, dtype=np.float32)
        out[inside] = self.data[iy[inside], ix[inside]]
        return out


@dataclass(frozen=True)
class ParticleCloud:
    positions: np.ndarray  # (N, 3)
    frame_id: str = "world"

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise TerrainError(f"cloud.positions must have shape (N, 3), got {pos.shape}")
        if pos.shape[0] == 0:
            raise TerrainError("cloud.positions is empty")
        if not np.isfinite(pos).all():
            raise TerrainError("cloud.positions contains NaN or inf")
        if pos.dtype not in (np.float32, np.float64):
            pos = pos.astype(np.float64)
        object.__setattr__(self, "positions", pos)

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the particles in metres."""
        lo, hi = self.positions[:, :2].min(0), self.positions[:, :2].max(0)
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def boxes_overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    """Whether two (x_min, x_max, y_min, y_max) boxes share any area (touching edges count)."""
    return a[0] <= b[1] and b[0] <= a[1] and a[2] <= b[3] and b[2] <= a[3]


ENTRY_RADIUS = 0.03  # m, x-y radius around an entry / dump point that defines the surface height under it


@dataclass(frozen=True)
class Grid:
    """A heightmap's cells without the heights: ``resolution`` (m per cell), ``origin`` (the
    min-x, min-y corner), ``shape`` (ny, nx) and ``frame_id``. Where predicted or observed
    terrains are rendered (``render``: max z per cell, the one particles -> heightmap rule)."""

    resolution: float
    origin: tuple[float, float]
    shape: tuple[int, int]
    frame_id: str = "world"

    @classmethod
    def of(cls, hm: "Heightmap") -> "Grid":
        return cls(hm.resolution, hm.origin, hm.shape, hm.frame_id)

    @classmethod
    def covering(cls, xy: np.ndarray, resolution: float, margin: float = 0.0, snap: bool = False,
                 frame_id: str = "world") -> "Grid":
        """The grid over the x-y bounding box of points (plus ``margin``); ``snap`` puts its
        corner on a multiple of ``resolution`` (grids of different terrains then line up)."""
        xy = np.asarray(xy)[:, :2]
        lo = xy.min(0) - margin
        if snap:
            lo = np.floor(lo / resolution) * resolution
        hi = xy.max(0) + margin
        nx, ny = (int(v) for v in np.maximum(np.ceil((hi - lo) / resolution), 1))
        return cls(resolution, (float(lo[0]), float(lo[1])), (ny, nx), frame_id)

    @property
    def lo(self) -> np.ndarray:
        """(x_min, y_min), m."""
        return np.asarray(self.origin, np.float64)

    @property
    def hi(self) -> np.ndarray:
        """(x_max, y_max), m."""
        ny, nx = self.shape
        return self.lo + np.array([nx, ny]) * self.resolution

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ix, iy, inside) of the cells containing points (x, y)."""
        ox, oy = self.origin
        ix = np.floor((np.asarray(x) - ox) / self.resolution).astype(np.int64)
        iy = np.floor((np.asarray(y) - oy) / self.resolution).astype(np.int64)
        ny, nx = self.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return ix, iy, inside

    def render(self, points: np.ndarray, dtype=np.float32, radius: float | None = None) -> np.ndarray:
        """Max-z heightmap data (ny, nx) of points (N, 3); NaN where a cell holds none.

        ``radius`` (m), the reach of a point, for grids finer than the points' spacing (1.25 cm cells
        over particles 1.6 cm apart): where it exceeds the cell size, a cell's height is the highest
        point inside it or within ``radius`` (x-y) of its centre. Binning alone leaves such cells
        empty or not by chance, and each particle that moves then swaps a cell between its height
        and none; cells at least ``radius`` wide are binned as given.
        """
        pos = np.asarray(points)
        ny, nx = self.shape
        ix, iy, inside = self.cell_index(pos[:, 0], pos[:, 1])
        flat = np.full(ny * nx, -np.inf)
        np.maximum.at(flat, iy[inside] * nx + ix[inside], pos[inside, 2])
        if radius is not None and radius > self.resolution:
            reach = int(np.ceil(radius / self.resolution + 0.5))  # cells a point anywhere in its own can reach
            ox, oy = self.origin
            for dx in range(-reach, reach + 1):
                for dy in range(-reach, reach + 1):
                    jx, jy = ix + dx, iy + dy
                    cx, cy = ox + (jx + 0.5) * self.resolution, oy + (jy + 0.5) * self.resolution
                    hit = ((jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
                           & ((pos[:, 0] - cx) ** 2 + (pos[:, 1] - cy) ** 2 <= radius * radius))
                    np.maximum.at(flat, jy[hit] * nx + jx[hit], pos[hit, 2])
        flat[np.isneginf(flat)] = np.nan
        return flat.reshape(ny, nx).astype(dtype)

    def sample(self, hm: "Heightmap") -> np.ndarray:
        """``hm``'s heights at this grid's cell centres, (ny, nx) float32; NaN outside ``hm`` or where unknown:
        a heightmap as given, on another grid (where :meth:`render` would make it particles' maxima)."""
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return hm.height_at(*np.meshgrid(xs, ys))

    def heightmap(self, data: np.ndarray) -> "Heightmap":
        return Heightmap(data, self.resolution, self.origin, self.frame_id)


def particles_to_heightmap(
    positions: np.ndarray,
    resolution: float,
    origin: tuple[float, float],
    shape: tuple[int, int],
    frame_id: str = "world",
) -> Heightmap:
    """Max-z projection of particles onto a grid; cells without particles are NaN."""
    grid = Grid(float(resolution), tuple(float(v) for v in origin), tuple(shape), frame_id)
    return grid.heightmap(grid.render(positions))


def surface_height(positions: np.ndarray, x: float, y: float, radius: float = ENTRY_RADIUS) -> float:
    """The surface under a point: the highest of ``positions`` (N, 3) within ``radius`` (x-y) of
    (x, y); NaN where none lies that close. The one rule for where an entry / dump pose's
    heights start (``/v1/predict``, ``/v1/plan``, both planners, ``lgbnd predict``)."""
    pos = np.asarray(positions)
    near = (pos[:, 0] - x) ** 2 + (pos[:, 1] - y) ** 2 <= radius * radius
    return float(pos[near, 2].max()) if near.any() else float("nan")


def cloud_heightmap(cloud: ParticleCloud, resolution: float, margin: float = 0.0) -> Heightmap:
    """Max-z heightmap covering the cloud's x-y bounding box (plus ``margin``)."""
    grid = Grid.covering(cloud.positions, resolution, margin, frame_id=cloud.frame_id)
    return grid.heightmap(grid.render(cloud.positions))


def _lattice_axis(cells: int, resolution: float, spacing: float) -> tuple[float, np.ndarray]:
    """The fill lattice along one axis of ``cells`` cells: (step, first), columns ``step`` apart
    (the spacing, rounded so they tile the grid) whose centres ``(i + 0.5) * step`` lie in cell ``ix``
    for ``first[ix] <= i < first[ix + 1]``."""
    count = max(1, int(round(cells * resolution / spacing)))
    step = cells * resolution / count
    first = np.clip(np.ceil(np.arange(cells + 1) * (resolution / step) - 0.5), 0, count).astype(np.int64)
    return step, first


def fill_lattice(heightmap: Heightmap, depth: float, density: float) -> tuple[float, float, np.ndarray, np.ndarray, float, int]:
    """The lattice ``heightmap_to_particles`` fills with: (step_x, step_y, first_x, first_y, dz, layers).

    Columns lie ``step`` apart in x and y and layers ``dz`` apart, all three about the isotropic
    spacing ``density**(-1/3)`` (the density exact), whatever the heightmap's resolution: terrain
    reaches the model packed as the simulator's cubes are, never as columns closer than the cubes
    with layers twice as far apart. ``first_x`` / ``first_y``: see :func:`_lattice_axis`."""
    spacing = density ** (-1.0 / 3.0)
    ny, nx = heightmap.shape
    step_x, first_x = _lattice_axis(nx, heightmap.resolution, spacing)
    step_y, first_y = _lattice_axis(ny, heightmap.resolution, spacing)
    dz = 1.0 / (density * step_x * step_y)
    layers = max(1, int(np.floor(depth / dz)) + 1)
    return step_x, step_y, first_x, first_y, dz, layers


def _columns_per_cell(heightmap: Heightmap, first_x: np.ndarray, first_y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(iy, ix, n) of the known cells that hold lattice columns, and how many each holds."""
    iy, ix = np.nonzero(np.isfinite(heightmap.data))
    n = np.diff(first_x)[ix] * np.diff(first_y)[iy]
    keep = n > 0
    return iy[keep], ix[keep], n[keep]


def fill_count(heightmap: Heightmap, depth: float, density: float) -> int:
    """How many particles filling ``heightmap`` makes (known before allocating them)."""
    *_, first_x, first_y, _, layers = fill_lattice(heightmap, depth, density)
    return int(_columns_per_cell(heightmap, first_x, first_y)[2].sum()) * layers


def heightmap_to_particles(
    heightmap: Heightmap,
    depth: float,
    density: float,
    jitter: float = 0.25,
    seed: int = 0,
) -> ParticleCloud:
    """Fill the known cells volumetrically from their surface down to ``depth`` below it.

    Particles sit on the lattice of :func:`fill_lattice` (about ``density**(-1/3)`` apart in x, y
    and z, the density exact); a column takes the height of the cell its centre lies in, so
    cells finer than the spacing hold a column or none (render such a grid with
    ``Grid.render(..., radius=)``). The top layer lies on the surface; each particle is
    jittered by up to ``jitter`` times the spacing horizontally and downwards only, so the max-z
    projection recovers the surface within one layer spacing. Deterministic for a given ``seed``.
    """
    if not (depth > 0 and np.isfinite(depth)):
        raise TerrainError(f"depth must be a positive number of metres, got {depth}")
    if not (density > 0 and np.isfinite(density)):
        raise TerrainError(f"density must be a positive number of particles per m^3, got {density}")
    if not 0 <= jitter < 0.5:
        raise TerrainError(f"jitter must be in [0, 0.5), got {jitter}")
    if not np.isfinite(heightmap.data).any():
        raise TerrainError("heightmap has no known cells to fill")
    step_x, step_y, first_x, first_y, dz, layers = fill_lattice(heightmap, depth, density)
    iy, ix, n = _columns_per_cell(heightmap, first_x, first_y)
    if n.sum() == 0:
        raise TerrainError("the heightmap's known cells hold no particle column: they are finer and fewer than "
                           f"the particle spacing {density ** (-1.0 / 3.0):.4g} m")
    # every column of every known cell: cell k holds columns (first_x[ix] + r % wide, first_y[iy] + r // wide)
    cell = np.repeat(np.arange(n.size), n)
    r = np.arange(cell.size) - np.repeat(np.cumsum(n) - n, n)
    wide = np.diff(first_x)[ix][cell]
    i = first_x[ix][cell] + r % wide
    j = first_y[iy][cell] + r // wide
    ox, oy = heightmap.origin
    x = np.repeat(ox + (i + 0.5) * step_x, layers)
    y = np.repeat(oy + (j + 0.5) * step_y, layers)
    z = (heightmap.data[iy, ix][cell].astype(np.float64)[:, None] - np.arange(layers)[None, :] * dz).ravel()
    pos = np.stack([x, y, z], axis=1)
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-jitter, jitter, size=pos.shape) * np.array([step_x, step_y, dz])
    noise[:, 2] = -np.abs(noise[:, 2])  # never above the surface
    return ParticleCloud(pos + noise, heightmap.frame_id)
