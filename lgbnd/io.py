"""Reading and writing terrains as files (.npz heightmaps, .npy / .ply / .pcd clouds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lgbnd_types import Heightmap, ParticleCloud, TerrainError


def save_heightmap(hm: Heightmap, path: str | Path) -> None:
    """Write ``hm`` as a heightmap .npz named exactly ``path`` (numpy would add ``.npz`` to a name without it)."""
    with open(path, "wb") as f:
        np.savez_compressed(
            f, data=hm.data, resolution=hm.resolution, origin=np.array(hm.origin), frame_id=np.array(hm.frame_id)
        )


def load_heightmap(path: str | Path) -> Heightmap:
    path = Path(path)
    if not path.is_file():
        raise TerrainError(f"{path}: no such heightmap file")
    try:
        f = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise TerrainError(f"{path}: unreadable ({e})") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise TerrainError(f"{path}: not a heightmap .npz (save one with lgbnd.io.save_heightmap)")
    with f:
        try:
            fields = f["data"], float(f["resolution"]), tuple(f["origin"]), str(f["frame_id"])
        except (KeyError, ValueError, TypeError) as e:
            raise TerrainError(f"{path}: not a heightmap .npz (needs data, resolution, origin, frame_id): {e}") from None
        try:
            return Heightmap(*fields)
        except TerrainError as e:  # a heightmap .npz, but with bad values (inf, ...)
            raise TerrainError(f"{path}: {e}") from None


def load_cloud(path: str | Path) -> ParticleCloud:
    """(N, 3) cloud from .npy, or .ply / .pcd through open3d (optional dependency)."""
    path = Path(path)
    if not path.is_file():
        raise TerrainError(f"{path}: no such point-cloud file")
    if path.suffix == ".npy":
        try:
            return ParticleCloud(np.load(path, allow_pickle=False))
        except (ValueError, OSError) as e:  # TerrainError too: name the file
            raise TerrainError(f"{path}: not an (N, 3) point cloud .npy: {e}") from None
    if path.suffix in (".ply", ".pcd"):
        try:
            import open3d as o3d
        except ImportError:
            raise TerrainError(f"{path}: reading {path.suffix} needs open3d (pip install open3d-cpu)") from None
        return ParticleCloud(np.asarray(o3d.io.read_point_cloud(str(path)).points))
    raise TerrainError(f"{path}: unsupported cloud format {path.suffix!r} (use .npy, .ply or .pcd)")
