"""Driver for the GRBL 1.1 turntable: axis X, degrees, over a serial port.

Angles are in the GRBL **work** frame, degrees (work position = MPos − WCO; ``zero()`` sets it), positive
counter-clockwise seen from above (docs/frames.md). Feed rates are degrees per minute.

Protocol rules this driver follows (GRBL 1.1 interface documentation and observed 1.1h bytes):

- one command line in flight at a time, so GRBL's 128-byte receive buffer can never overflow;
- ``ok`` for a ``G1`` only means *planned*: a move is done when the state has left the start (``Run`` seen
  or the position changed) **and** then reads ``Idle`` with the position within tolerance, confirmed by
  one more report;
- status is polled with ``?`` no faster than 5 Hz;
- a lost ``ok`` is recovered by an empty line, which GRBL answers with ``ok`` "for syncing purposes";
  garbage lines are skipped and counted; status queries (idempotent) are retried with backoff;
- ``Pn:`` alone never counts as a limit hit when hard limits are off (``$21=0``): floating inputs list
  ``XYZ`` permanently.

When ``$X`` (unlock) is sent automatically — see :func:`unlock_decision`:

- ``ALARM:2`` (soft limit): always; GRBL retains the position.
- homing enabled (``$22=1``), any other alarm: never; the position is unknown until ``home()``.
- homing disabled: unlock (a turntable without switches cannot home), **except** ``ALARM:1`` while hard
  limits are on and the X limit input still reads triggered; the position is marked unknown and moves are
  refused until ``zero()`` (set the table to its reference mark first).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from types import TracebackType

from drivers import grbl
from drivers.errors import (
    DeviceError,
    DeviceReportedError,
    DeviceTimeout,
    ProtocolError,
    TurntableAlarm,
)
from drivers.serial_link import DEFAULT_BAUDRATE, SerialLink

MIN_POLL_INTERVAL_S = 0.2  # GRBL's advice: status reports at no more than 5 Hz
OK_TIMEOUT_S = 1.0  # GRBL answers a line within milliseconds; longer means the ok was lost
BANNER_RESEND_S = 2.5  # resend the reset if no banner: bytes sent while the board boots are lost
BANNER_QUIET_S = 0.1  # line quiet this long after the banner: no second reset pending
START_GRACE_S = 1.0  # a planned move that has not started by then has stalled
_REQUIRED_SETTINGS = (10, 20, 21, 22, 100, 110, 120, 130)


class TurntableStalled(DeviceError):
    """The table stopped (Idle) away from its target, or never started moving."""


class TurntableRequestError(DeviceError, ValueError):
    """A caller asked for something impossible (not a number, a feed of zero, ...)."""


@dataclass(frozen=True)
class TurntableSettings:
    """The ``$`` settings that matter for a turntable (GRBL's mm are degrees here)."""

    steps_per_deg: float  # $100
    max_rate_deg_per_min: float  # $110
    accel_deg_per_s2: float  # $120
    max_travel_deg: float  # $130
    soft_limits: bool  # $20
    hard_limits: bool  # $21
    homing: bool  # $22
    status_mask: int  # $10
    raw: dict[int, float]


@dataclass(frozen=True)
class TurntableStatus:
    """One status report, interpreted. Angles in degrees; ``position_deg`` is the work position."""

    state: str  # Idle, Run, Hold, Alarm, Home, Door, Jog, Check, Sleep
    substate: int | None  # Hold:0 held, Hold:1 stopping; Door:n
    position_deg: float | None  # work X (None if the work offset is not known yet)
    machine_deg: float | None  # machine X
    feed_deg_per_min: float | None
    pins: frozenset[str]
    limit_triggered: bool  # X limit reads triggered AND hard limits are enabled ($21=1)
    report: grbl.StatusReport


@dataclass(frozen=True)
class UnlockDecision:
    unlock: bool  # send $X
    position_known: bool
    reason: str


def unlock_decision(alarm_code: int | None, *, homing_enabled: bool, hard_limits_enabled: bool,
                    limit_triggered: bool) -> UnlockDecision:
    """When may the driver send ``$X`` after an alarm, and is the position still trustworthy?"""
    what = grbl.alarm_message(alarm_code) if alarm_code is not None else "alarm lock at start-up"
    if alarm_code == 2:
        return UnlockDecision(True, True, f"{what}; unlocked")
    if homing_enabled:
        return UnlockDecision(False, False, f"{what}; call home() to find the reference switch")
    if alarm_code == 1 and hard_limits_enabled and limit_triggered:
        return UnlockDecision(False, False, f"{what}; the X limit input is still triggered: free the switch "
                                            f"(or check its wiring), then call clear_alarm()")
    return UnlockDecision(True, False, f"{what}; unlocked, but the angle is lost: turn the table to its "
                                       f"reference mark and call zero()")


def move_duration_s(distance_deg: float, feed_deg_per_min: float, accel_deg_per_s2: float) -> float:
    """Ideal rest-to-rest trapezoidal move time, seconds (what GRBL's planner does for one block)."""
    d, v, a = abs(distance_deg), feed_deg_per_min / 60.0, accel_deg_per_s2
    if d == 0:
        return 0.0
    if d <= v * v / a:
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


class Turntable:
    """A GRBL turntable. Create with :meth:`open`; every method takes ``timeout_s`` (seconds).

    Thread use: ``hold()``, ``resume()`` and ``abort()`` may be called from another thread while
    ``move_to()`` waits; the serial exchanges are serialised by a lock.
    """

    def __init__(self, link: SerialLink, *, timeout_s: float = 5.0, tolerance_deg: float = 0.01,
                 feed_deg_per_min: float | None = None, poll_interval_s: float = MIN_POLL_INTERVAL_S) -> None:
        self._link = link
        self.timeout_s = timeout_s
        self.tolerance_deg = tolerance_deg
        self.feed_deg_per_min = feed_deg_per_min
        self.poll_interval_s = max(poll_interval_s, MIN_POLL_INTERVAL_S)
        self._lock = threading.RLock()
        self._last_poll = 0.0
        self._wco_x: float | None = None
        self._settings: TurntableSettings | None = None
        self._last_alarm: int | None = None
        self._critical = False
        self._last_machine_x: float | None = None
        self.version = ""
        self.rx_buffer_bytes = grbl.RX_BUFFER_SIZE
        self.position_known = True
        self.unlock_reason = ""
        self.garbage_lines = 0
        self.lost_oks = 0
        self.status_polls = 0
        self._aborts = 0

    # --- life cycle ---------------------------------------------------------------------------------

    @classmethod
    def open(cls, port_or_url: str, *, baudrate: int = DEFAULT_BAUDRATE, timeout_s: float = 5.0,
             tolerance_deg: float = 0.01, feed_deg_per_min: float | None = None,
             poll_interval_s: float = MIN_POLL_INTERVAL_S) -> Turntable:
        """Open the port, soft-reset, wait for the banner, read settings and apply the unlock policy."""
        link = SerialLink(port_or_url, baudrate=baudrate)
        link.open()
        table = cls(link, timeout_s=timeout_s, tolerance_deg=tolerance_deg,
                    feed_deg_per_min=feed_deg_per_min, poll_interval_s=poll_interval_s)
        try:
            table._connect(timeout_s)
        except BaseException:
            link.close()
            raise
        return table

    def close(self) -> None:
        self._link.close()

    def __enter__(self) -> Turntable:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def reconnect(self, timeout_s: float | None = None) -> None:
        """Reopen the port after ConnectionLost and re-sync; a board that power-cycled loses its angle."""
        timeout = self._timeout(timeout_s)
        before = self._last_machine_x
        with self._lock:
            self._link.reopen(timeout)
            self._connect(timeout)
            st = self._poll(timeout)
            if before is not None and st.machine_deg is not None and abs(st.machine_deg - before) > self.tol:
                self.position_known = False
                self.unlock_reason = (f"the controller restarted (machine angle {before:.3f}° -> "
                                      f"{st.machine_deg:.3f}°): turn the table to its reference and call zero()")

    # --- properties -----------------------------------------------------------------------------------

    @property
    def settings(self) -> TurntableSettings:
        if self._settings is None:
            raise DeviceError("turntable settings not read yet: open the turntable first")
        return self._settings

    @property
    def port(self) -> str:
        return self._link.url

    @property
    def tol(self) -> float:
        """Effective tolerance, degrees: never below half a step plus GRBL's 0.001° report rounding."""
        steps = self._settings.steps_per_deg if self._settings else 1000.0
        return max(self.tolerance_deg, 0.5 / steps + 0.0005)

    # --- low-level exchange ----------------------------------------------------------------------------

    def _timeout(self, timeout_s: float | None) -> float:
        t = self.timeout_s if timeout_s is None else timeout_s
        if not t > 0:
            raise TurntableRequestError(f"timeout_s must be positive seconds; got {t!r}")
        return t

    def _read(self, deadline: float) -> grbl.Message | None:
        """Next parsed message before ``deadline`` (monotonic s), skipping garbage; None on timeout."""
        while True:
            raw = None
            try:
                raw = self._link.read_line(deadline - time.monotonic())
                if raw is None:
                    return None
                msg = grbl.parse_line(grbl.decode_line(raw))
            except ProtocolError:
                self.garbage_lines += 1
                continue
            self._note(msg)
            return msg

    def _note(self, msg: grbl.Message) -> None:
        """Track push messages whatever exchange they arrive in."""
        if isinstance(msg, grbl.AlarmMessage):
            self._last_alarm = msg.code
            self.unlock_reason = ""  # a new alarm: earlier advice no longer applies
            if msg.code in grbl.POSITION_LOST_ALARMS:
                self.position_known = False
        elif isinstance(msg, grbl.Feedback) and msg.key == "MSG" and msg.text == "Reset to continue":
            self._critical = True
        elif isinstance(msg, grbl.StatusReport) and msg.wco is not None:
            self._wco_x = msg.wco[0]

    def _drain(self) -> None:
        while self._read(time.monotonic()) is not None:
            pass

    def _command(self, line: str, timeout_s: float | None = None, *, ok_timeout_s: float = OK_TIMEOUT_S,
                 ) -> list[grbl.Message]:
        """Send one line and return the messages before its ``ok``; raise on error:N or ALARM:N."""
        data = grbl.encode_line(line)
        timeout = self._timeout(timeout_s)
        with self._lock:
            self._drain()
            self._link.write(data)
            replies: list[grbl.Message] = []
            end = time.monotonic() + timeout
            deadline = min(end, time.monotonic() + ok_timeout_s)
            resynced = False
            while True:
                msg = self._read(deadline)
                if msg is None:
                    if resynced or time.monotonic() >= end:
                        raise DeviceTimeout(f"turntable did not answer {line!r} within {timeout:.1f} s: check "
                                            f"the cable and that the board runs GRBL 1.1 at {self._link.baudrate} baud")
                    # ok lost (noise on the line): an empty line is answered with ok once the
                    # line before it has been executed, so this ok proves ours was handled.
                    self._link.write(b"\n")
                    resynced = True
                    self.lost_oks += 1
                    deadline = min(end, time.monotonic() + ok_timeout_s)
                    continue
                if isinstance(msg, grbl.Ok):
                    return replies
                if isinstance(msg, grbl.ErrorReply):
                    if resynced:
                        self._read(time.monotonic() + OK_TIMEOUT_S)  # the sync line's own ok
                    raise DeviceReportedError(f"turntable rejected {line!r}: {grbl.error_message(msg.code)}")
                if isinstance(msg, grbl.AlarmMessage):
                    raise TurntableAlarm(self._alarm_text(msg.code))
                if isinstance(msg, grbl.Banner):
                    self.position_known = False
                    raise DeviceReportedError(
                        "the turntable controller restarted unexpectedly (power dip or USB reset); its angle "
                        "is lost: call reconnect(), then zero() or home()")
                if isinstance(msg, grbl.Setting | grbl.Feedback | grbl.StartupEcho):
                    replies.append(msg)

    def _alarm_text(self, code: int | None) -> str:
        text = grbl.alarm_message(code) if code is not None else "the controller is in its alarm lock"
        advice = self.unlock_reason or "call clear_alarm() (or abort()) to recover"
        return f"turntable alarm: {text}; {advice}."

    def _poll(self, timeout_s: float | None = None) -> TurntableStatus:
        """One ``?`` exchange, never faster than ``poll_interval_s``; retried with backoff."""
        timeout = self._timeout(timeout_s)
        end = time.monotonic() + timeout
        backoff = self.poll_interval_s
        while True:
            wait = self._last_poll + self.poll_interval_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self._lock:
                self._drain()
                self._last_poll = time.monotonic()
                self.status_polls += 1
                self._link.write(grbl.STATUS_QUERY)
                deadline = min(end, time.monotonic() + 0.5)
                while True:
                    msg = self._read(deadline)
                    if msg is None:
                        break
                    if isinstance(msg, grbl.StatusReport):
                        return self._interpret(msg)
            if time.monotonic() + backoff >= end:
                raise DeviceTimeout(f"turntable sent no status report within {timeout:.1f} s: check the cable "
                                    f"and that the board runs GRBL 1.1")
            time.sleep(backoff)
            backoff *= 2

    def _interpret(self, rep: grbl.StatusReport) -> TurntableStatus:
        pos = rep.work_x(self._wco_x)
        mach = rep.machine_x(self._wco_x)
        if mach is not None:
            self._last_machine_x = mach
        hard = self._settings.hard_limits if self._settings else False
        return TurntableStatus(rep.state, rep.substate, pos, mach, rep.feed, rep.pins,
                               hard and "X" in rep.pins, rep)

    # --- connection -----------------------------------------------------------------------------------

    def _reset_and_wait_banner(self, timeout: float) -> int | None:
        """Soft reset; discard everything up to the banner. Returns an ALARM:N seen on the way."""
        end = time.monotonic() + timeout
        alarm: int | None = None
        with self._lock:
            self._link.discard_input()
            while True:
                self._link.write(grbl.SOFT_RESET)
                resend = min(end, time.monotonic() + BANNER_RESEND_S)
                while True:
                    msg = self._read(resend)
                    if msg is None:
                        break
                    if isinstance(msg, grbl.AlarmMessage):
                        alarm = msg.code
                    if isinstance(msg, grbl.Banner):
                        self.version = msg.version
                        self._critical = False
                        self._last_poll = 0.0
                        return self._drain_after_banner(alarm)
                if time.monotonic() >= end:
                    raise DeviceTimeout(
                        f"no GRBL banner from {self._link.url} within {timeout:.1f} s after a reset: check that "
                        f"the board runs GRBL 1.1 and the port/baud rate ({self._link.baudrate})")

    def _drain_after_banner(self, alarm: int | None) -> int | None:
        """Read on until the line is quiet: a resent reset (or an Arduino's auto-reset on open) can
        bring a second banner, which must not be mistaken later for an unexpected restart."""
        while (msg := self._read(time.monotonic() + BANNER_QUIET_S)) is not None:
            if isinstance(msg, grbl.AlarmMessage):
                alarm = msg.code
            elif isinstance(msg, grbl.Banner):
                self.version = msg.version
        return alarm

    def _connect(self, timeout: float) -> None:
        alarm = self._reset_and_wait_banner(timeout)
        info = self._command("$I", timeout)
        for msg in info:
            if isinstance(msg, grbl.Feedback) and msg.key == "VER":
                self.version = grbl.parse_version(msg)
            elif isinstance(msg, grbl.Feedback) and msg.key == "OPT":
                self.rx_buffer_bytes = grbl.parse_options(msg)[2]
        self.read_settings(timeout)
        self._after_reset(alarm, timeout)

    def _refresh_offset(self, timeout: float) -> None:
        offsets: dict[str, tuple[float, ...]] = {}
        for msg in self._command("$#", timeout):
            if isinstance(msg, grbl.Feedback) and msg.key in ("G54", "G92"):
                offsets[msg.key] = grbl.parse_offset(msg)
        if "G54" not in offsets or "G92" not in offsets:
            raise ProtocolError("turntable's $# reply lacks [G54:...] or [G92:...]; is this GRBL 1.1?")
        self._wco_x = offsets["G54"][0] + offsets["G92"][0]

    def _after_reset(self, alarm: int | None, timeout: float) -> None:
        """Read the work offset and state after a reset; unlock when the policy says it is safe."""
        self._refresh_offset(timeout)
        st = self._poll(timeout)
        if st.state != "Alarm":
            return
        s = self.settings
        decision = unlock_decision(alarm, homing_enabled=s.homing, hard_limits_enabled=s.hard_limits,
                                   limit_triggered=st.limit_triggered)
        self.position_known = decision.position_known
        self.unlock_reason = decision.reason
        if decision.unlock:
            self._command("$X", timeout)

    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one raw line (G-code or ``$`` command) and return the lines GRBL sent before its ``ok``.

        For technicians and diagnostics; error:N raises DeviceReportedError with GRBL's message.
        """
        replies = self._command(line, timeout_s)
        out: list[str] = []
        for m in replies:
            if isinstance(m, grbl.Setting):
                out.append(f"${m.number}={m.value:g}")
            elif isinstance(m, grbl.Feedback):
                out.append(f"[{m.key}:{m.text}]")
            elif isinstance(m, grbl.StartupEcho):
                out.append(f">{m.text}:ok")
        return out

    # --- settings --------------------------------------------------------------------------------------

    def read_settings(self, timeout_s: float | None = None) -> TurntableSettings:
        """Read all ``$$`` settings (retried once if noise cut the listing)."""
        timeout = self._timeout(timeout_s)
        for attempt in range(2):
            raw = {m.number: m.value for m in self._command("$$", timeout) if isinstance(m, grbl.Setting)}
            missing = [n for n in _REQUIRED_SETTINGS if n not in raw]
            if not missing:
                break
            if attempt:
                raise ProtocolError(f"turntable's $$ listing lacks settings {missing}: is this GRBL 1.1?")
        self._settings = TurntableSettings(
            steps_per_deg=raw[100], max_rate_deg_per_min=raw[110], accel_deg_per_s2=raw[120],
            max_travel_deg=raw[130], soft_limits=bool(raw[20]), hard_limits=bool(raw[21]),
            homing=bool(raw[22]), status_mask=int(raw[10]), raw=raw)
        return self._settings

    def write_setting(self, number: int, value: float, timeout_s: float | None = None) -> TurntableSettings:
        """Write ``$number=value`` and verify it by reading the settings back."""
        timeout = self._timeout(timeout_s)
        self._command(grbl.setting_line(number, value), timeout)
        settings = self.read_settings(timeout)
        got = settings.raw.get(number)
        if got is None or abs(got - value) > 0.0005 + 1e-9 * abs(value):
            raise DeviceReportedError(f"turntable stored ${number}={got} instead of {value}")
        return settings

    def configure(self, *, steps_per_deg: float | None = None, max_rate_deg_per_min: float | None = None,
                  accel_deg_per_s2: float | None = None, timeout_s: float | None = None) -> TurntableSettings:
        """Write $100 / $110 / $120 (only those given) and return the verified settings."""
        for number, value in ((100, steps_per_deg), (110, max_rate_deg_per_min), (120, accel_deg_per_s2)):
            if value is not None:
                self.write_setting(number, value, timeout_s)
        return self.settings

    # --- status -----------------------------------------------------------------------------------------

    def status(self, timeout_s: float | None = None) -> TurntableStatus:
        """Poll one status report (at most 5 Hz)."""
        st = self._poll(timeout_s)
        if st.position_deg is None and st.state not in ("Run", "Hold", "Home"):
            self._refresh_offset(self._timeout(timeout_s))
            st = self._interpret(st.report)
        return st

    def position(self, timeout_s: float | None = None) -> float:
        """Current work angle, degrees."""
        st = self.status(timeout_s)
        if st.position_deg is None:
            raise ProtocolError("turntable status report carries no usable position")
        return st.position_deg

    # --- motion -----------------------------------------------------------------------------------------

    def _require_ready(self, st: TurntableStatus) -> None:
        if st.state == "Alarm":
            raise TurntableAlarm(self._alarm_text(self._last_alarm))
        if not self.position_known:
            raise TurntableAlarm(f"turntable angle is unknown ({self.unlock_reason or 'after an alarm'}); "
                                 f"zero() or home() first")
        if st.state not in ("Idle",):
            sub = "" if st.substate is None else f":{st.substate}"
            raise DeviceReportedError(f"turntable is {st.state}{sub}, not Idle: resume() or wait before moving")

    def move_to(self, angle_deg: float, feed_deg_per_min: float | None = None,
                timeout_s: float | None = None) -> float:
        """Absolute move of the table to ``angle_deg`` (work frame, degrees); returns the verified angle.

        Raises TurntableStalled if the table stops short, TurntableAlarm on an alarm, DeviceTimeout if
        it has not arrived within ``timeout_s`` (default: twice the ideal move time plus 3 s).
        """
        if not isinstance(angle_deg, int | float) or not math.isfinite(angle_deg):
            raise TurntableRequestError(f"target angle must be a finite number of degrees; got {angle_deg!r}")
        s = self.settings
        feed = feed_deg_per_min or self.feed_deg_per_min or s.max_rate_deg_per_min
        if not math.isfinite(feed) or feed <= 0:
            raise TurntableRequestError(f"feed rate must be positive degrees/minute; got {feed!r}")
        feed = min(feed, s.max_rate_deg_per_min)  # GRBL clamps to $110 anyway
        start = self.status()
        self._require_ready(start)
        aborts = self._aborts
        assert start.position_deg is not None
        ideal = move_duration_s(angle_deg - start.position_deg, feed, s.accel_deg_per_s2)
        timeout = self._timeout(timeout_s) if timeout_s is not None else 2.0 * ideal + 3.0
        end = time.monotonic() + timeout
        self._command(grbl.gcode_absolute(), timeout)
        self._command(grbl.gcode_move(angle_deg, feed), timeout)
        planned = time.monotonic()
        tol = self.tol
        trivial = abs(angle_deg - start.position_deg) <= tol
        left_start = False
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeout(f"turntable did not reach {angle_deg:.3f}° within {timeout:.1f} s")
            st = self._poll(remaining)
            if self._aborts != aborts:
                raise TurntableAlarm(f"the move to {angle_deg:.3f}° was aborted; position known: "
                                     f"{self.position_known}")
            if st.state == "Alarm":
                raise TurntableAlarm(self._alarm_text(self._last_alarm))
            pos = st.position_deg
            if pos is None:
                continue
            if st.state in ("Run", "Home", "Jog") or abs(pos - start.position_deg) > tol:
                left_start = True
            if st.state != "Idle":
                continue
            if left_start or trivial:
                if abs(pos - angle_deg) > tol:
                    raise TurntableStalled(
                        f"turntable stopped at {pos:.3f}° instead of {angle_deg:.3f}° (off by "
                        f"{pos - angle_deg:+.3f}°): check belt/coupling, motor current and load; the move "
                        f"is not done")
                return self._verify(angle_deg, remaining)
            if time.monotonic() - planned > START_GRACE_S + ideal:
                raise TurntableStalled(f"turntable never left {pos:.3f}° for its move to {angle_deg:.3f}°: "
                                       f"check the stepper driver's power and enable wiring")

    def _verify(self, angle_deg: float, timeout: float) -> float:
        st = self._poll(max(timeout, 0.5))
        if st.state != "Idle" or st.position_deg is None or abs(st.position_deg - angle_deg) > self.tol:
            raise TurntableStalled(f"turntable did not stay at {angle_deg:.3f}°: now {st.state} at "
                                   f"{st.position_deg}°")
        return st.position_deg

    def zero(self, timeout_s: float | None = None) -> None:
        """Make the current angle 0° in the work frame (``G10 L20 P1 X0``, stored in EEPROM)."""
        timeout = self._timeout(timeout_s)
        st = self.status(timeout)
        if st.state == "Alarm":
            raise TurntableAlarm(self._alarm_text(self._last_alarm))
        if st.state != "Idle":
            raise DeviceReportedError(f"turntable is {st.state}; zero() needs it Idle")
        self._command(grbl.gcode_set_work_x(0.0), timeout)
        self._refresh_offset(timeout)
        pos = self.position(timeout)
        if abs(pos) > self.tol:
            raise DeviceReportedError(f"turntable reads {pos:.3f}° right after zero(); expected 0")
        self.position_known = True
        self.unlock_reason = ""

    def home(self, timeout_s: float | None = None) -> float:
        """Run the homing cycle ``$H`` (needs a switch and ``$22=1``); returns the work angle after it."""
        timeout = self._timeout(timeout_s) if timeout_s is not None else 60.0
        s = self.read_settings(min(timeout, self.timeout_s))
        if not s.homing:
            raise DeviceReportedError(
                "homing is not configured on this turntable ($22=0, no reference switch): turn the table "
                "to its reference mark and call zero() instead, or fit a switch and set $22=1 (docs/hardware.md)")
        self._command("$H", timeout, ok_timeout_s=timeout)
        self.position_known = True
        self.unlock_reason = ""
        self._refresh_offset(min(timeout, self.timeout_s))
        return self.position(timeout)

    def hold(self, timeout_s: float | None = None) -> TurntableStatus:
        """Feed hold ``!``; returns once the table has stopped (``Hold:0``)."""
        timeout = self._timeout(timeout_s)
        end = time.monotonic() + timeout
        self._link.write(grbl.FEED_HOLD)
        while True:
            st = self._poll(max(0.1, end - time.monotonic()))
            if st.state == "Alarm":
                raise TurntableAlarm(self._alarm_text(self._last_alarm))
            if st.state == "Hold" and st.substate == 0:
                return st
            if time.monotonic() >= end:
                raise DeviceTimeout(f"turntable did not come to a hold within {timeout:.1f} s (state {st.state})")

    def resume(self, timeout_s: float | None = None) -> TurntableStatus:
        """Cycle start ``~`` after a hold (waits for ``Hold:0`` first, as GRBL ignores ``~`` before it)."""
        timeout = self._timeout(timeout_s)
        end = time.monotonic() + timeout
        while True:
            st = self._poll(max(0.1, end - time.monotonic()))
            if st.state != "Hold":
                return st
            if st.substate == 0:
                break
            if time.monotonic() >= end:
                raise DeviceTimeout(f"turntable still stopping (Hold:1) after {timeout:.1f} s")
        self._link.write(grbl.CYCLE_START)
        st = self._poll(max(0.1, end - time.monotonic()))
        if st.state == "Hold":
            raise DeviceReportedError("turntable ignored the resume (~); it is still held")
        return st

    def abort(self, timeout_s: float | None = None) -> bool:
        """Stop now with a soft reset (0x18). A reset while moving loses the angle (ALARM:3); then the
        unlock policy applies. Returns whether the angle is still known."""
        timeout = self._timeout(timeout_s)
        with self._lock:
            alarm = self._reset_and_wait_banner(timeout)
            if alarm is not None:
                self._last_alarm = alarm
                if alarm in grbl.POSITION_LOST_ALARMS:
                    self.position_known = False
            self._aborts += 1
            self._after_reset(alarm if alarm is not None else self._last_alarm, timeout)
        return self.position_known

    def clear_alarm(self, timeout_s: float | None = None) -> bool:
        """Recover from an alarm: reset if GRBL waits for one, then unlock when safe.
        Returns whether the angle is still known (if not: zero() or home())."""
        timeout = self._timeout(timeout_s)
        with self._lock:
            self._drain()
            if self._critical:
                self._reset_and_wait_banner(timeout)
            self._after_reset(self._last_alarm, timeout)
        return self.position_known


__all__ = [
    "Turntable",
    "TurntableRequestError",
    "TurntableSettings",
    "TurntableStalled",
    "TurntableStatus",
    "UnlockDecision",
    "move_duration_s",
    "unlock_decision",
]
