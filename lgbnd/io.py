"""Reading and writing terrains as files (.npz heightmaps, .npy / .ply / .pcd clouds).

The numpy-only readers live in ``lgbnd_types.files`` (so the SDK reads the same files); this module adds
the .ply / .pcd clouds, which need open3d. Suffixes are compared without case, and every error is one
``TerrainError`` line naming the file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from lgbnd_types import ParticleCloud, TerrainError
from lgbnd_types.files import (
    CLOUD_SUFFIXES,
    HEIGHTMAP_SUFFIXES,
    cloud_of_file,
    is_cloud_file,
    load_cloud_npy,
    load_heightmap,
    save_heightmap,
)

__all__ = ["CLOUD_SUFFIXES", "HEIGHTMAP_SUFFIXES", "is_cloud_file", "load_cloud", "load_heightmap", "save_heightmap"]


@contextlib.contextmanager
def _native_stderr_captured():
    """Collect what C libraries write to file descriptor 2 (open3d's PLY reader prints its complaints
    there, past Python's sys.stderr) into the yielded list, instead of the user's terminal. Used for one
    file read on the command line; the descriptor is the process's, so not for a threaded server."""
    lines: list[str] = []
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines.extend(line.strip() for line in sink.read().decode(errors="replace").splitlines() if line.strip())


def load_cloud(path: str | Path) -> ParticleCloud:
    """(N, 3) cloud from .npy, or .ply / .pcd through open3d (optional dependency)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return load_cloud_npy(path)
    if suffix not in CLOUD_SUFFIXES:
        raise TerrainError(f"{path}: unsupported cloud format {path.suffix!r} (use .npy, .ply or .pcd)")
    if not path.is_file():
        raise TerrainError(f"{path}: no such point-cloud file")
    if path.stat().st_size == 0:
        raise TerrainError(f"{path}: empty file (no points)")
    try:
        import open3d as o3d
    except ImportError:
        raise TerrainError(f"{path}: reading {path.suffix} needs open3d (pip install open3d-cpu)") from None
    with _native_stderr_captured() as complaints, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        points = np.asarray(o3d.io.read_point_cloud(str(path), format=suffix[1:]).points)
    if len(points) == 0:
        why = f" ({complaints[-1]})" if complaints else ""
        raise TerrainError(f"{path}: no points read: not a {suffix} point cloud, or one without vertices{why}")
    return cloud_of_file(path, points)
