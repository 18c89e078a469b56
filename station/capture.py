"""The guided capture session: preflight, one scan per planned view (and with ``motion_rescan`` a
quick re-scan for the motion gate, kept in the session too), gates, retakes, resume.

Every attempt is written to the session the moment it is captured (pipeline.session_format
writes atomically), so a session stopped at any point — SIGKILL, an unplugged device, a
power cut — keeps every accepted view, and ``resume`` takes only the views still missing.
The station reaches the devices only through the driver API (drivers.scanner,
drivers.turntable); the functions that open them are passed in, so a session runs the
same against real hardware and against the emulators started by station.sim_rig.
"""

from __future__ import annotations

import errno
import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceReportedError,
    DeviceTimeout,
    ProtocolError,
    TurntableAlarm,
)
from drivers.scanner import Scanner, ScanResult
from drivers.turntable import Turntable, TurntableStalled
from pipeline.session_format import MANIFEST, Calibration, SessionWriter, ViewCapture, read_session
from station import __version__
from station.config import StationConfig, ViewPlan
from station.errors import StationError
from station.preview import encode_preview
from station.progress import OperatorUI
from station.quality import QualityReport, evaluate_view

LOG_NAME = "capture.log"
PREVIEW_DIR = "previews"
DISK_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT, errno.EFBIG, errno.EPERM}
RECONNECT_DELAYS_S = (0.2, 0.5, 1.0, 2.0, 4.0)
RECONNECT_CYCLES = 3
TRANSIENT_RETRIES = 2

log = logging.getLogger("station.capture")


# Simulator hooks: the RGB pixels of a received frame → the simulated operator's clicks / ground truth.
LandmarkOracle = Callable[[NDArray[np.uint8]], Mapping[str, tuple[float, float]] | None]
TruthOracle = Callable[[NDArray[np.uint8]], Mapping[str, Any] | None]


@dataclass
class DeviceOpeners:
    """How to open (and re-open after an unplug) each device, plus optional simulator hooks.

    ``scanner`` returns a drivers.scanner.Scanner, ``turntable`` a drivers.turntable.Turntable.
    """

    scanner: Callable[[], Scanner]
    turntable: Callable[[], Turntable]
    landmarks: LandmarkOracle | None = None
    truth: TruthOracle | None = None


@dataclass
class CaptureResult:
    """What a session run did. ``complete`` means every planned view has an accepted attempt."""

    session_dir: Path
    accepted: dict[str, str] = field(default_factory=dict)      # view name → view id
    rejected: list[str] = field(default_factory=list)           # ids written as rejected/retaken
    missing: list[str] = field(default_factory=list)            # planned names still without an accepted view
    failed_gates: dict[str, str] = field(default_factory=dict)  # name → reason, views that ran out of retakes
    resumed: bool = False
    stopped_by_operator: bool = False

    @property
    def complete(self) -> bool:
        return not self.missing


class CaptureStopped(StationError):
    """The operator stopped the session; what was captured is kept."""


# ----------------------------------------------------------------------------- helpers

SUBJECT_WORDS = {
    "front": "look straight at the scanner lens, relax your face, keep your mouth closed",
    "right45": "the chair will turn so the scanner sees your right cheek; keep looking straight ahead",
    "left45": "the chair will turn so the scanner sees your left cheek; keep looking straight ahead",
}


def subject_instruction(view: ViewPlan) -> str:
    words = SUBJECT_WORDS.get(view.name, f"the chair will turn to {view.angle_deg:+.0f}°; keep looking straight ahead")
    return f"{words}. Hold still for a few seconds when I say so."


def _preview_title(view_id: str, status: str, reason: str) -> str:
    """Preview caption: id and status, then the reason cut into short lines."""
    lines = [f"{view_id} {status}"]
    words = reason.split()
    while words and len(lines) < 4:
        line = ""
        while words and len(line) + len(words[0]) < 60:
            line += (" " if line else "") + words.pop(0)
        lines.append(line or words.pop(0))
    return "\n".join(lines)


