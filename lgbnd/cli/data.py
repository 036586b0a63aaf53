"""``lgbnd data import``: a robot's ROS 2 recording (MCAP) -> an observed dataset folder for fine-tuning.

Other packages teach the command other kinds of file through the ``lgbnd.importers`` entry-point group
(pyproject.toml), as they add subcommands through ``lgbnd.commands``: each entry point loads an importer,
an object with

* ``what``: the kind of file in words ("a session log of the planning service"),
* ``claims(path) -> bool``: whether the file is of that kind (from its first bytes; never raises),
* ``run(path, out) -> str``: import it into the dataset folder ``out`` and return the line to print;
  a file it refuses is a ``ValueError`` with one line naming the problem, raised before anything is
  written.

A file an importer claims is imported by it, without the ROS options; any other file is a ROS 2
recording. The core knows no importer by name: the planning service adds its session logs.
"""

from __future__ import annotations

import argparse
from importlib.metadata import entry_points
from pathlib import Path

IMPORTER_GROUP = "lgbnd.importers"
# the options of a ROS 2 recording (dest by flag); None: not given (ImportSettings holds the defaults)
ROS_OPTIONS = {"--cloud-topic": "cloud_topic", "--tool-frame": "tool_frame", "--world-frame": "world_frame",
               "--workspace": "workspace", "--tool-offset": "tool_offset", "--max-gap": "max_gap", "--voxel": "voxel",
               "--contact-margin": "contact_margin", "--pad": "pad"}
ROS_REQUIRED = ("--cloud-topic", "--tool-frame", "--world-frame")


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


def file_importers() -> tuple[list, dict[str, str]]:
    """The importers of the ``lgbnd.importers`` entry points, and for each that cannot load (an extra
    missing) what to install, by entry-point name."""
    found, unavailable = [], {}
    for ep in sorted(entry_points(group=IMPORTER_GROUP), key=lambda e: e.name):
        try:
            found.append(ep.load())
        except ModuleNotFoundError as e:
            extras = list(ep.extras)
            what = f"the {', '.join(map(repr, extras))} extra" if extras else "a module that is not installed"
            hint = f"pip install 'lgbnd[{','.join(extras)}]'" if extras else "reinstall lgbnd"
            unavailable[ep.name] = f"{ep.name} files need {what} (no module {e.name!r}): {hint}"
    return found, unavailable


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def cmd_import(args) -> None:
    from lgbnd.cli.options import CLIError

    path = Path(args.recording).expanduser()
    given = [flag for flag, dest in ROS_OPTIONS.items() if getattr(args, dest) is not None]
    importers, unavailable = file_importers()
    for importer in importers:
        if importer.claims(path):
            if given:
                raise CLIError(f"{path.name} is {importer.what}: {_and(given)} "
                               f"{'is' if len(given) == 1 else 'are'} for ROS 2 recordings only")
            print(importer.run(path, args.out))
            return
    missing = [flag for flag in ROS_REQUIRED if flag not in given]
    if missing:
        from lgbnd.learn.recordings import check_readable

        check_readable(path)  # a file that is no MCAP at all says so first
        nor = "".join(f"; nor is it {i.what}" for i in importers)
        hints = "".join(f"; {line}" for line in unavailable.values())
        raise CLIError(f"{path.name}: a ROS 2 recording needs {_and(missing)}{nor}{hints}")
    _import_recording(args)


def _import_recording(args) -> None:
    from lgbnd.learn.observed import write_observed
    from lgbnd.learn.recordings import ImportSettings, import_recording, settings_dict

    settings = ImportSettings(**{dest: getattr(args, dest) for dest in ROS_OPTIONS.values()
                                 if getattr(args, dest) is not None})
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
                                      "episodes where the tool touches the terrain. A file of a kind another package "
                                      "adds (the planning service: its session logs, detected from the file) is "
                                      "imported without the ROS options (docs/your-robot-data.md).")
    imp.add_argument("recording", type=existing_file, metavar="FILE.mcap")
    ros = imp.add_argument_group("ROS 2 recordings (the first three required)")
    ros.add_argument("--cloud-topic", help="sensor_msgs/msg/PointCloud2 topic of the terrain")
    ros.add_argument("--tool-frame", help="TF frame of the scoop (its tip, +x forward, +z up through the bottom plate; "
                                          "else give --tool-offset)")
    ros.add_argument("--world-frame", help="TF frame the dataset is written in (z up)")
    imp.add_argument("--out", required=True, help="dataset folder to write (new, empty, or an earlier import)")
    ros.add_argument("--workspace", type=_numbers(6, "XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX"), metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                     help="world-frame box the clouds are cropped to, m (default: the tool's x-y path +- 0.2 m, all z)")
    ros.add_argument("--tool-offset", type=_numbers(6, "x,y,z,yaw,pitch,roll"), metavar="X,Y,Z,YAW,PITCH,ROLL",
                     help="the scoop tip's pose in --tool-frame, m and rad (default 0)")
    ros.add_argument("--max-gap", type=float,
                     help="s, the longest gap allowed between clouds or moving transforms (default 0.12: the 0.1 s "
                          "step plus a 10 Hz stream's jitter)")
    ros.add_argument("--voxel", type=float, help="m, voxel size the clouds are downsampled to (default 0.005)")
    ros.add_argument("--contact-margin", type=float,
                     help="m, a scoop point this close above the terrain's surface touches it (default 0.005)")
    ros.add_argument("--pad", type=float,
                     help="s, frames kept before the first and after the last contact of an episode (default 0.5)")
    imp.set_defaults(func=cmd_import)
