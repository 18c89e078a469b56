"""``station capture``: a guided three-view capture session (real devices or --simulate)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from pipeline.errors import SessionFormatError
from pipeline.session_format import Calibration
from station.capture import CaptureResult, CaptureSession, DeviceOpeners, check_session_dir
from station.config import StationConfig, load_config
from station.errors import StationError
from station.progress import OperatorUI

EXIT_INCOMPLETE = 3


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration written by ``station calibrate``."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        return Calibration.from_dict(data)
    except FileNotFoundError as exc:
        raise StationError(f"{p}: calibration file not found; run station calibrate first") from exc
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise StationError(f"{p}: not a calibration file written by station calibrate ({exc})") from exc


def real_openers(cfg: StationConfig) -> DeviceOpeners:
    """Open the configured devices through the driver API."""
    from drivers.scanner import Scanner
    from drivers.turntable import Turntable

    return DeviceOpeners(
        scanner=lambda: Scanner.open(cfg.scanner_uri, timeout_s=cfg.scanner_timeout_s),
        turntable=lambda: Turntable.open(cfg.turntable_port, tolerance_deg=cfg.turntable_tolerance_deg,
                                         feed_deg_per_min=cfg.turntable_feed_deg_min),
    )


def run_capture(cfg: StationConfig, out_dir: Path, *, simulate: bool = False, resume: bool = False,
                interactive: bool = False, sim_options: dict[str, Any] | None = None,
                ui: OperatorUI | None = None) -> CaptureResult:
    """Run one capture session (new in ``out_dir``, or resumed) and return what it did.

    ``simulate`` starts the simulated scanner and turntable (station.sim_rig) for the
    duration of the session; ``sim_options`` are passed to :func:`station.sim_rig.start_rig`.
    Raises StationError (with a resume hint) when the session cannot finish.
    """
    ui = ui or OperatorUI(interactive=interactive)
    check_session_dir(Path(out_dir), resume)  # before any device starts
    calibration = None
    if cfg.calibration_file:
        calibration = load_calibration(cfg.calibration_file)
    if simulate:
        from station.sim_rig import start_rig

        with start_rig(**(sim_options or {})) as rig:
            openers = rig.openers(cfg)
            session = CaptureSession(cfg, out_dir, openers, ui, calibration or rig.calibration(), resume=resume)
            return session.run()
    session = CaptureSession(cfg, out_dir, real_openers(cfg), ui, calibration, resume=resume)
    return session.run()


def _cmd(args: argparse.Namespace) -> int:
    cfg = load_config(args.config) if args.config else StationConfig()
    if args.resume and args.views:
        raise StationError("--views applies to a new session; a resumed session keeps its own plan and "
                           "takes the views still missing")
    if not args.simulate and (args.time_scale or args.motion_mm is not None):
        raise StationError("--time-scale and --motion-mm need --simulate")
    if args.views:
        cfg = cfg.with_views([v for part in args.views for v in part.split(",") if v])
    if args.max_retakes is not None:
        if args.max_retakes < 0:
            raise StationError("--max-retakes must be 0 or more")
        cfg = dataclasses.replace(cfg, max_retakes=args.max_retakes)
    if args.subject:
        cfg = dataclasses.replace(cfg, subject_id=args.subject)
    out = Path(args.resume or args.out)
    sim_options: dict[str, Any] = {"seed": args.seed}
    if args.time_scale:
        sim_options["time_scale"] = args.time_scale
    if args.motion_mm is not None:
        sim_options["scan_motion"] = {2: args.motion_mm}
    try:
        result = run_capture(cfg, out, simulate=args.simulate, resume=bool(args.resume),
                             interactive=not args.non_interactive, sim_options=sim_options)
    except SessionFormatError as exc:
        raise StationError(f"{out}: {exc}") from exc
    return 0 if result.complete else EXIT_INCOMPLETE


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Guided capture: preflight, one scan per planned view with quality gates "
                     "and retakes; every accepted view is saved at once. Exit code 3 means the "
                     "session is incomplete (resume it with --resume).")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", metavar="DIR", help="new session folder")
    where.add_argument("--resume", metavar="DIR", help="continue an interrupted session; takes only missing views")
    p.add_argument("--config", metavar="FILE", help="station configuration (JSON); defaults suit the simulator")
    p.add_argument("--simulate", action="store_true", help="use the simulated scanner and turntable")
    p.add_argument("--non-interactive", action="store_true",
                   help="never wait for the operator (scripts, CI); gates alone decide")
    p.add_argument("--views", nargs="+", metavar="NAME", help="capture only these planned views (e.g. front)")
    p.add_argument("--max-retakes", type=int, metavar="N", help="automatic retakes per view (default from config)")
    p.add_argument("--subject", metavar="ID", help="subject id recorded in the session")
    sim = p.add_argument_group("simulation (--simulate only)")
    sim.add_argument("--seed", type=int, default=0, help="virtual subject seed (default 0)")
    sim.add_argument("--time-scale", type=float, default=None,
                     help="run the simulated devices' clocks this many times faster (default real time)")
    sim.add_argument("--motion-mm", type=float, default=None,
                     help="the simulated subject moves this far (mm) during the first scan of the second "
                          "view, to show the motion gate and an automatic retake")
    p.set_defaults(func=_cmd)