def summary_line(view_id: str, status: str, angle: float, rep: QualityReport, preview_rel: str) -> str:
    """One line per attempt: id, status, angle and the key gate values."""
    def val(name: str, fmt: str) -> str:
        try:
            v = rep.gate(name).value
        except KeyError:
            return "–"
        return format(v, fmt) if np.isfinite(v) else "–"
    return (f"{view_id:<11} {status:<8} {angle:+7.2f}°  valid {val('valid_fraction', '.0%')}  "
            f"hole {val('largest_hole', '.0f')} mm²  noise {val('depth_noise', '.2f')} mm  "
            f"motion {val('motion', '.2f')} mm  standoff {val('standoff', '.0f')} mm  → {preview_rel}")


class _QuietFileHandler(logging.FileHandler):
    """A log file that never turns a full disk into a traceback: the session error says it."""

    def handleError(self, record: logging.LogRecord) -> None:
        pass


def _disk_error(exc: OSError, root: Path, result: CaptureResult) -> StationError:
    what = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exhausted",
            errno.EROFS: "the disk is read-only", errno.EFBIG: "the file-size limit was reached"}.get(
        exc.errno or 0, "permission denied")
    kept = ", ".join(result.accepted.values()) or "none"
    return StationError(
        f"cannot write to {root}: {what} ({exc.strerror}). Views already captured are safe (accepted: {kept}). "
        f"Free space or fix the permissions, then run: station capture --resume {root}")


# ----------------------------------------------------------------------------- the session

