"""Seeded diamond-square heightmaps for the simulated terrain beds.

``diamond_square(size_exp, roughness, amplitude, seed)`` returns a ``(2**k + 1)``-square
float64 grid with zero mean and peak-to-peak range ``2 * amplitude`` (0 when
``amplitude`` is 0). ``roughness`` in (0, 1] is the per-octave decay of the random
displacement: small values give smooth rolling hills, values near 1 give rough,
noisy surfaces. The same arguments always give the same array (numpy PCG64).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


class TerrainGenError(ValueError):
    """Bad terrain-generator parameter; the message names it."""


@dataclass(frozen=True)
class TerrainParams:
    """Parameters of one generated bed surface (all lengths in metres)."""

    seed: int
    roughness: float = 0.5
    amplitude: float = 0.02  # half the peak-to-peak relief
    size_exp: int = 5  # grid of 2**size_exp + 1 nodes per side

    def __post_init__(self) -> None:
        validate_terrain_args(self.size_exp, self.roughness, self.amplitude, self.seed)

    def to_dict(self) -> dict:
        return asdict(self)


def validate_terrain_args(size_exp: int, roughness: float, amplitude: float, seed: int) -> None:
    if not isinstance(size_exp, (int, np.integer)) or not 1 <= int(size_exp) <= 12:
        raise TerrainGenError(f"size_exp must be an integer in [1, 12], got {size_exp!r}")
    if not (np.isfinite(roughness) and 0.0 < roughness <= 1.0):
        raise TerrainGenError(f"roughness must be in (0, 1], got {roughness!r}")
    if not (np.isfinite(amplitude) and amplitude >= 0.0):
        raise TerrainGenError(f"amplitude must be a non-negative number of metres, got {amplitude!r}")
    if not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise TerrainGenError(f"seed must be a non-negative integer, got {seed!r}")


def diamond_square(size_exp: int, roughness: float, amplitude: float, seed: int) -> np.ndarray:
    """Diamond-square fractal surface, shape ``(2**size_exp + 1,) * 2``, zero mean, range 2*amplitude."""
    validate_terrain_args(size_exp, roughness, amplitude, seed)
    rng = np.random.default_rng(int(seed))
    n = 2 ** int(size_exp)
    h = np.zeros((n + 1, n + 1), dtype=np.float64)
    h[:: n, :: n] = rng.uniform(-1.0, 1.0, size=(2, 2))
    step, scale = n, 1.0
    while step > 1:
        half = step // 2
        # diamond step: centre of each square = mean of its 4 corners + noise
        corners = h[0:n:step, 0:n:step] + h[step::step, 0:n:step] + h[0:n:step, step::step] + h[step::step, step::step]
        m = corners.shape
        h[half:n:step, half:n:step] = corners / 4.0 + scale * rng.uniform(-1.0, 1.0, size=m)
        # square step: edge midpoints = mean of their (3 or 4) diamond neighbours + noise
        for offset in (0, half):
            rows = np.arange(offset, n + 1, step)
            cols = np.arange(half if offset == 0 else 0, n + 1, step)
            r, c = np.meshgrid(rows, cols, indexing="ij")
            acc = np.zeros(r.shape)
            cnt = np.zeros(r.shape)
            for dr, dc in ((-half, 0), (half, 0), (0, -half), (0, half)):
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr <= n) & (cc >= 0) & (cc <= n)
                acc[ok] += h[rr[ok], cc[ok]]
                cnt[ok] += 1
            h[r, c] = acc / cnt + scale * rng.uniform(-1.0, 1.0, size=r.shape)
        step = half
        scale *= roughness
    h -= h.mean()
    span = h.max() - h.min()
    if amplitude == 0.0 or span == 0.0:
        return np.zeros_like(h)
    return h * (2.0 * amplitude / span)


def sample_surface(params: TerrainParams, side: float, nx: int) -> np.ndarray:
    """The surface of ``params`` resampled bilinearly onto an ``nx`` x ``nx`` grid of cell centres over a square of ``side`` m."""
    h = diamond_square(params.size_exp, params.roughness, params.amplitude, params.seed)
    n = h.shape[0] - 1
    u = (np.arange(nx) + 0.5) / nx * n
    i0 = np.clip(np.floor(u).astype(int), 0, n - 1)
    f = u - i0
    rows = h[i0] * (1 - f)[:, None] + h[i0 + 1] * f[:, None]
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i0 + 1] * f[None, :]
