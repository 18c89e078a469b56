"""Driver of the VIVID-class range scanner (SCPI over USBTMC or TCP; docs/scanner-protocol.md).

    with Scanner.open("usb://1209:FACE") as sc:
        print(sc.identify())
        sc.configure(focus_mm=1000.0, fov_deg=24.0)
        result = sc.scan()            # RangeFrame 200x200 + RgbFrame 400x400, CRC-checked
        depth = result.range.mm()     # float32 mm along scanner +Z, NaN = no return

The driver holds a Link and never sees bytes below the message level. Each exchange has a
timeout; idempotent queries are retried with backoff after a timeout or a protocol error
(the link has already reset itself); a trigger is never repeated blindly: the scan sequence
number tells whether it took effect.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, NoReturn, TypeVar

import numpy as np
from numpy.typing import NDArray

from drivers import scanner_protocol as sp
from drivers import scpi
from drivers.errors import DeviceError, DeviceReportedError, DeviceTimeout, ProtocolError
from drivers.link import Link

T = TypeVar("T")

DEFAULT_TIMEOUT_S = 5.0
DEFAULT_SCAN_TIMEOUT_S = 10.0
DEFAULT_ATTEMPTS = 3
_BACKOFF_S = 0.02
_POLL_MIN_S = 0.0005
_POLL_MAX_S = 0.02
_BLOCK_REPLY_MAX = scpi.MAX_BLOCK_SIZE + 16


class InvalidArgument(DeviceError, ValueError):
    """A bad argument to the driver (setting out of range, malformed URI)."""


@dataclass(frozen=True)
class ScannerIdentity:
    """The ``*IDN?`` fields."""

    manufacturer: str
    model: str
    serial: str
    firmware: str


@dataclass(frozen=True)
class ScanSettings:
    """Scan settings (units in the names; ranges in drivers.scanner_protocol.SETTING_LIMITS)."""

    laser_power_pct: float
    focus_mm: float
    fov_deg: float
    exposure_ms: float
    gain_db: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in sp.SETTING_NAMES}

    @classmethod
    def from_mapping(cls, values: Mapping[str, float]) -> ScanSettings:
        return cls(**{k: float(values[k]) for k in sp.SETTING_NAMES})


@dataclass(frozen=True, eq=False)
class RangeFrame:
    """A range image: ``counts`` (H, W) uint16, ``mm = offset_mm + scale_mm * count``,
    count == missing_value means no return. Depth is along scanner +Z (docs/frames.md).
    Times are device-clock microseconds."""

    counts: NDArray[np.uint16]
    scale_mm: float
    offset_mm: float
    missing_value: int
    sequence: int
    trigger_us: int
    complete_us: int
    settings: ScanSettings

    def mm(self) -> NDArray[np.float32]:
        """Depth in mm as float32, NaN where missing."""
        out = (self.offset_mm + self.scale_mm * self.counts.astype(np.float64)).astype(np.float32)
        out[self.counts == self.missing_value] = np.nan
        return out

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.counts != self.missing_value


@dataclass(frozen=True, eq=False)
class RgbFrame:
    """The registered colour image: ``pixels`` (H, W, 3) uint8 in RGB order (2x the range size)."""

    pixels: NDArray[np.uint8]
    sequence: int
    trigger_us: int
    complete_us: int
    settings: ScanSettings


@dataclass(frozen=True, eq=False)
class ScanResult:
    range: RangeFrame
    rgb: RgbFrame


@dataclass(frozen=True)
class ScanState:
    """``STAT:SCAN?``: state is IDLE, BUSY or READY; sequence of the last triggered scan."""

    state: str
    sequence: int


_USB_URI = re.compile(r"^usb://([0-9A-Fa-f]{4}):([0-9A-Fa-f]{4})(?:/([\x21-\x7e]{1,126}))?$")
_TCP_URI = re.compile(r"^tcp://(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9.-]+)(?::(\d{1,5}))?$")


def _check_setting(name: str, value: float) -> float:
    if name not in sp.SETTING_LIMITS:
        raise InvalidArgument(f"unknown scan setting {name!r}; known: {', '.join(sp.SETTING_NAMES)}")
    lo, hi = sp.SETTING_LIMITS[name]
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InvalidArgument(f"{name} = {value} is outside {lo:g}..{hi:g}")
    return v


class Scanner:
    """A connected scanner. Build with Scanner.open(uri) or Scanner(link)."""

    def __init__(self, link: Link, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                 attempts: int = DEFAULT_ATTEMPTS) -> None:
        self._link = link
        self.timeout_s = timeout_s
        self.attempts = max(1, attempts)

    @classmethod
    def open(cls, uri: str, *, backend: Any = None, timeout_s: float = DEFAULT_TIMEOUT_S,
             attempts: int = DEFAULT_ATTEMPTS) -> Scanner:
        """Open ``usb://VID:PID[/SERIAL]`` (hex ids) or ``tcp://HOST[:PORT]`` (default 5025).

        ``backend`` is a pyusb backend for usb:// (default: libusb-package's libusb-1.0).
        Clears the device's status and error queue (``*CLS``) so errors seen later are ours.
        """
        link: Link
        if m := _USB_URI.match(uri):
            from drivers.usbtmc_link import UsbtmcLink

            link = UsbtmcLink.open(int(m.group(1), 16), int(m.group(2), 16), m.group(3),
                                   backend=backend, timeout_s=timeout_s)
        elif m := _TCP_URI.match(uri):
            from drivers.tcp_link import DEFAULT_PORT, TcpLink

            host = m.group(1).strip("[]")
            port = int(m.group(2)) if m.group(2) else DEFAULT_PORT
            if not 0 < port < 65536:
                raise InvalidArgument(f"bad TCP port in {uri!r}")
            link = TcpLink.open(host, port, timeout_s=timeout_s)
        else:
            raise InvalidArgument(f"bad scanner URI {uri!r}; use usb://1209:FACE[/SERIAL] or tcp://HOST:PORT")
        scanner = cls(link, timeout_s=timeout_s, attempts=attempts)
        try:
            scanner._retry(lambda: scanner._exchange(b"*CLS;*OPC?\n"))
        except BaseException:
            link.close()
            raise
        return scanner

    @property
    def description(self) -> str:
        return self._link.description

    # ---- public API -------------------------------------------------------------------

    def identify(self) -> ScannerIdentity:
        reply = self._query(b"*IDN?\n")
        return ScannerIdentity(*scpi.parse_identity(reply))

    def settings(self) -> ScanSettings:
        return ScanSettings.from_mapping({n: self._read_setting(n) for n in sp.SETTING_NAMES})

    def configure(self, **values: float) -> ScanSettings:
        """Set any of laser_power_pct, focus_mm, fov_deg, exposure_ms, gain_db and read
        each back. Raises InvalidArgument before sending anything if a value is out of range,
        DeviceReportedError if the device refuses one."""
        checked = {name: _check_setting(name, v) for name, v in values.items()}
        for name, value in checked.items():
            command = scpi.format_command(sp.SETTING_COMMANDS[name], value)
            for attempt in range(self.attempts):
                self._retry(lambda c=command: self._link.write(c, self.timeout_s))  # type: ignore[misc]
                actual = self._read_setting(name)
                if actual == value:
                    break
                errors = self.errors()
                if errors:
                    raise DeviceReportedError(f"{self.description}: setting {name} = {value:g} refused: "
                                              + "; ".join(str(e) for e in errors))
                if attempt == self.attempts - 1:
                    raise ProtocolError(f"{self.description}: {name} reads back {actual:g} after setting "
                                        f"{value:g}; the command is being lost, check the link")
        return self.settings()

    def state(self) -> ScanState:
        text = scpi.decode_text(self._query(b"STAT:SCAN?\n"))
        m = re.fullmatch(r"(IDLE|BUSY|READY),(\d{1,10})", text)
        if not m:
            raise ProtocolError(f"{self.description}: malformed STAT:SCAN? reply {text[:40]!r}")
        return ScanState(m.group(1), int(m.group(2)))

    def scan(self, timeout_s: float = DEFAULT_SCAN_TIMEOUT_S) -> ScanResult:
        """Trigger one scan, wait for it, fetch and validate both frames.

        Raises DeviceTimeout if the scanner stays busy or the scan does not complete within
        ``timeout_s``; ProtocolError if a frame stays corrupt after retries; never returns a
        frame whose header, CRC or sequence number is inconsistent.
        """
        deadline = time.monotonic() + timeout_s
        sequence = self._trigger(deadline, timeout_s)
        self._wait_ready(sequence, deadline, timeout_s)
        range_frame = self._retry(lambda: self._fetch_range(sequence))
        rgb_frame = self._retry(lambda: self._fetch_rgb(sequence))
        if (range_frame.trigger_us, range_frame.settings) != (rgb_frame.trigger_us, rgb_frame.settings):
            raise ProtocolError(f"{self.description}: range and RGB frames of scan {sequence} disagree "
                                "on trigger time or settings")
        h, w = range_frame.counts.shape
        if rgb_frame.pixels.shape[:2] != (2 * h, 2 * w):
            raise ProtocolError(f"{self.description}: RGB frame {rgb_frame.pixels.shape[:2]} is not twice the "
                                f"range frame {(h, w)}")
        return ScanResult(range_frame, rgb_frame)

    def query_text(self, command: str) -> str:
        """Send one raw SCPI query and return its text reply (for diagnostics; not retried)."""
        return scpi.decode_text(self._exchange(command.encode("ascii") + b"\n"))

    def write_text(self, command: str) -> None:
        """Send one raw SCPI command without reading a reply (for diagnostics)."""
        self._link.write(command.encode("ascii") + b"\n", self.timeout_s)

    def errors(self) -> list[scpi.ScpiError]:
        """Drain the device's error queue (``SYST:ERR?`` until 0)."""
        found: list[scpi.ScpiError] = []
        for _ in range(64):
            err = scpi.parse_error(self._exchange(b"SYST:ERR?\n"))
            if err.code == 0:
                break
            found.append(err)
        return found

    def reset(self) -> None:
        """``*RST`` (default settings, scan aborted, frames dropped) and ``*CLS``."""
        self._retry(lambda: self._exchange(b"*RST;*CLS;*OPC?\n"))

    def close(self) -> None:
        self._link.close()

    def __enter__(self) -> Scanner:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # ---- scan steps -------------------------------------------------------------------

    def _trigger(self, deadline: float, timeout_s: float) -> int:
        before = self.state().sequence
        delay = _BACKOFF_S
        while True:
            try:
                err = scpi.parse_error(self._exchange(b"INIT:SCAN;:SYST:ERR?\n"))
            except (DeviceTimeout, ProtocolError):
                err = None  # did the trigger arrive? The sequence number tells.
            now = self.state()
            if now.sequence > before:
                return now.sequence
            if err is not None and err.code not in (0, -213):
                raise DeviceReportedError(f"{self.description}: scan trigger refused: {err}")
            if time.monotonic() + delay > deadline:
                raise DeviceTimeout(f"{self.description}: scanner stayed busy for {timeout_s:.3g} s and did not "
                                    "start the scan" + (f" ({err})" if err else "") + "; try again later")
            time.sleep(delay)
            delay = min(delay * 2, 0.25)

    def _wait_ready(self, sequence: int, deadline: float, timeout_s: float) -> None:
        """Block on ``*OPC?`` (the device answers when the scan is done), then confirm with
        STAT:SCAN?; a device still reporting BUSY is polled with backoff."""
        try:
            self._link.write(b"*OPC?\n", self.timeout_s)
            done = scpi.parse_int(self._link.read(max(0.001, deadline - time.monotonic()), scpi.MAX_TEXT_REPLY))
        except DeviceTimeout:
            self._abort_scan(sequence, timeout_s)
        if done != 1:
            raise ProtocolError(f"{self.description}: *OPC? answered {done}, expected 1")
        delay = _POLL_MIN_S
        while True:
            st = self.state()
            if st.sequence != sequence:
                raise ProtocolError(f"{self.description}: another scan ({st.sequence}) was triggered while "
                                    f"waiting for scan {sequence}")
            if st.state == "READY":
                return
            if st.state == "IDLE":
                errors = self.errors()
                raise DeviceReportedError(f"{self.description}: scan {sequence} was aborted by the device"
                                          + (": " + "; ".join(str(e) for e in errors) if errors else ""))
            if time.monotonic() + delay > deadline:
                self._abort_scan(sequence, timeout_s)
            time.sleep(delay)
            delay = min(delay * 2, _POLL_MAX_S)

    def _abort_scan(self, sequence: int, timeout_s: float) -> NoReturn:
        self._link.write(b"ABOR\n", self.timeout_s)
        raise DeviceTimeout(f"{self.description}: scan {sequence} not complete after {timeout_s:.3g} s; "
                            "aborted it")

    def _fetch(self, command: bytes, kind: sp.FrameKind, sequence: int) -> tuple[sp.FrameHeader, memoryview]:
        self._link.write(command, self.timeout_s)
        reply = self._link.read(self.timeout_s, _BLOCK_REPLY_MAX)
        if reply[:1] != b"#":
            raise ProtocolError(f"{self.description}: expected a frame block, got {bytes(reply[:40])!r}")
        try:
            head, payload = sp.decode_frame(scpi.block_data(reply))
        except ProtocolError as exc:
            raise ProtocolError(f"{self.description}: {exc}") from exc
        if head.kind is not kind:
            raise ProtocolError(f"{self.description}: asked for a {kind.name} frame, got {head.kind.name}")
        if head.sequence != sequence:
            raise ProtocolError(f"{self.description}: {kind.name} frame is from scan {head.sequence}, "
                                f"expected {sequence}")
        return head, payload

    def _fetch_range(self, sequence: int) -> RangeFrame:
        head, payload = self._fetch(b"FETC:RANG?\n", sp.FrameKind.RANGE, sequence)
        counts = np.frombuffer(payload, dtype="<u2").reshape(head.height, head.width).astype(np.uint16)
        return RangeFrame(counts, head.scale_mm, head.offset_mm, head.missing_value, head.sequence,
                          head.trigger_us, head.complete_us, ScanSettings.from_mapping(head.settings_dict()))

    def _fetch_rgb(self, sequence: int) -> RgbFrame:
        head, payload = self._fetch(b"FETC:RGB?\n", sp.FrameKind.RGB, sequence)
        pixels = np.frombuffer(payload, dtype=np.uint8).reshape(head.height, head.width, 3).copy()
        return RgbFrame(pixels, head.sequence, head.trigger_us, head.complete_us,
                        ScanSettings.from_mapping(head.settings_dict()))

    # ---- message exchange ---------------------------------------------------------------

    def _read_setting(self, name: str) -> float:
        return scpi.parse_float(self._query(scpi.format_command(sp.SETTING_COMMANDS[name] + "?")))

    def _exchange(self, message: bytes) -> bytes:
        self._link.write(message, self.timeout_s)
        return bytes(self._link.read(self.timeout_s, scpi.MAX_TEXT_REPLY))

    def _query(self, message: bytes) -> bytes:
        """An idempotent query, retried with backoff."""
        return self._retry(lambda: self._exchange(message))

    def _retry(self, fn: Callable[[], T]) -> T:
        delay = _BACKOFF_S
        for attempt in range(self.attempts):
            try:
                return fn()
            except (DeviceTimeout, ProtocolError):
                if attempt == self.attempts - 1:
                    raise
                time.sleep(delay)
                delay *= 2
        raise AssertionError("unreachable")