class CaptureSession:
    """One capture run on a session directory (new or resumed). Call :meth:`run` once."""

    def __init__(self, cfg: StationConfig, root: Path, openers: DeviceOpeners, ui: OperatorUI,
                 calibration: Calibration | None = None, resume: bool = False,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg = cfg
        self.root = Path(root)
        self.openers = openers
        self.ui = ui
        self.calibration = calibration
        self.resume = resume
        self._sleep = sleep
        self.scanner: Scanner | None = None
        self.turntable: Turntable | None = None
        self.writer: SessionWriter | None = None
        self.idn = ""
        self.banner = ""
        self.result = CaptureResult(self.root, resumed=resume)
        self._log_handler: logging.Handler | None = None
        self._plan: list[ViewPlan] = list(cfg.views)
        self._state = "new"
        self._recorded_devices: dict[str, str] = {}

    @property
    def _sc(self) -> Scanner:
        assert self.scanner is not None, "scanner used before preflight opened it"
        return self.scanner

    @property
    def _tt(self) -> Turntable:
        assert self.turntable is not None, "turntable used before preflight opened it"
        return self.turntable

    # -- public
    def run(self) -> CaptureResult:
        """Preflight, then capture every planned view still missing. Raises StationError on failure.

        Device and disk failures end with a message that says what happened and how to
        resume; the session on disk is intact in every case.
        """
        try:
            self._open_session_dir()
            if self.resume and self._state == "complete":
                self.ui.say(f"{self.root} is already complete ({', '.join(self.result.accepted.values())}); "
                            "nothing to capture.")
                return self.result
            self._preflight()
            self._open_writer()
            todo = [v for v in self._plan if v.name not in self.result.accepted]
            if self.resume:
                have = ", ".join(self.result.accepted) or "none"
                self.ui.say(f"Resuming {self.root}: accepted views kept: {have}; "
                            f"to capture: {', '.join(v.name for v in todo) or 'nothing'}")
            for i, view in enumerate(todo, start=1):
                self._capture_view(view, i, len(todo))
            self._finish()
            return self.result
        except OSError as exc:
            if exc.errno in DISK_ERRNOS:
                log.error("disk error: %s", exc)
                raise _disk_error(exc, self.root, self.result) from exc
            raise
        except DeviceError as exc:
            log.error("device error: %s", exc)
            raise StationError(f"{exc}. {self._resume_hint()}") from exc
        finally:
            self._close()

    # -- steps
    def _open_session_dir(self) -> None:
        check_session_dir(self.root, self.resume)
        if self.resume:
            session = read_session(self.root, verify=True)
            self._plan = [ViewPlan(n, a) for n, a in session.plan]
            for v in session.accepted_views():
                self.result.accepted[v.name] = v.id
            self.calibration = session.calibration
            self._recorded_devices = dict(session.manifest["devices"])
            self._state = str(session.manifest["state"])
        else:
            if self.calibration is None:
                raise StationError("no calibration: run station calibrate first and name the file in the "
                                   "config (calibration_file), or use --simulate")
        self.root.mkdir(parents=True, exist_ok=True)
        self._log_handler = _QuietFileHandler(self.root / LOG_NAME, encoding="utf-8")
        self._log_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(self._log_handler)
        log.setLevel(logging.INFO)
        log.info("station %s capture %s in %s", __version__, "resume" if self.resume else "start", self.root)

    def _preflight(self) -> None:
        ui = self.ui
        ui.say("Preflight: connecting to the scanner and the turntable.")
        with ui.step("Opening the scanner"):
            self.scanner = self._recover("scanner", "open", self.openers.scanner, reopen=False)
        ident = self._recover("scanner", "identify", lambda: self._sc.identify())
        self.idn = f"{ident.manufacturer},{ident.model},{ident.serial},{ident.firmware}"
        with ui.step("Opening the turntable"):
            self.turntable = self._recover("turntable", "open", self.openers.turntable, reopen=False)
        self.banner = f"Grbl {self._tt.version} on {self._tt.port}"
        ui.say(f"  scanner:   {self.idn}")
        ui.say(f"  turntable: {self.banner or 'GRBL turntable'}")
        log.info("scanner %s; turntable %s", self.idn, self.banner)
        if self.resume:
            self._check_same_devices()
        with ui.step("Homing the turntable" if self.cfg.home_on_start else "Zeroing the turntable"):
            if self.cfg.home_on_start:
                self._recover("turntable", "home", lambda: self._tt.home())
            elif not self.resume:
                # A fresh session defines 0° where the table stands; a resumed one keeps the old zero
                # (GRBL keeps its position across our reconnect), so angles stay comparable.
                self._recover("turntable", "zero", lambda: self._tt.zero())
        s = self.cfg.scan_settings
        ui.say(f"  laser {s['laser_power_pct']:.0f} %, focus {s['focus_mm']:.0f} mm, field of view "
               f"{s['fov_deg']:.0f}°, exposure {s['exposure_ms']:g} ms, gain {s['gain_db']:g} dB")
        self._recover("scanner", "configure", lambda: self._sc.configure(**s))

    def _check_same_devices(self) -> None:
        """A resumed session must use the scanner it started with (its calibration belongs to it)."""
        before = self._recorded_devices.get("scanner", "")
        if before and _idn_identity(before) != _idn_identity(self.idn):
            raise StationError(f"this session was started with scanner {before!r} but {self.idn!r} is connected; "
                               "resume with the same scanner, or start a new session")

    def _open_writer(self) -> None:
        if self.resume:
            self.writer = SessionWriter.open(self.root)
            self._restore_previews()
            return
        assert self.calibration is not None
        self.writer = SessionWriter.create(
            self.root, subject_id=self.cfg.subject_id,
            devices={"scanner": self.idn, "turntable": self.banner or "GRBL"},
            calibration=self.calibration, software_version=__version__,
            plan=[(v.name, v.angle_deg) for v in self._plan])
        log.info("session %s created, calibration %s", self.writer.manifest["session_id"], self.calibration.id)
        self.ui.say(f"Session {self.writer.manifest['session_id']} in {self.root} "
                    f"(calibration {self.calibration.id})")

    def _restore_previews(self) -> None:
        """Re-make previews a stop right after a view's write left out (the view itself is complete)."""
        assert self.writer is not None
        session = self.writer.session()
        have = set(session.attachments("preview"))
        for v in session.views:
            rel = f"{PREVIEW_DIR}/{v.id}.png"
            if rel not in have:
                png = encode_preview(session.load_range_mm(v), session.load_rgb(v),
                                     _preview_title(v.id, v.status, v.reason), v.landmarks)
                self.writer.add_attachment(rel, png, kind="preview")
                log.info("preview of %s restored on resume", v.id)

    def _capture_view(self, view: ViewPlan, index: int, total: int) -> None:
        ui = self.ui
        auto_retakes = 0
        attempt = 0
        while True:
            attempt += 1
            ui.say("")
            again = f" (attempt {attempt})" if attempt > 1 else ""
            ui.say(f"View {index}/{total}: {view.name}{again} — turntable to {view.angle_deg:+.0f}°")
            ui.tell_subject(subject_instruction(view))
            if not ui.wait_ready(f"Ready for {view.name}?"):
                self.result.stopped_by_operator = True
                raise CaptureStopped(f"stopped by the operator before {view.name}. {self._resume_hint()}")
            measured = self._move(view.angle_deg)
            ui.tell_subject("hold still now — scanning.")
            scan = self._scan(f"Scanning {view.name}")
            rescan = self._scan(f"Quick re-scan of {view.name} (motion check)") if self.cfg.motion_rescan else None
            ui.tell_subject("thank you, you can relax.")
            rng = np.asarray(scan.range.mm(), dtype=np.float32)
            rgb = np.asarray(scan.rgb.pixels, dtype=np.uint8)
            assert self.calibration is not None
            focus = float(scan.range.settings.focus_mm)
            rep = evaluate_view(rng, rgb, self.calibration.range_intrinsics, focus, self.cfg.gates,
                                None if rescan is None else np.asarray(rescan.range.mm(), dtype=np.float32))
            if rep.passed:
                status, reason = "accepted", ""
                if ui.interactive and ui.ask("Accept this view?", ("a", "r"), "a") == "r":
                    status, reason = "retaken", "the operator asked for a retake"
            elif auto_retakes < self.cfg.max_retakes:
                status, reason = "rejected", rep.reason()
                auto_retakes += 1
            else:
                status, reason = "rejected", rep.reason()
                decision = ui.ask(f"{view.name} failed its checks {auto_retakes + 1} times: [r]etake, "
                                  "[k]eep it anyway, [s]kip", ("r", "k", "s"), "s")
                if decision == "k":
                    status, reason = "accepted", f"kept by the operator despite: {rep.reason()}"
                elif decision == "r":
                    auto_retakes = 0
                else:
                    self._store(view, scan, rescan, rep, measured, status, reason)
                    self.result.failed_gates[view.name] = reason
                    ui.say(f"  {view.name} still fails after {self.cfg.max_retakes} retakes: {reason}. "
                           "It is left out; fix the cause and resume the session to take it again.")
                    return
            view_id = self._store(view, scan, rescan, rep, measured, status, reason)
            if status == "accepted":
                self.result.accepted[view.name] = view_id
                return
            retake_words = "retaking it" if status == "rejected" else "retaking as asked"
            ui.say(f"  {view.name}: {reason} — {retake_words}.")

    def _store(self, view: ViewPlan, scan: ScanResult, rescan: ScanResult | None, rep: QualityReport,
               measured: float, status: str, reason: str) -> str:
        """Write one attempt (atomically, at once), then its preview, landmarks and truth.

        The motion re-scan, when one was taken, is stored with the attempt whatever its status:
        captured data is never dropped, and the reconstruction compares the two scans.
        """
        assert self.writer is not None
        rng = scan.range
        re_rng = None if rescan is None else rescan.range
        cap = ViewCapture(
            name=view.name, planned_angle_deg=view.angle_deg, measured_angle_deg=measured,
            range_counts=np.asarray(rng.counts, dtype=np.uint16), range_scale_mm=float(rng.scale_mm),
            range_offset_mm=float(rng.offset_mm), rgb=np.asarray(scan.rgb.pixels, dtype=np.uint8),
            scan_settings=rng.settings.as_dict(), quality=rep.to_dict(),
            status=status, reason=reason, frame_sequence=int(rng.sequence),
            rescan_counts=None if re_rng is None else np.asarray(re_rng.counts, dtype=np.uint16),
            rescan_scale_mm=None if re_rng is None else float(re_rng.scale_mm),
            rescan_offset_mm=None if re_rng is None else float(re_rng.offset_mm))
        view_id = self.writer.add_view(cap)
        log.info("%s written: %s %s", view_id, status, reason)
        if status != "accepted":
            self.result.rejected.append(view_id)
        rgb = np.asarray(scan.rgb.pixels)
        if status == "accepted" and self.openers.landmarks is not None:
            pts = self.openers.landmarks(rgb)
            if pts:
                self.writer.set_landmarks(view_id, pts, source="simulated")
        if self.openers.truth is not None:
            truth = self.openers.truth(rgb)
            if truth is not None:
                self.writer.add_attachment(f"truth/{view_id}.json",
                                           json.dumps(truth, indent=1).encode("utf-8"), kind="simulator-truth")
        preview_rel = f"{PREVIEW_DIR}/{view_id}.png"
        lms = self.writer.session().view(view_id).landmarks
        png = encode_preview(rng.mm(), rgb, _preview_title(view_id, status, reason), lms)
        self.writer.add_attachment(preview_rel, png, kind="preview")
        self.ui.say(summary_line(view_id, status, measured, rep, preview_rel))
        return view_id

    def _finish(self) -> None:
        assert self.writer is not None
        self.result.missing = [v.name for v in self._plan if v.name not in self.result.accepted]
        with self.ui.step("Returning the turntable to 0°"):
            self._move(0.0, settle=False)
        if self.result.complete:
            self.writer.mark_complete()
            self.ui.say(f"Session complete: {len(self.result.accepted)} views accepted, "
                        f"{len(self.result.rejected)} attempts rejected. Saved in {self.root}")
        else:
            self.ui.say(f"Session incomplete: missing {', '.join(self.result.missing)}. {self._resume_hint()}")
        log.info("finished: accepted %s, rejected %s, missing %s", self.result.accepted, self.result.rejected,
                 self.result.missing)

    def _close(self) -> None:
        for dev in (self.scanner, self.turntable):
            if dev is not None:
                try:
                    dev.close()
                except (DeviceError, OSError) as exc:
                    log.warning("closing %s: %s", type(dev).__name__, exc)
        if self.writer is not None:
            self.writer.close()
        if self._log_handler is not None:
            log.removeHandler(self._log_handler)
            self._log_handler.close()

    def _resume_hint(self) -> str:
        kept = ", ".join(self.result.accepted.values()) or "none yet"
        if (self.root / MANIFEST).is_file():
            return (f"The session is intact (accepted views: {kept}); "
                    f"continue with: station capture --resume {self.root}")
        return f"No view was captured yet; start again with: station capture --out {self.root}"

    # -- device operations with recovery
    def _move(self, angle: float, settle: bool = True) -> float:
        """Turn to ``angle`` (deg), wait to settle, and return the verified measured angle."""
        def go() -> float:
            # move_to verifies the arrival (Idle at the target, confirmed) and returns the angle read.
            pos = float(self._tt.move_to(angle))
            if abs(pos - angle) > self.cfg.turntable_tolerance_deg:
                raise TurntableStalled(f"the turntable stopped at {pos:.3f}° instead of {angle:.3f}°")
            return pos

        with self.ui.step(f"Turning the table to {angle:+.0f}°"):
            pos = self._recover("turntable", f"move to {angle:+.1f}°", go)
            if settle and self.cfg.settle_s > 0:
                self._sleep(self.cfg.settle_s)
        log.info("table at %.3f° (planned %.3f°)", pos, angle)
        return pos

    def _scan(self, what: str) -> ScanResult:
        with self.ui.step(what):
            return self._recover("scanner", "scan", lambda: self._sc.scan())

    def _recover(self, device: str, what: str, fn: Callable[[], Any], reopen: bool = True) -> Any:
        """Run a device call; recover from transient faults, reconnect after a lost link.

        Timeouts, protocol errors (corrupt or short frames), device-reported errors (busy) and
        a table that stopped short are retried; every call here is safe to repeat (moves are
        absolute, a scan is re-triggered). A lost connection is re-opened with back-off, as
        often as it is lost, up to ``RECONNECT_CYCLES`` times per call. An alarm is never
        cleared automatically: the operator must look at the table first.
        """
        attempts = 0
        cycles = 0
        while True:
            try:
                return fn()
            except TurntableAlarm as exc:
                raise StationError(f"turntable alarm during {what}: {exc}. Check that nothing blocks the "
                                   f"table and that it stands at its reference mark, then resume. "
                                   f"{self._resume_hint()}") from exc
            except ConnectionLost as exc:
                if not reopen or cycles >= RECONNECT_CYCLES:
                    raise StationError(f"the {device} connection was lost during {what} ({exc}). "
                                       f"Check the cable and power. {self._resume_hint()}") from exc
                cycles += 1
                self._reconnect_with_backoff(device, what, exc)
            except (DeviceTimeout, ProtocolError, DeviceReportedError, TurntableStalled) as exc:
                if attempts >= TRANSIENT_RETRIES:
                    raise StationError(f"the {device} failed during {what} {attempts + 1} times: {exc}. "
                                       f"{self._resume_hint()}") from exc
                attempts += 1
                log.warning("%s %s failed (%s); retry %d", device, what, exc, attempts)
                self.ui.say(f"  {device}: {exc}; trying again ({attempts}/{TRANSIENT_RETRIES})")

    def _reconnect_with_backoff(self, device: str, what: str, cause: DeviceError) -> None:
        """Re-open a lost device, waiting longer after each failed try; StationError when it stays away."""
        log.warning("%s lost during %s: %s", device, what, cause)
        self.ui.say(f"  the {device} connection was lost ({cause}); reconnecting …")
        last: DeviceError = cause
        for i, delay in enumerate(RECONNECT_DELAYS_S, start=1):
            self._sleep(delay)
            try:
                self._reconnect(device)
            except DeviceError as exc:
                log.warning("reconnect %d of the %s failed: %s", i, device, exc)
                last = exc
                continue
            log.info("%s reconnected after %d tries", device, i)
            self.ui.say(f"  the {device} is back.")
            return
        waited = sum(RECONNECT_DELAYS_S)
        raise StationError(f"the {device} connection was lost during {what} and did not come back within "
                           f"{waited:.0f} s ({last}). Check the cable and power. {self._resume_hint()}") from cause

    def _reconnect(self, device: str) -> None:
        if device == "scanner":
            try:
                if self.scanner is not None:
                    self.scanner.close()
            except (DeviceError, OSError):
                pass
            self.scanner = self.openers.scanner()
            self.scanner.configure(**self.cfg.scan_settings)
        else:
            self._tt.reconnect()


def check_session_dir(root: Path, resume: bool) -> None:
    """Refuse a new session over an old one, and a resume where no session was ever written."""
    if resume and not (root / MANIFEST).is_file():
        raise StationError(f"{root} holds no session to resume (it was stopped before the first "
                           f"write); start it again with: station capture --out {root}")
    if not resume and (root / MANIFEST).exists():
        raise StationError(f"{root} already holds a session; continue it with "
                           f"station capture --resume {root}, or choose another --out folder")


def _idn_identity(idn: str) -> tuple[str, ...]:
    """Manufacturer, model and serial of an IEEE 488.2 *IDN? reply (firmware may change)."""
    parts = [p.strip() for p in idn.split(",")]
    return tuple(parts[:3])
