"""``lgbnd terrain``: write a terrain or a target heightmap (.npz) for ``predict`` / ``plan``."""

from __future__ import annotations

import argparse
from pathlib import Path

KINDS = ("default", "bumpy", "hole", "moat")
# the options each kind reads, with their defaults; one given to a kind that ignores it is refused
OPTIONS_OF_KINDS = {
    "seed": (("bumpy",), 0),
    "side": (("bumpy",), 0.4),
    "resolution": (("bumpy",), 0.0125),
    "amplitude": (("bumpy",), 0.01),
    "bed": (("hole", "moat"), None),
    "depth": (("hole", "moat"), 0.03),
}


def heightmap_out(text: str) -> str:
    """--out: a .npz (the file written is named exactly this) in a folder that exists."""
    from lgbnd.cli.options import writable_file

    writable_file(text)
    if Path(text).suffix.lower() != ".npz":
        raise argparse.ArgumentTypeError(f"expected a .npz file, got {text!r}")
    return text


def options_for_kind(args) -> dict:
    """The kind's options, defaults filled in; an option the kind does not read is an error naming it."""
    from lgbnd.cli.options import CLIError

    ignored = [name for name, (kinds, _) in OPTIONS_OF_KINDS.items()
               if args.kind not in kinds and getattr(args, name) is not None]
    if ignored:
        names = ", ".join(f"--{name}" for name in ignored)
        readers = " / ".join(sorted({" / ".join(OPTIONS_OF_KINDS[name][0]) for name in ignored}))
        raise CLIError(f"{names} {'does' if len(ignored) == 1 else 'do'} not apply to {args.kind} (only to {readers})")
    return {name: default if getattr(args, name) is None else getattr(args, name)
            for name, (kinds, default) in OPTIONS_OF_KINDS.items() if args.kind in kinds}


def cmd_terrain(args) -> None:
    from lgbnd.cli.options import CLIError
    from lgbnd.io import load_heightmap, save_heightmap
    from lgbnd.sim.beds import bumpy_bed, bumpy_cells, default_bed, dig_target

    opts = options_for_kind(args)
    if args.kind == "bumpy":
        try:
            bumpy_cells(opts["side"], opts["resolution"])
        except ValueError as e:
            raise CLIError(f"--resolution {opts['resolution']:g} with --side {opts['side']:g}: {e}") from None
        hm = bumpy_bed(opts["seed"], side=opts["side"], resolution=opts["resolution"], amplitude=opts["amplitude"])
    elif args.kind == "default":
        hm = default_bed()
    else:  # a target: hole or moat cut into --bed (default: the default bed)
        bed = load_heightmap(opts["bed"]) if opts["bed"] else default_bed()
        hm = dig_target(bed, args.kind, depth=opts["depth"])
    save_heightmap(hm, args.out)
    x0, x1, y0, y1 = hm.extent
    print(f"wrote {args.out}: {args.kind} {hm.shape[1]}x{hm.shape[0]} cells of {hm.resolution * 100:g} cm, "
          f"x {x0:g}..{x1:g} m, y {y0:g}..{y1:g} m, heights {float(hm.data.min()) * 100:.2f}..{float(hm.data.max()) * 100:.2f} cm")


def register(sub) -> None:
    p = sub.add_parser("terrain", help="write a terrain (default or bumpy bed) or a target (hole, moat) heightmap .npz",
                       description="The .npz holds data (ny, nx) float32 heights in m (rows along y, NaN = unknown), "
                       "resolution (m per cell), origin (x, y of the grid's min corner) and frame_id. An option "
                       "that the kind does not read is refused.")
    p.add_argument("kind", choices=KINDS,
                   help="default: the bed `lgbnd predict` uses; bumpy: a seeded diamond-square bed; hole / moat: a target")
    p.add_argument("--out", required=True, type=heightmap_out, help="heightmap .npz to write (named exactly this)")
    d = {name: default for name, (_, default) in OPTIONS_OF_KINDS.items()}
    # defaults are filled in by options_for_kind, so that an option given to the wrong kind can be told apart
    p.add_argument("--seed", type=int, default=None, help=f"bumpy: surface seed (default {d['seed']})")
    p.add_argument("--side", type=float, default=None, help=f"bumpy: side of the square bed, m (default {d['side']})")
    p.add_argument("--resolution", type=float, default=None,
                   help=f"bumpy: m per cell, at most a quarter of --side (default {d['resolution']})")
    p.add_argument("--amplitude", type=float, default=None,
                   help=f"bumpy: half the peak-to-peak relief, m (default {d['amplitude']})")
    p.add_argument("--bed", help="hole / moat: the terrain .npz to cut into (default: the default bed)")
    p.add_argument("--depth", type=float, default=None, help=f"hole / moat: depth of the cut, m (default {d['depth']})")
    p.set_defaults(func=cmd_terrain)
