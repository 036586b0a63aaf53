"""How close the simulator lets a cube's centre come to each plate of the scoop.

The evidence behind ``lgbnd.model.tool.PlateCollision``: for every second frame of up to N episodes,
cube centres in the tool frame near the bottom plate (inside its footprint), near a side wall and
near the back wall (within the bucket's height), binned by their signed distance (mm) from the
plate's inner face (negative: outside the bucket). A bin that stays empty is where no cube goes.

    python bench/plate_clearance.py --data ~/.cache/lgbnd/data/train --episodes 60
"""

from __future__ import annotations

import argparse

import numpy as np

from lgbnd.learn.evaluation import load_episodes
from lgbnd.sim.dataset import default_data_dir
from lgbnd.model.tool import ScoopGeometry, to_tool_frame


def signed_distances(episodes: list[dict], g: ScoopGeometry, band: float = 0.015) -> dict[str, np.ndarray]:
    """Per plate, the signed distance (m) from its inner face of every cube centre within ``band`` of it."""
    out: dict[str, list] = {"bottom": [], "side": [], "back": []}
    for ep in episodes:
        for k in range(0, len(ep["positions"]), 2):
            local = to_tool_frame(ep["positions"][k].astype(np.float64), ep["tool_poses"][k])
            x, y, z = local.T
            along = (x > -g.length) & (x < 0)
            across = np.abs(y) < g.width / 2
            up = (z > 0) & (z < g.wall_height)
            out["bottom"].append(z[along & across & (np.abs(z) < band)])
            side = np.abs(y) - g.width / 2
            out["side"].append(-side[along & up & (np.abs(side) < band)])
            back = x + g.length
            out["back"].append(back[across & up & (np.abs(back) < band)])
    return {k: np.concatenate(v) for k, v in out.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(default_data_dir() / "train"))
    p.add_argument("--episodes", type=int, default=60)
    args = p.parse_args()
    episodes = load_episodes(args.data, args.episodes)
    dists = signed_distances(episodes, ScoopGeometry())
    edges = np.arange(-15, 16)
    print(f"{len(episodes)} episodes of {args.data}; cube centres per 1 mm bin of signed distance from the plate's "
          "inner face (negative: outside the bucket)\n")
    print("| plate | cubes | " + " | ".join(f"{e:+d}" for e in edges[:-1]) + " |")
    print("|---|---|" + "---|" * (len(edges) - 1))
    for name, d in dists.items():
        hist, _ = np.histogram(d * 1000, bins=edges)
        print(f"| {name} | {len(d)} | " + " | ".join(str(c) for c in hist) + " |")
    print()
    for name, d in dists.items():
        outside, inside = d[d < 0] * 1000, d[d >= 0] * 1000
        print(f"{name}: closest outside {outside.max() if len(outside) else float('nan'):.1f} mm, "
              f"closest inside {inside.min() if len(inside) else float('nan'):.1f} mm")


if __name__ == "__main__":
    main()
