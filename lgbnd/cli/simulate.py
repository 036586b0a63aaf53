"""``lgbnd simulate``: generate training / held-out data with SAPIEN, in parallel processes, resumably.

Beds (one shard each, ``--episodes-per-bed`` episodes) are numbered 0, 1, ...; bed ``i``
uses terrain seed ``seed_offset + i``. Training uses offsets below 1,000,000 and
``--split heldout`` starts at 1,000,000, so held-out terrains are never training
terrains. ``--shard-index I --num-shards K`` keeps the beds with ``i % K == I`` (one
Kubernetes Indexed Job pod each). Finished shards are skipped, so rerunning the same
command resumes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from lgbnd.sim.dataset import (
    FORMAT,
    HELDOUT_SEED_OFFSET,
    build_manifest,
    default_data_dir,
    shard_done,
    write_json,
    write_shard,
)
from lgbnd.sim.episode import DEFAULT_GENERATOR, GENERATORS, MOTIONS_OF_GENERATOR, Material, SimConfig, SimConfigError
from lgbnd.model.tool import ScoopGeometry

PROG = "lgbnd simulate"


def _range(text: str) -> tuple[float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH numbers, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH, got {text!r}")
    return parts[0], parts[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = SimConfig.for_generator()
    m = Material()
    p.add_argument("--episodes", type=int, default=8, help="episodes to generate in total (default 8)")
    p.add_argument("--workers", type=int, default=1, help="parallel simulator processes (default 1)")
    p.add_argument("--generator", type=int, choices=GENERATORS, default=DEFAULT_GENERATOR,
                   help=f"generator version (default {DEFAULT_GENERATOR}): 1 draws the gentle scoops of the shipped "
                        "v1-v3 models' data, 2 the motions that dig (the planners' whole range, half of them into the "
                        "last cut, beds settled until they stop creeping); it sets the defaults of --episodes-per-bed, "
                        "--max-steps and --revisit")
    p.add_argument("--out", type=Path, default=None,
                   help="dataset directory (default $LGBND_DATA_DIR/<split>, else ~/.cache/lgbnd/data/<split>; "
                        "generator 2 and later: <split>-v<N> there)")
    p.add_argument("--split", choices=("train", "heldout"), default="train",
                   help="train: terrain seeds from 0; heldout: disjoint seeds from 1,000,000")
    p.add_argument("--seed-offset", type=int, default=None,
                   help="first terrain seed (default 0 for train, 1000000 for heldout)")
    p.add_argument("--shard-index", type=int, default=0, help="this worker's index among --num-shards (default 0)")
    p.add_argument("--num-shards", type=int, default=1, help="split the beds across this many jobs (default 1)")
    p.add_argument("--episodes-per-bed", type=int, default=None,
                   help=f"episodes run in sequence on one settled bed; one shard per bed (default {d.episodes_per_bed}; "
                        f"generator 1: {SimConfig().episodes_per_bed})")
    p.add_argument("--cubes", type=int, default=d.n_cubes, help=f"cubes per bed (default {d.n_cubes})")
    p.add_argument("--bed-side", type=float, default=d.bed_side, help=f"side of the square bed, m (default {d.bed_side})")
    p.add_argument("--cube-size", type=float, default=m.cube_size, help=f"cube edge, m (default {m.cube_size})")
    p.add_argument("--cube-density", type=float, default=m.density, help=f"kg/m^3 (default {m.density:g})")
    p.add_argument("--friction", type=float, default=m.static_friction,
                   help=f"static friction; dynamic = 8/9 of it (default {m.static_friction})")
    p.add_argument("--amplitude", type=_range, default=d.amplitude_range, metavar="LOW,HIGH",
                   help="range of terrain relief half-amplitudes, m (default %s,%s)" % d.amplitude_range)
    p.add_argument("--roughness", type=_range, default=d.roughness_range, metavar="LOW,HIGH",
                   help="range of diamond-square roughness in (0,1] (default %s,%s)" % d.roughness_range)
    p.add_argument("--max-steps", type=int, default=None,
                   help=f"max 0.1 s steps per episode (default {d.max_steps}; generator 1: {SimConfig().max_steps}); at "
                        f"least {MOTIONS_OF_GENERATOR[d.generator].fewest_max_steps} (generator 1: "
                        f"{MOTIONS_OF_GENERATOR[1].fewest_max_steps}): fewer fit almost none of the generator's pushes")
    p.add_argument("--tracked", type=int, default=d.n_tracked, help=f"tracked particles per episode (default {d.n_tracked})")
    p.add_argument("--dt", type=float, default=d.dt, help=f"physics step, s (default {d.dt})")
    p.add_argument("--position-iterations", type=int, default=d.position_iterations,
                   help=f"PhysX solver position iterations (default {d.position_iterations})")
    p.add_argument("--revisit", type=float, default=None, metavar="P",
                   help="probability that a scoop or push starts next to the last one's entry and cuts into what "
                        f"it dug, as a planner digging a hole does (default {d.p_revisit:g}; generator 1: "
                        f"{SimConfig().p_revisit:g})")
    p.add_argument("--no-heightmaps", action="store_true", help="do not store per-frame heightmaps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--manifest-only", action="store_true", help="only rebuild manifest.json from finished shards")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("simulate", help="generate training data with the SAPIEN simulator",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


class UsageError(ValueError):
    pass


def config_from_args(args) -> SimConfig:
    mat = Material(cube_size=args.cube_size, density=args.cube_density, static_friction=args.friction,
                   dynamic_friction=args.friction * 8.0 / 9.0)
    given = {k: v for k, v in (("episodes_per_bed", args.episodes_per_bed), ("max_steps", args.max_steps),
                               ("p_revisit", args.revisit)) if v is not None}
    cfg = SimConfig.for_generator(
        args.generator, material=mat, scoop=ScoopGeometry(), n_cubes=args.cubes, bed_side=args.bed_side,
        amplitude_range=tuple(args.amplitude), roughness_range=tuple(args.roughness), dt=args.dt,
        position_iterations=args.position_iterations, n_tracked=args.tracked,
        heightmap_resolution=0.0 if args.no_heightmaps else SimConfig().heightmap_resolution, **given)
    cfg.validate()
    return cfg


def plan(args) -> tuple[Path, int, list[int]]:
    """(out dir, seed offset, bed seeds owned by this shard), validating the options."""
    if args.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
    if not 1 <= args.workers <= 256:
        raise UsageError(f"--workers must be in [1, 256], got {args.workers}")
    if args.num_shards < 1:
        raise UsageError(f"--num-shards must be at least 1, got {args.num_shards}")
    if not 0 <= args.shard_index < args.num_shards:
        raise UsageError(f"--shard-index must be in [0, {args.num_shards - 1}] for --num-shards {args.num_shards}, "
                         f"got {args.shard_index}")
    offset = args.seed_offset
    if offset is None:
        offset = HELDOUT_SEED_OFFSET if args.split == "heldout" else 0
    if offset < 0:
        raise UsageError(f"--seed-offset must be non-negative, got {offset}")
    per_bed = args.episodes_per_bed if args.episodes_per_bed is not None else SimConfig.for_generator(args.generator).episodes_per_bed
    n_beds = math.ceil(args.episodes / per_bed) if per_bed >= 1 else 0
    if args.split == "train" and offset + n_beds > HELDOUT_SEED_OFFSET:
        raise UsageError(f"training seeds {offset}..{offset + n_beds - 1} would reach the held-out seeds "
                         f"(>= {HELDOUT_SEED_OFFSET}); lower --seed-offset or --episodes")
    if args.split == "heldout" and offset < HELDOUT_SEED_OFFSET:
        raise UsageError(f"held-out seeds must start at or above {HELDOUT_SEED_OFFSET} to stay disjoint from "
                         f"training seeds, got --seed-offset {offset}")
    out = args.out if args.out is not None else default_data_dir() / (
        args.split if args.generator == 1 else f"{args.split}-v{args.generator}")
    seeds = [offset + i for i in range(n_beds) if i % args.num_shards == args.shard_index]
    return Path(out).expanduser(), offset, seeds


def _check_dataset_file(out: Path, split: str, offset: int, cfg: SimConfig) -> None:
    path = out / "dataset.json"
    want = {"format": FORMAT, "split": split, "seed_offset": offset, "config": json.loads(json.dumps(cfg.to_dict()))}
    if path.exists():
        have = json.loads(path.read_text())
        try:  # a field added to SimConfig after the data were made reads as its default
            have["config"] = json.loads(json.dumps(SimConfig.from_dict(have["config"]).to_dict()))
        except (KeyError, TypeError):
            pass
        if have != want:
            diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
            detail = ""
            if "config" in diff:
                hc, wc = have.get("config") or {}, want["config"]
                detail = " (config fields: " + ", ".join(sorted(k for k in set(hc) | set(wc) if hc.get(k) != wc.get(k))) + ")"
            raise UsageError(f"{out} already holds data generated with different settings: {', '.join(diff)}{detail}; "
                             f"use another --out or the original options")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json(path, want)


def _work(seed: int, cfg_dict: dict, out: str, split: str, parent: int) -> dict:
    """Worker process: simulate one bed and write its shard (none once ``parent``, the command, has exited:
    a worker left behind must not go on writing beds it was handed before)."""
    import os

    from lgbnd.sim.episode import run_bed

    if os.getppid() != parent:
        return {"seed": seed, "ok": False, "error": "the lgbnd simulate process that started this bed has exited"}

    cfg = SimConfig.from_dict(cfg_dict)
    try:
        bed_info, episodes = run_bed(seed, cfg)
        side = write_shard(Path(out), split, bed_info, episodes)
        return {"seed": seed, "ok": True, "episodes": side["episodes"], "wall_s": bed_info["wall_s"], "bytes": side["bytes"]}
    except Exception as exc:  # reported by the parent; the shard is retried on the next run
        return {"seed": seed, "ok": False, "error": f"{type(exc).__name__}: {exc}"}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args) -> int:
    try:
        cfg = config_from_args(args)
        out, offset, seeds = plan(args)
        _check_dataset_file(out, args.split, offset, cfg)
    except (UsageError, SimConfigError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: cannot use the output directory: {exc}", file=sys.stderr)
        return 2
    if args.manifest_only:
        m = build_manifest(out)
        print(json.dumps(m["totals"]))
        return 0
    todo = [s for s in seeds if not shard_done(out, s)]
    k = cfg.episodes_per_bed
    print(f"{PROG}: {out}: {len(seeds)} beds x {k} episodes in this shard, {len(seeds) - len(todo)} already done, "
          f"{len(todo)} to run on {args.workers} process(es)", file=sys.stderr, flush=True)
    failures = []
    t0 = time.perf_counter()
    if todo:
        from tqdm import tqdm
        import multiprocessing as mp

        bar = tqdm(total=len(todo) * k, unit="ep", disable=args.no_progress, dynamic_ncols=True, smoothing=0.1)
        flagged = 0
        cfg_dict = cfg.to_dict()
        ex = ProcessPoolExecutor(max_workers=min(args.workers, len(todo)), mp_context=mp.get_context("spawn"))
        previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops the workers too, as Ctrl-C does
        try:
            futs = [ex.submit(_work, s, cfg_dict, str(out), args.split, os.getpid()) for s in todo]
            for fut in as_completed(futs):
                r = fut.result()
                if r["ok"]:
                    flagged += sum(not e["ok"] for e in r["episodes"])
                    bar.set_postfix(flagged=flagged, last_bed_s=r["wall_s"], refresh=False)
                else:
                    failures.append(r)
                    bar.write(f"{PROG}: bed {r['seed']} failed: {r['error']}")
                bar.update(k)
            ex.shutdown()
        except KeyboardInterrupt:
            for proc in list((getattr(ex, "_processes", None) or {}).values()):  # the beds in progress end here
                proc.terminate()
            ex.shutdown(wait=False, cancel_futures=True)
            bar.close()
            build_manifest(out)
            print(f"{PROG}: interrupted; finished shards are kept, rerun the same command to resume", file=sys.stderr)
            return 130
        finally:
            signal.signal(signal.SIGTERM, previous)
        bar.close()
    m = build_manifest(out)
    t = m["totals"]
    print(f"{PROG}: done in {time.perf_counter() - t0:.0f} s; dataset has {t['episodes']} episodes "
          f"({t['ok']} ok, {t['flagged_flung']} flung, {t['flagged_lost']} lost, {t['flagged_creep']} creep), "
          f"{t['bytes'] / 1e6:.1f} MB; manifest {out / 'manifest.json'}", file=sys.stderr)
    if failures:
        print(f"{PROG}: error: {len(failures)} bed(s) failed (see above); rerun to retry them", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
