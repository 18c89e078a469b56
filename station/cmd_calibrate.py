"""``station calibrate``: turntable axis from a sphere scanned at several angles, projection check.

1. The calibration sphere (known radius) sits off-centre on the table. It is scanned at each
   angle; each scan's sphere centre is fitted (scanner frame); the centres lie on a circle
   whose axis is the turntable axis (station.calibration_fit).
2. The planar checkerboard faces the scanner at 0°: its corners in RGB and its plane in the
   range image check the scanner projection (reprojection, flatness, square size).
3. The result is a versioned calibration file (the pipeline.session_format.Calibration
   fields plus the full report) that every later capture session records.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.scanner import Scanner
from drivers.turntable import Turntable
from pipeline.geometry import Intrinsics
from pipeline.session_format import Calibration, utc_now, write_atomic
from station.calibration_fit import (
    AxisFit,
    FitError,
    SphereFit,
    TargetCheck,
    check_planar_target,
    fit_sphere,
    fit_turntable_axis,
    sphere_points,
)
from station.config import StationConfig, load_config
from station.errors import StationError
from station.progress import OperatorUI

DEFAULT_ANGLES = (-60.0, -30.0, 0.0, 30.0, 60.0)
# Corner positions measure the square size to about ±0.1 % (simulated boards, exact set-up):
# smaller scale errors are left alone rather than replaced by that measurement noise.
FOCAL_REFINE_MIN_PCT = 0.15
CALIBRATION_KIND = "facescan-calibration"


@dataclass(frozen=True)
class CalibrationLimits:
    """Residuals above these make the calibration fail (mm, deg, px)."""

    max_sphere_rms_mm: float = 0.5
    max_axis_radial_rms_mm: float = 0.5
    max_axis_plane_rms_mm: float = 0.5
    max_angle_rms_deg: float = 0.2
    max_radius_error_mm: float = 1.0
    max_reprojection_px: float = 1.0
    max_square_error_mm: float = 0.3


@dataclass(frozen=True)
class CalibrationRun:
    calibration: Calibration
    spheres: list[SphereFit]
    free_radii_mm: list[float]
    axis: AxisFit
    target: TargetCheck | None
    failures: list[str]


def measure(scanner: Scanner, turntable: Turntable, ui: OperatorUI, K: Intrinsics, *,
            angles: Sequence[float], sphere_radius_mm: float, board: tuple[int, int], square_mm: float,
            place_target: Callable[[str], None], limits: CalibrationLimits, source: str) -> CalibrationRun:
    """Scan the sphere at ``angles`` (deg) and the checkerboard at 0°, fit, and check against ``limits``.

    The checkerboard's square size, measured with the nominal intrinsics ``K``, gives the
    focal-length error (lateral scale ∝ 1/f); when it exceeds FOCAL_REFINE_MIN_PCT the focal
    length is refined by it before the sphere centres and the axis are fitted. The square
    error before refinement is reported as the projection check, and the sphere's freely
    fitted radius checks the refined scale.
    """
    place_target("sphere")
    ranges, measured_angles = [], []
    for a in angles:
        with ui.step(f"Turning the table to {a:+.0f}°"):
            measured_angles.append(float(turntable.move_to(a)))
        with ui.step(f"Scanning the sphere at {a:+.0f}°"):
            ranges.append(scanner.scan().range.mm())

    place_target("checkerboard")
    with ui.step("Turning the table to 0°"):
        turntable.move_to(0.0)
    with ui.step("Scanning the checkerboard"):
        board_scan = scanner.scan()
    target: TargetCheck | None
    try:
        target = check_planar_target(board_scan.range.mm(), board_scan.rgb.pixels, K, board, square_mm)
    except FitError as exc:
        ui.say(f"  projection check failed: {exc}")
        target = None
    refined_pct = 0.0
    if target is not None:
        s = target.square_size_mm / square_mm
        if abs(s - 1.0) * 100.0 > FOCAL_REFINE_MIN_PCT:
            K = Intrinsics(K.fx * s, K.fy * s, K.cx, K.cy, K.k1, K.k2)
            refined_pct = 100.0 * (s - 1.0)
            ui.say(f"  checkerboard squares measure {target.square_size_mm:.3f} mm of {square_mm:g}: focal length "
                   f"refined by {refined_pct:+.3f} % to {K.fx:.2f} px")

    centres, spheres, free = [], [], []
    for a, rng in zip(angles, ranges, strict=True):
        try:
            pts = sphere_points(rng, K)
            fit = fit_sphere(pts, radius_mm=sphere_radius_mm)
            free.append(fit_sphere(pts).radius_mm)
        except FitError as exc:
            raise StationError(f"sphere at {a:+.0f}°: {exc}") from exc
        spheres.append(fit)
        centres.append(fit.center_mm)
        ui.say(f"  {a:+6.1f}°  centre ({fit.center_mm[0]:8.2f}, {fit.center_mm[1]:8.2f}, {fit.center_mm[2]:8.2f}) mm"
               f"  fit rms {fit.rms_mm:.3f} mm  free radius {free[-1]:.2f} mm  ({fit.n_points} points)")
    try:
        axis = fit_turntable_axis(np.array(centres), np.array(measured_angles))
    except FitError as exc:
        raise StationError(f"turntable axis: {exc}") from exc

    failures = []
    worst_sphere = max(s.rms_mm for s in spheres)
    radius_err = float(np.median(free)) - sphere_radius_mm
    checks = [
        (worst_sphere <= limits.max_sphere_rms_mm, f"sphere fit rms {worst_sphere:.3f} mm"),
        (axis.radial_rms_mm <= limits.max_axis_radial_rms_mm, f"axis circle rms {axis.radial_rms_mm:.3f} mm"),
        (axis.plane_rms_mm <= limits.max_axis_plane_rms_mm, f"axis plane rms {axis.plane_rms_mm:.3f} mm"),
        (axis.angle_rms_deg <= limits.max_angle_rms_deg, f"table angle rms {axis.angle_rms_deg:.3f}°"),
        (abs(radius_err) <= limits.max_radius_error_mm, f"sphere radius error {radius_err:+.2f} mm"),
    ]
    if target is None:
        checks.append((False, "checkerboard not measured"))
    else:
        checks += [
            (target.reprojection_rms_px <= limits.max_reprojection_px,
             f"checkerboard reprojection {target.reprojection_rms_px:.2f} px"),
            (abs(target.square_size_error_mm) <= limits.max_square_error_mm,
             f"checkerboard square size error {target.square_size_error_mm:+.3f} mm"),
        ]
    failures = [text for ok, text in checks if not ok]

    residuals = {
        "sphere_fit_rms_mm": worst_sphere,
        "sphere_radius_error_mm": radius_err,
        "axis_radial_rms_mm": axis.radial_rms_mm,
        "axis_plane_rms_mm": axis.plane_rms_mm,
        "axis_angle_rms_deg": axis.angle_rms_deg,
        "axis_angle_offset_deg": axis.angle_offset_deg,
        "sphere_circle_radius_mm": axis.circle_radius_mm,
    }
    if target is not None:
        residuals["focal_refinement_pct"] = refined_pct
        residuals.update({
            "target_reprojection_rms_px": target.reprojection_rms_px,
            "target_plane_rms_mm": target.plane_rms_mm,
            "target_square_size_error_mm": target.square_size_error_mm,
            "target_range_rgb_offset_mm": target.range_rgb_offset_mm,
        })
    p, d = axis.point_mm, axis.direction
    cal = Calibration(
        range_intrinsics=K, axis_point_mm=(float(p[0]), float(p[1]), float(p[2])),
        axis_direction=(float(d[0]), float(d[1]), float(d[2])),
        id=f"calib-{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%SZ}-{secrets.token_hex(3)}",
        source=source, created=utc_now(), residuals={k: float(v) for k, v in residuals.items()})
    return CalibrationRun(cal, spheres, free, axis, target, failures)


def calibration_document(run: CalibrationRun, angles: Sequence[float], extra: dict[str, Any]) -> dict[str, Any]:
    """The calibration file: Calibration fields plus the measurements behind them."""
    doc = run.calibration.to_dict()
    doc["kind"] = CALIBRATION_KIND
    doc["passed"] = not run.failures
    doc["failures"] = run.failures
    doc["measurements"] = {
        "angles_deg": [float(a) for a in angles],
        "sphere_centres_mm": [[float(x) for x in s.center_mm] for s in run.spheres],
        "sphere_free_radius_mm": [float(r) for r in run.free_radii_mm],
        "target": None if run.target is None else {k: float(v) for k, v in dataclasses.asdict(run.target).items()},
        **extra,
    }
    return doc


def _parse_board(text: str) -> tuple[int, int]:
    try:
        c, r = (int(x) for x in text.lower().split("x"))
    except ValueError as exc:
        raise StationError(f"--board must be COLSxROWS of inner corners, e.g. 9x7; got {text!r}") from exc
    if c < 2 or r < 2:
        raise StationError("--board needs at least 2x2 inner corners")
    return c, r


def _cmd(args: argparse.Namespace) -> int:
    cfg = load_config(args.config) if args.config else StationConfig()
    ui = OperatorUI(interactive=not args.non_interactive)
    angles = tuple(args.angles) if args.angles else DEFAULT_ANGLES
    if len(angles) < 3:
        raise StationError("--angles needs at least 3 angles (spread over 60° or more)")
    board = _parse_board(args.board)
    out = Path(args.out)
    K = Intrinsics.for_field_of_view(cfg.scan_settings["fov_deg"])

    def run(scanner: Scanner, turntable: Turntable, place: Callable[[str], None], source: str,
            truth_of: Callable[[Calibration], dict[str, float]] | None) -> int:
        ident = scanner.identify()
        ui.say(f"Scanner {ident.manufacturer} {ident.model} serial {ident.serial}; turntable Grbl {turntable.version}")
        scanner.configure(**cfg.scan_settings)
        turntable.zero()
        result = measure(scanner, turntable, ui, K, angles=angles, sphere_radius_mm=args.sphere_radius_mm,
                         board=board, square_mm=args.square_mm, place_target=place,
                         limits=CalibrationLimits(), source=source)
        turntable.move_to(0.0)
        extra: dict[str, Any] = {"scanner": f"{ident.manufacturer},{ident.model},{ident.serial},{ident.firmware}"}
        truth = truth_of(result.calibration) if truth_of is not None else {}
        if truth:
            extra["simulator_truth"] = truth
        doc = calibration_document(result, angles, extra)
        write_atomic(out, (json.dumps(doc, indent=2) + "\n").encode("utf-8"))
        r = result.calibration.residuals
        a = result.axis
        ui.say(f"Turntable axis: point ({a.point_mm[0]:.2f}, {a.point_mm[1]:.2f}, {a.point_mm[2]:.2f}) mm, "
               f"direction ({a.direction[0]:.4f}, {a.direction[1]:.4f}, {a.direction[2]:.4f})")
        ui.say(f"Residuals: sphere fit {r['sphere_fit_rms_mm']:.3f} mm, circle {r['axis_radial_rms_mm']:.3f} mm, "
               f"plane {r['axis_plane_rms_mm']:.3f} mm, angle {r['axis_angle_rms_deg']:.3f}°, "
               f"radius error {r['sphere_radius_error_mm']:+.3f} mm")
        if result.target is not None:
            t = result.target
            ui.say(f"Projection check: {t.corners_found} corners, reprojection {t.reprojection_rms_px:.3f} px, "
                   f"board flatness {t.plane_rms_mm:.3f} mm, square size {t.square_size_mm:.3f} mm "
                   f"({t.square_size_error_mm:+.3f} mm)")
        if truth:
            ui.say(f"Against the simulator's truth: axis point off by {truth['axis_point_error_mm']:.3f} mm, "
                   f"direction off by {truth['axis_direction_error_deg']:.4f}°")
        if result.failures:
            ui.say(f"Calibration FAILED: {'; '.join(result.failures)}. Written to {out} marked as failed.")
            return 3
        ui.say(f"Calibration {result.calibration.id} written to {out}")
        return 0

    if args.simulate:
        from station.sim_rig import start_rig

        with start_rig(seed=args.seed, target="sphere", time_scale=args.time_scale or 1.0) as rig:
            scanner = rig.open_scanner(cfg.scanner_timeout_s)
            turntable = rig.open_turntable()
            try:
                def place(name: str) -> None:
                    ui.say(f"Place the calibration {name} on the turntable (simulated).")
                    rig.place_target(name)
                return run(scanner, turntable, place, "station calibrate (simulated)", rig.axis_errors)
            finally:
                scanner.close()
                turntable.close()
    scanner = Scanner.open(cfg.scanner_uri, timeout_s=cfg.scanner_timeout_s)
    turntable = Turntable.open(cfg.turntable_port)
    try:
        def place_real(name: str) -> None:
            where = "off-centre on the turntable, about 100 mm from the axis" if name == "sphere" else \
                "on the turntable, facing the scanner"
            if not ui.wait_ready(f"Place the calibration {name} {where}"):
                raise StationError("calibration stopped by the operator")
        return run(scanner, turntable, place_real, "station calibrate", None)
    finally:
        scanner.close()
        turntable.close()


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Scan the calibration sphere at several table angles, fit the turntable "
                     "axis, check the projection on the checkerboard, and write a versioned "
                     "calibration file. Exit code 3 means a residual is out of limits.")
    p.add_argument("--out", metavar="CALIB.json", required=True, help="calibration file to write")
    p.add_argument("--config", metavar="FILE", help="station configuration (devices, scan settings)")
    p.add_argument("--simulate", action="store_true", help="use the simulated scanner, turntable and targets")
    p.add_argument("--non-interactive", action="store_true", help="do not wait for the operator")
    p.add_argument("--angles", type=float, nargs="+", metavar="DEG", help="table angles (default -60 -30 0 30 60)")
    p.add_argument("--sphere-radius-mm", type=float, default=60.0, help="calibration sphere radius (default 60)")
    p.add_argument("--board", default="9x7", help="checkerboard inner corners COLSxROWS (default 9x7)")
    p.add_argument("--square-mm", type=float, default=25.0, help="checkerboard square size (default 25)")
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--time-scale", type=float, default=None, help="simulated device clocks speed-up")
    p.set_defaults(func=_cmd)
