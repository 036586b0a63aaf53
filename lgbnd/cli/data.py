"""``lgbnd data import``: a robot's ROS 2 recording (MCAP) -> an observed dataset folder for fine-tuning."""

from __future__ import annotations

import argparse


def _numbers(count: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers ({what}), got {text!r}")
        return values

    return parse


def cmd_import(args) -> None:
    from lgbnd.learn.observed import write_observed
    from lgbnd.learn.recordings import ImportSettings, import_recording, settings_dict

    settings = ImportSettings(cloud_topic=args.cloud_topic, tool_frame=args.tool_frame, world_frame=args.world_frame,
                              max_gap=args.max_gap, workspace=args.workspace, tool_offset=args.tool_offset,
                              voxel=args.voxel, contact_margin=args.contact_margin, pad=args.pad)
    imported = import_recording(args.recording, settings)  # every check before anything is written
    manifest = write_observed(args.out, imported, settings_dict(settings))
    t = manifest["totals"]
    points = [e["points_per_frame"]["median"] for e in manifest["shards"][0]["episodes"]]
    print(f"{args.recording}: {t['episodes']} episodes, {t['frames']} frames at {settings.step:g} s "
          f"({t['contact_frames']} in contact) of {t['frames_sampled']} sampled, median {sorted(points)[len(points) // 2]:.0f} "
          f"points per frame -> {args.out}")


def register(sub) -> None:
    from lgbnd.cli.options import existing_file

    data = sub.add_parser("data", help="import robot recordings (ROS 2 MCAP) as datasets for fine-tuning")
    what = data.add_subparsers(dest="data_command", required=True)
    imp = what.add_parser("import", help="a ROS 2 MCAP recording (PointCloud2 + /tf) -> an observed dataset folder",
                          description="Read terrain clouds and the tool's transforms from a ROS 2 MCAP recording (no "
                                      "ROS install needed), resample them to the model's 0.1 s step and write the "
                                      "episodes where the tool touches the terrain (docs/your-robot-data.md).")
    imp.add_argument("recording", type=existing_file, metavar="FILE.mcap")
    imp.add_argument("--cloud-topic", required=True, help="sensor_msgs/msg/PointCloud2 topic of the terrain")
    imp.add_argument("--tool-frame", required=True, help="TF frame of the scoop (its tip, +x forward, +z up through "
                                                         "the bottom plate; else give --tool-offset)")
    imp.add_argument("--world-frame", required=True, help="TF frame the dataset is written in (z up)")
    imp.add_argument("--out", required=True, help="dataset folder to write (new, empty, or an earlier import)")
    imp.add_argument("--workspace", type=_numbers(6, "XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX"), metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                     help="world-frame box the clouds are cropped to, m (default: the tool's x-y path +- 0.2 m, all z)")
    imp.add_argument("--tool-offset", type=_numbers(6, "x,y,z,yaw,pitch,roll"), default=(0.0,) * 6,
                     metavar="X,Y,Z,YAW,PITCH,ROLL", help="the scoop tip's pose in --tool-frame, m and rad (default 0)")
    imp.add_argument("--max-gap", type=float, default=0.12,
                     help="s, the longest gap allowed between clouds or moving transforms (default 0.12: the 0.1 s "
                          "step plus a 10 Hz stream's jitter)")
    imp.add_argument("--voxel", type=float, default=0.005, help="m, voxel size the clouds are downsampled to (default 0.005)")
    imp.add_argument("--contact-margin", type=float, default=0.005,
                     help="m, a scoop point this close above the terrain's surface touches it (default 0.005)")
    imp.add_argument("--pad", type=float, default=0.5,
                     help="s, frames kept before the first and after the last contact of an episode (default 0.5)")
    imp.set_defaults(func=cmd_import)
