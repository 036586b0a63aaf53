"""``lgbnd terrain``: write a terrain or a target heightmap (.npz) for ``predict`` / ``plan``."""

from __future__ import annotations


def cmd_terrain(args) -> None:
    from lgbnd.sim.beds import bumpy_bed, default_bed, dig_target
    from lgbnd.io import load_heightmap, save_heightmap

    if args.kind == "bumpy":
        hm = bumpy_bed(args.seed, side=args.side, resolution=args.resolution, amplitude=args.amplitude)
    elif args.kind == "default":
        hm = default_bed()
    else:  # a target: hole or moat cut into --bed (default: the default bed)
        hm = dig_target(load_heightmap(args.bed) if args.bed else default_bed(), args.kind, depth=args.depth)
    save_heightmap(hm, args.out)
    x0, x1, y0, y1 = hm.extent
    print(f"wrote {args.out}: {args.kind} {hm.shape[1]}x{hm.shape[0]} cells of {hm.resolution * 100:g} cm, "
          f"x {x0:g}..{x1:g} m, y {y0:g}..{y1:g} m, heights {float(hm.data.min()) * 100:.2f}..{float(hm.data.max()) * 100:.2f} cm")


def register(sub) -> None:
    from lgbnd.cli.options import writable_file

    p = sub.add_parser("terrain", help="write a terrain (default or bumpy bed) or a target (hole, moat) heightmap .npz",
                       description="The .npz holds data (ny, nx) float32 heights in m (rows along y, NaN = unknown), "
                       "resolution (m per cell), origin (x, y of the grid's min corner) and frame_id.")
    p.add_argument("kind", choices=("default", "bumpy", "hole", "moat"),
                   help="default: the bed `lgbnd predict` uses; bumpy: a seeded diamond-square bed; hole / moat: a target")
    p.add_argument("--out", required=True, type=writable_file, help="heightmap .npz to write")
    p.add_argument("--seed", type=int, default=0, help="bumpy: surface seed")
    p.add_argument("--side", type=float, default=0.4, help="bumpy: side of the square bed, m")
    p.add_argument("--resolution", type=float, default=0.0125, help="bumpy: m per cell")
    p.add_argument("--amplitude", type=float, default=0.01, help="bumpy: half the peak-to-peak relief, m")
    p.add_argument("--bed", help="hole / moat: the terrain .npz to cut into (default: the default bed)")
    p.add_argument("--depth", type=float, default=0.03, help="hole / moat: depth of the cut, m")
    p.set_defaults(func=cmd_terrain)
