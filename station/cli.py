"""The ``station`` console command.

Each sub-command lives in its own module under ``station/`` and exposes
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from drivers.errors import DeviceError
from pipeline.errors import PipelineError
from station import __version__
from station.errors import StationError

# Sub-command modules, in the order `station --help` lists them.
COMMANDS: tuple[str, ...] = (
    "station.cmd_doctor",
    "station.cmd_session",
    "station.cmd_capture",
    "station.cmd_calibrate",
    "station.cmd_landmarks",
    "station.cmd_reprocess",
    "station.cmd_simulate",
    "station.cmd_demo",
    "station.cmd_animate",
)

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="station",
                                     description="Face-scanning station: capture, reconstruct, animate.")
    parser.add_argument("--version", action="version", version=f"station {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        return int(args.func(args))
    except (StationError, PipelineError, DeviceError, OSError) as exc:
        print(f"station {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"station {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
