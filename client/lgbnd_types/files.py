"""Terrain files (numpy only, so an SDK-only install reads what ``lgbnd terrain`` writes).

* a heightmap ``.npz``: ``data`` (ny, nx) float32 heights in m (rows along y, NaN = unknown),
  ``resolution`` (m per cell), ``origin`` (x, y of the grid's min corner) and ``frame_id``;
* a point cloud ``.npy``: an (N, 3) array of positions in m.

Suffixes are compared without case (``CLOUD.NPY`` is a cloud). Every error is one ``TerrainError``
line that names the file and what is wrong with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lgbnd_types.terrain import Heightmap, ParticleCloud, TerrainError

HEIGHTMAP_SUFFIXES = (".npz",)
CLOUD_SUFFIXES = (".npy", ".ply", ".pcd")  # .ply / .pcd need open3d: lgbnd.io.load_cloud reads them
HEIGHTMAP_FIELDS = ("data", "resolution", "origin", "frame_id")
_ZIP_MAGIC = b"PK\x03\x04"  # an .npz is a zip archive
_NPY_MAGIC = b"\x93NUMPY"


def is_cloud_file(path: str | Path) -> bool:
    """Whether ``path`` names a point cloud (by its suffix, any case) rather than a heightmap."""
    return Path(path).suffix.lower() in CLOUD_SUFFIXES


def _first_bytes(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise TerrainError(f"{path}: no such {what} file")
    try:
        with open(path, "rb") as f:
            return f.read(8)
    except OSError as e:
        raise TerrainError(f"{path}: cannot be read ({e.strerror or e})") from None


def _reason(error: Exception) -> str:
    """numpy's complaint, without its advice to allow pickles (which would run code from the file)."""
    text = str(error)
    return "it holds Python objects (pickled data), not numbers" if "allow_pickle" in text else text


def save_heightmap(hm: Heightmap, path: str | Path) -> None:
    """Write ``hm`` as a heightmap .npz named exactly ``path`` (numpy would add ``.npz`` to a name without it)."""
    with open(path, "wb") as f:
        np.savez_compressed(
            f, data=hm.data, resolution=hm.resolution, origin=np.array(hm.origin), frame_id=np.array(hm.frame_id)
        )


def load_heightmap(path: str | Path) -> Heightmap:
    """The heightmap in a ``.npz`` that ``save_heightmap`` (or ``lgbnd terrain``) wrote."""
    path = Path(path)
    head = _first_bytes(path, "heightmap")
    if is_cloud_file(path):
        raise TerrainError(f"{path}: a point cloud ({path.suffix}), not a heightmap .npz")
    if head.startswith(_NPY_MAGIC):
        raise TerrainError(f"{path}: a single numpy array (.npy), not a heightmap .npz with {', '.join(HEIGHTMAP_FIELDS)}")
    if not head.startswith(_ZIP_MAGIC):
        raise TerrainError(f"{path}: not a heightmap .npz (not a numpy file at all; write one with lgbnd terrain "
                           "or save_heightmap)")
    try:
        f = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:  # a zip, but not one numpy wrote
        raise TerrainError(f"{path}: not a readable heightmap .npz ({_reason(e)})") from None
    with f:
        missing = [k for k in HEIGHTMAP_FIELDS if k not in f.files]
        if missing:
            raise TerrainError(f"{path}: not a heightmap .npz: no {', '.join(missing)} (it needs "
                               f"{', '.join(HEIGHTMAP_FIELDS)})")
        try:
            fields = f["data"], float(f["resolution"]), tuple(f["origin"]), str(f["frame_id"])
        except (ValueError, TypeError, OSError) as e:  # an object array (pickled), a resolution of two numbers, ...
            raise TerrainError(f"{path}: a heightmap .npz with unusable fields ({_reason(e)})") from None
        try:
            return Heightmap(*fields)
        except TerrainError as e:  # a heightmap .npz, but with bad values (inf, ...)
            raise TerrainError(f"{path}: {e}") from None


def load_cloud_npy(path: str | Path) -> ParticleCloud:
    """The (N, 3) point cloud in a ``.npy``."""
    path = Path(path)
    head = _first_bytes(path, "point-cloud")
    if not head.startswith(_NPY_MAGIC):
        raise TerrainError(f"{path}: not a point cloud .npy (not a numpy array file)")
    try:
        positions = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:  # e.g. an object array, which would need pickle
        raise TerrainError(f"{path}: not a readable point cloud .npy ({_reason(e)})") from None
    return cloud_of_file(path, positions)


def cloud_of_file(path: Path, positions: np.ndarray) -> ParticleCloud:
    """``positions`` read from ``path`` as a cloud; an empty or malformed one is an error naming the file."""
    positions = np.asarray(positions)
    if positions.size == 0:
        raise TerrainError(f"{path}: holds no points")
    try:
        return ParticleCloud(positions)
    except (TerrainError, ValueError, TypeError) as e:
        raise TerrainError(f"{path}: not an (N, 3) point cloud: {e}") from None
