"""The ``station`` console command.

Each sub-command lives in its own module under ``station/`` and exposes
``configure(parser)``, which adds its arguments and sets ``func(args) -> int``. Only the module of
the command being run is imported (its imports reach NumPy, SciPy, OpenCV and the GL stack, about a
second), so ``station --help`` and each command start without the others' cost.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from drivers.errors import DeviceError
from pipeline.errors import PipelineError
from station import __version__
from station.errors import StationError

# Sub-commands in the order `station --help` lists them: (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    "doctor": ("station.cmd_doctor", "check this machine for capture, rendering and storage"),
    "session": ("station.cmd_session", "inspect stored sessions"),
    "capture": ("station.cmd_capture", "run a guided capture session (three views by default)"),
    "calibrate": ("station.cmd_calibrate",
                  "find the turntable axis (sphere) and check the projection (checkerboard)"),
    "landmarks": ("station.cmd_landmarks", "landmark templates, operator landmark files, automatic proposals"),
    "reprocess": ("station.cmd_reprocess", "reconstruct the textured face model of a stored session"),
    "simulate": ("station.cmd_simulate", "run the simulated scanner and turntable, or write a frame gallery"),
    "demo": ("station.cmd_demo", "simulated capture → reconstruction → animated face, all in one folder"),
    "animate": ("station.cmd_animate", "animate a reconstructed face: expressions or a timeline"),
}

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with every sub-command listed; ``command``'s own arguments added (None: none)."""
    parser = argparse.ArgumentParser(prog="station",
                                     description="Face-scanning station: capture, reconstruct, animate.")
    parser.add_argument("--version", action="version", version=f"station {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        if name == command:
            importlib.import_module(module).configure(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit status."""
    return _dispatch(argv)[0]


def run() -> NoReturn:
    """The console entry point: ``main`` on sys.argv, then exit. A command that sets
    ``exit_at_once`` (every file it wrote is closed and nothing it made needs cleaning up) exits
    without the interpreter's teardown of its modules, 0.1–0.3 s after a reconstruction."""
    rc, at_once = _dispatch(None)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # the reader went away (`station … | head`): what it did not read is dropped
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    if at_once:
        os._exit(rc)
    sys.exit(rc)


def _dispatch(argv: Sequence[str] | None) -> tuple[int, bool]:
    argv = list(sys.argv[1:] if argv is None else argv)
    # the only top-level options are --help and --version, so the first other word names the command
    parser = build_parser(next((a for a in argv if not a.startswith("-")), None))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR, False
    at_once = bool(getattr(args, "exit_at_once", False))
    try:
        return int(args.func(args)), at_once
    except (StationError, PipelineError, DeviceError, OSError) as exc:
        print(f"station {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR, at_once
    except KeyboardInterrupt:
        print(f"station {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED, at_once


if __name__ == "__main__":
    run()
