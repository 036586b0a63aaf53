"""Demo: start the service, plan a hole in a synthetic bed through the SDK, print it, write a PNG.

``python -m lgbnd_service.demo`` or ``lgbnd demo`` (``--out demo_plan.png``). The PNG shows,
left to right: the terrain now, the target, the predicted terrain after the planned
trajectory (tool path in red); one colour scale, NaN grey.
"""

from __future__ import annotations

import argparse
import struct
import sys
import time
import zlib

import numpy as np

from lgbnd_types import Heightmap

_ANCHORS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)


def synthetic_bed(n: int = 16, res: float = 0.025, seed: int = 0) -> Heightmap:
    """A gently undulating n x n bed, about 5 cm high."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0, np.pi, n)
    data = 0.05 + 0.006 * np.sin(2 * x)[None] * np.cos(x)[:, None] + rng.uniform(0, 0.001, (n, n))
    return Heightmap(data.astype(np.float32), res, (0.0, 0.0))


def hole_target(bed: Heightmap, radius: float = 0.07, depth: float = 0.03) -> tuple[Heightmap, np.ndarray]:
    """The bed with a bowl dug in its middle, and the mask of the cells that matter (the bowl + a rim)."""
    xs, ys = bed.cell_centers()
    x0, x1, y0, y1 = bed.extent
    r = np.hypot(xs[None, :] - (x0 + x1) / 2, ys[:, None] - (y0 + y1) / 2)
    bowl = np.clip(1 - (r / radius) ** 2, 0, None) * depth
    mask = r <= radius * 1.3
    return Heightmap((bed.data - bowl).astype(np.float32), bed.resolution, bed.origin, bed.frame_id), mask


def _colour(data: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((np.nan_to_num(data, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1) * (len(_ANCHORS) - 1)
    i = np.minimum(t.astype(int), len(_ANCHORS) - 2)
    f = (t - i)[..., None]
    rgb = _ANCHORS[i] * (1 - f) + _ANCHORS[i + 1] * f
    rgb[np.isnan(data)] = 128
    return rgb.astype(np.uint8)


def write_png(path: str, rgb: np.ndarray) -> None:
    """Minimal PNG writer (8-bit RGB, no dependencies)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def render_panels(panels: list[np.ndarray], path_xy: np.ndarray | None, hm: Heightmap, scale: int = 12) -> np.ndarray:
    vals = np.concatenate([p[np.isfinite(p)] for p in panels])
    lo, hi = float(vals.min()), float(vals.max())
    imgs = []
    for k, p in enumerate(panels):
        img = _colour(p[::-1], lo, hi)  # rows along y: flip so +y is up
        img = np.repeat(np.repeat(img, scale, 0), scale, 1)
        if k == len(panels) - 1 and path_xy is not None:
            ny, nx = p.shape
            for x, y in path_xy:
                cx = int((x - hm.origin[0]) / hm.resolution * scale)
                cy = int((ny - (y - hm.origin[1]) / hm.resolution) * scale)
                img[max(cy - 2, 0) : cy + 2, max(cx - 2, 0) : cx + 2] = (230, 30, 30)
        imgs.append(img)
        imgs.append(np.full((img.shape[0], 6, 3), 255, np.uint8))
    return np.concatenate(imgs[:-1], axis=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_plan.png")
    ap.add_argument("--budget", type=float, default=15.0, help="planning budget, s (a CPU evaluates a few rollouts per second)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--url", help="use a running service instead of starting one")
    args = ap.parse_args(argv)

    from lgbnd_client import Client

    bed = synthetic_bed()
    target, mask = hole_target(bed)

    def run(url: str) -> None:
        with Client(url, api_key=None) as c:
            models = c.models()
            print(f"service {url}: models {[m['name'] for m in models]} (default {c.ready()['model']})")
            print(f"terrain: {bed.shape[1]}x{bed.shape[0]} heightmap at {bed.resolution * 100:g} cm; target: a bowl "
                  f"{(bed.data - target.data).max() * 100:.1f} cm deep; {int(mask.sum())} scored cells")  # fmt: skip
            t0 = time.perf_counter()
            x0, x1, y0, y1 = bed.extent  # entry points around the hole
            ws = (x0 + 0.25 * (x1 - x0), x1 - 0.25 * (x1 - x0), y0 + 0.25 * (y1 - y0), y1 - 0.25 * (y1 - y0))
            plan = c.plan(bed, target, mask, budget=args.budget, batch_size=args.batch_size, seed=0, workspace=ws)
            print(f"plan: {plan.params.family} in {time.perf_counter() - t0:.2f} s round trip "
                  f"({plan.rollouts} rollouts, {plan.iterations} iteration(s), stopped by {plan.stopped_by})")  # fmt: skip
            for k, v in plan.params.as_dict().items():
                print(f"  {k:<12} {v:9.4f}")
            if np.isfinite(plan.score):
                print(f"predicted L1 to target: {plan.score * 1e3:.2f} mm (now {plan.current_score * 1e3:.2f} mm)")
            else:
                print(f"not evaluated within the budget (now {plan.current_score * 1e3:.2f} mm); try a larger --budget")
            pred = plan.predicted
            if pred is None:  # fall back to predicting the chosen trajectory
                pred = c.predict(bed, plan.params).heightmap
            png = render_panels([bed.data, target.data, pred.data], plan.poses[:, :2], bed)
            write_png(args.out, png)
            print(f"wrote {args.out} (terrain now | target | predicted after the plan, tool path red)")

    if args.url:
        run(args.url)
    else:
        from lgbnd_service import Settings
        from lgbnd_service.server import running_server

        with running_server(Settings.from_env(embedded=True, max_plan_budget_s=max(60.0, args.budget))) as url:
            run(url)
    return 0


if __name__ == "__main__":
    sys.exit(main())
