"""The ``lgbnd`` command line: one entry point, one subcommand per job.

The core's subcommands live in this package (``predict``, ``plan``, ``terrain``, ``train``,
``ship``, ``simulate``, ``data``). Other packages add theirs through the ``lgbnd.commands`` entry-point
group: each entry point is named after its subcommand and loads a ``register(subparsers)``
function; its extras (``name = "module:register [extra]"``) say what to install when it cannot
load. The planning service registers ``serve``, ``demo``, ``worker``, ``replay`` and ``log`` this
way, so this package knows nothing of it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points

# numpy, torch and the model load lazily inside the subcommands: `lgbnd --help` stays fast
from lgbnd.cli.options import CLIError, Parser
from lgbnd_types import TerrainError, TrajectoryError

CORE_COMMANDS = ("lgbnd.cli.predict", "lgbnd.cli.simulate", "lgbnd.cli.train", "lgbnd.cli.plan", "lgbnd.cli.ship",
                 "lgbnd.cli.terrain", "lgbnd.cli.data")
PLUGIN_GROUP = "lgbnd.commands"

# top-level modules an optional extra of the core provides -> the extra (imported only inside a command)
EXTRA_OF_MODULE = {"sapien": "sim", "open3d": "pointcloud", "mcap": "recordings", "mcap_ros2": "recordings"}


def _install_hint(extras: list[str]) -> str:
    return f"pip install 'lgbnd[{','.join(extras)}]'" if extras else "reinstall lgbnd"


def add_plugins(sub) -> dict[str, str]:
    """Register every ``lgbnd.commands`` entry point's subcommand; returns, for those that cannot load
    (a dependency missing), the one-line reason, by subcommand name."""
    unavailable = {}
    for ep in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
        try:
            register = ep.load()
        except ModuleNotFoundError as e:
            extras = list(ep.extras)
            what = f"the {', '.join(map(repr, extras))} extra" if extras else "a module that is not installed"
            unavailable[ep.name] = f"needs {what} (no module {e.name!r}): {_install_hint(extras)}"
            continue
        register(sub)
    return unavailable


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, str]]:
    """The ``lgbnd`` parser, and the subcommands that could not load with why (``add_plugins``)."""
    parser = Parser(prog="lgbnd", description="Localized graph-based neural dynamics for terrain",
                    formatter_class=argparse.RawDescriptionHelpFormatter)  # the epilog stays one line
    sub = parser.add_subparsers(dest="command", required=True)
    for module in CORE_COMMANDS:  # each adds its own subcommands; imports stay lazy inside them
        importlib.import_module(module).register(sub)
    unavailable = add_plugins(sub)
    if unavailable:
        hints = sorted(set(unavailable.values()))
        parser.epilog = f"not available here: {', '.join(unavailable)} ({'; '.join(h.split(': ', 1)[1] for h in hints)})"
    return parser, unavailable


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser, unavailable = build_parser()
    if argv and argv[0] in unavailable:
        print(f"lgbnd {argv[0]}: error: {unavailable[argv[0]]}", file=sys.stderr)
        return 2
    return run_command(parser.parse_args(argv))


def run_command(args: argparse.Namespace) -> int:
    """Run a parsed subcommand: its exit status, or 2 and one line for input it refuses (no traceback)."""
    try:
        status = args.func(args)  # a command may return its exit status (lgbnd plan: the verdict)
    except (CLIError, TerrainError, TrajectoryError, ValueError, FileNotFoundError, FloatingPointError) as e:
        print(f"lgbnd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        extra = EXTRA_OF_MODULE.get((e.name or "").partition(".")[0])
        if extra is None:
            raise
        hint = f"pip install 'lgbnd[{extra}]'"
        print(f"lgbnd {args.command}: error: needs the {extra!r} extra (no module {e.name!r}): {hint}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head`
        sys.stderr.close()
        return 0
    return int(status or 0)
