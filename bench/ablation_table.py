"""Print the recipe-ablation table of docs/data-and-training.md from the eval JSONs of bench/recipe_ablations.sh.

    python bench/ablation_table.py OUT_DIR
"""
import argparse
import json
import sys
from pathlib import Path

ORDER = ["full", "no_carry", "no_pushforward", "region_moving", "particle_weighting", "plain_features", "v0_recipe"]


def main(out: Path) -> None:
    runs = {p.parent.name: json.loads(p.read_text()) for p in out.glob("*/eval.json")}
    if not runs:
        sys.exit(f"ablation_table: {out}: no */eval.json (run bench/recipe_ablations.sh OUT_DIR first)")
    first = next(iter(runs.values()))
    rows = ["| variant | 10-step heightmap L1 (mm) | vs no motion / rigid carry | false motion (mm) | 1-step moving (mm) "
            "| trajectory L1 (mm) | vs no motion / rigid carry | scoop load pred / sim | RoI |", "|" + "---|" * 9]
    win = {r["name"]: r for r in first["windows"]}
    traj = {r["name"]: r for r in first["trajectories"]}
    for base in ("no motion", "rigid carry"):
        w, t = win[base], traj[base]
        rows.append(f"| *{base}* | {w['heightmap_l1_mm']:.3f} | | {w['false_motion_mm']:.3f} | "
                    f"{w['one_step_moving_mm']:.2f} | {t['heightmap_l1_mm']:.3f} | | {t['load_pred']:.1f} / "
                    f"{t['load_sim']:.1f} | |")
    for name in sorted(runs, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER)):
        w = runs[name]["windows"][2]  # rows: no motion, rigid carry, the checkpoint's own proposer
        t = runs[name]["trajectories"][2]
        ratio = lambda r, table: f"{r['heightmap_l1_mm'] / table['no motion']['heightmap_l1_mm']:.2f}x / " \
                                 f"{r['heightmap_l1_mm'] / table['rigid carry']['heightmap_l1_mm']:.2f}x"  # noqa: E731
        rows.append(f"| {name} | {w['heightmap_l1_mm']:.3f} | {ratio(w, win)} | {w['false_motion_mm']:.3f} | "
                    f"{w['one_step_moving_mm']:.2f} | {t['heightmap_l1_mm']:.3f} | {ratio(t, traj)} | "
                    f"{t['load_pred']:.1f} / {t['load_sim']:.1f} | {w['mean_roi']:.0f} |")
    print("\n".join(rows))


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="ablation_table.py", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", type=Path, metavar="OUT_DIR",
                    help="the folder bench/recipe_ablations.sh wrote: one VARIANT/eval.json per recipe variant")
    args = ap.parse_args(argv)
    if not args.out_dir.is_dir():
        ap.error(f"OUT_DIR {str(args.out_dir)!r}: no such folder")
    return args


if __name__ == "__main__":
    main(parse_args().out_dir)
