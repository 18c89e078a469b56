"""The emulated VIVID-class scanner: SCPI parser, settings, IEEE 488.2 status and error
queue, scan state machine and frame encoding (docs/scanner-protocol.md).

Transport-independent: simulator.usb_backend serves it over USBTMC, simulator.tcp_server over
a raw socket. Frames come from a FrameSource (simulator.world.SimWorld, or a test scene).
"""

from __future__ import annotations

import functools
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

import drivers.scanner_protocol as sp

MANUFACTURER = "FACESCAN"
MODEL = "VIVID-E1"
FIRMWARE = "1.0.0"
VIVID_SCAN_TIME_S = 0.6
ERROR_QUEUE_DEPTH = 16
INPUT_BUFFER_SIZE = 1024
_WORKER_IDLE_S = 2.0

ERROR_TEXT = {
    0: "No error",
    -100: "Command error",
    -101: "Invalid character",
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -200: "Execution error",
    -213: "Init ignored",
    -221: "Settings conflict",
    -222: "Data out of range",
    -230: "Data corrupt or stale",
    -240: "Hardware error",
    -350: "Queue overflow",
    -363: "Input buffer overrun",
    -410: "Query INTERRUPTED",
    -420: "Query UNTERMINATED",
}

# Standard Event Status Register bits (IEEE 488.2 §11.5.1).
ESR_OPC, ESR_QYE, ESR_DDE, ESR_EXE, ESR_CME = 0x01, 0x04, 0x08, 0x10, 0x20
# Status Byte bits.
STB_EAV, STB_MAV, STB_ESB, STB_MSS = 0x04, 0x10, 0x20, 0x40


class Capture(Protocol):
    """One capture of the optics: range depth (mm, NaN missing) and the registered RGB image."""

    @property
    def range_mm(self) -> NDArray[np.float32]: ...

    @property
    def rgb(self) -> NDArray[np.uint8]: ...


class FrameSource(Protocol):
    """What the scanner looks at. ``settings`` has the keys of sp.SETTING_NAMES (units in the name).

    capture() returns ``range_mm`` (200×200 float32, depth along scanner +Z in mm, NaN where
    missing, quantised to 1/64 mm) and ``rgb`` (400×400×3 uint8, RGB order).
    """

    def capture(self, settings: Mapping[str, float]) -> Capture: ...


@dataclass
class Faults:
    """Faults armed per test. Counters count down as each fault fires.

    USB-only: short_transfer, drop_transfer, stall_in, stall_out, out_timeout, deny_open.
    Both transports: no_reply, corrupt_crc, busy (busy_for), disconnect_mid_frame.
    """

    short_transfer: int = 0  # next N Bulk-IN transfers end after half their bytes
    drop_transfer: int = 0  # next N Bulk-OUT messages are acknowledged but lost
    stall_in: int = 0  # next N Bulk-IN reads STALL (pipe error) and halt the endpoint
    stall_out: int = 0  # next N Bulk-OUT writes STALL and halt the endpoint
    out_timeout: int = 0  # next N Bulk-OUT messages stop after their header: the rest is NAKed
    no_reply: int = 0  # next N query messages produce no response (host times out)
    corrupt_crc: int = 0  # next N frame blocks get one payload byte flipped after the CRC
    disconnect_mid_frame: bool = False  # the device vanishes half-way through the next frame block
    deny_open: bool = False  # opening the USB device fails with EACCES (no udev rule)
    busy_until: float = 0.0  # monotonic time until which the scanner is busy (internal recalibration)

    def busy_for(self, seconds: float) -> None:
        self.busy_until = time.monotonic() + seconds

    def take(self, name: str) -> bool:
        """Consume one count of a counter fault; True if it fires now."""
        n = getattr(self, name)
        if n > 0:
            setattr(self, name, n - 1)
            return True
        return False


class ScpiFault(Exception):
    """An error to put in the error queue: a SCPI code and extra detail."""

    def __init__(self, code: int, detail: str = "") -> None:
        super().__init__(code, detail)
        self.code, self.detail = code, detail


@dataclass(frozen=True)
class _Node:
    short: str
    long: str
    optional: bool


def _pattern(spec: str) -> tuple[_Node, ...]:
    """'SOURce:LASer:POWer[:LEVel]' -> nodes; short form = the upper-case letters."""
    nodes: list[_Node] = []
    for part in spec.replace("[", "").split(":"):
        optional = part.endswith("]")
        name = part.rstrip("]")
        short = "".join(c for c in name if c.isupper() or c.isdigit())
        nodes.append(_Node(short, name.upper(), optional))
    return tuple(nodes)


def _match(nodes: tuple[_Node, ...], tokens: list[str]) -> bool:
    if not nodes:
        return not tokens
    head, rest = nodes[0], nodes[1:]
    if tokens and tokens[0].upper() in (head.short, head.long) and _match(rest, tokens[1:]):
        return True
    return head.optional and _match(rest, tokens)


class ScannerDevice:
    """Shared device state. One ScpiSession per connection talks to it (new_session())."""

    def __init__(self, frames: FrameSource, *, serial: str = "VV000001", scan_time_s: float = 0.0,
                 faults: Faults | None = None) -> None:
        self.frames = frames
        self.serial = serial
        self.scan_time_s = scan_time_s
        self.faults = faults if faults is not None else Faults()
        self._t0 = time.monotonic()
        self._lock = threading.RLock()
        self._done = threading.Condition(self._lock)
        self._errors: deque[tuple[int, str]] = deque()
        self._esr = 0
        self._ese = 0
        self._settings = dict(sp.DEFAULT_SETTINGS)
        self._sequence = 0
        self._busy = False  # a capture is running
        self._ready_at = 0.0
        self._blocks: dict[sp.FrameKind, bytes] = {}
        self._generation = 0  # bumped by *RST/ABORt so a late capture is discarded
        self._commands = self._command_table()
        self._jobs: queue.SimpleQueue[tuple[dict[str, float], int, int, int]] = queue.SimpleQueue()
        self._worker_running = False

    # ---- state helpers -------------------------------------------------------------

    def now_us(self) -> int:
        return int((time.monotonic() - self._t0) * 1e6)

    def push_error(self, code: int, detail: str = "") -> None:
        with self._lock:
            text = ERROR_TEXT.get(code, "Error") + (f"; {detail}" if detail else "")
            if len(self._errors) >= ERROR_QUEUE_DEPTH:
                self._errors[-1] = (-350, ERROR_TEXT[-350])
            else:
                self._errors.append((code, text))
            if -199 <= code <= -100:
                self._esr |= ESR_CME
            elif -299 <= code <= -200:
                self._esr |= ESR_EXE
            elif -399 <= code <= -300:
                self._esr |= ESR_DDE
            elif -499 <= code <= -400:
                self._esr |= ESR_QYE

    def busy(self) -> bool:
        with self._lock:
            return self._busy or time.monotonic() < max(self._ready_at, self.faults.busy_until)

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until no scan is running (for *OPC?); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._done:
            while self.busy():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                wake = max(self._ready_at, self.faults.busy_until) - time.monotonic()
                self._done.wait(min(left, wake) if wake > 0 else left)
            return True

    def new_session(self) -> ScpiSession:
        return ScpiSession(self)

    # ---- scanning -------------------------------------------------------------------

    def _trigger(self) -> bytes | None:
        with self._lock:
            if self.busy():
                raise ScpiFault(-213, "scanner busy, scan in progress or recalibrating; retry when idle")
            self._sequence += 1
            self._busy = True
            self._ready_at = time.monotonic() + self.scan_time_s
            settings = dict(self._settings)
            seq, gen, trig = self._sequence, self._generation, self.now_us()
            self._jobs.put((settings, seq, gen, trig))
            if not self._worker_running:  # one worker serves all scans; it exits when idle
                self._worker_running = True
                threading.Thread(target=self._worker, daemon=True, name="scanner-capture").start()
        return None

    def _worker(self) -> None:
        while True:
            try:
                job = self._jobs.get(timeout=_WORKER_IDLE_S)
            except queue.Empty:
                with self._lock:
                    if self._jobs.empty():
                        self._worker_running = False
                        return
                continue
            self._capture(*job)

    def _capture(self, settings: dict[str, float], seq: int, gen: int, trigger_us: int) -> None:
        try:
            cap = self.frames.capture(settings)
            range_mm = np.asarray(cap.range_mm, dtype=np.float32)
            rgb = np.ascontiguousarray(cap.rgb, dtype=np.uint8)
            if range_mm.ndim != 2 or rgb.shape != (2 * range_mm.shape[0], 2 * range_mm.shape[1], 3):
                raise ValueError(f"frame source gave range {range_mm.shape} and rgb {rgb.shape}")
            wait = self._ready_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # the laser sweep takes scan_time_s
            done_us = max(self.now_us(), trigger_us + int(self.scan_time_s * 1e6))
            blocks = encode_frames(range_mm, rgb, settings, seq, trigger_us, done_us)
            error = None
        except Exception as exc:  # the optics failed: report it as the device would
            blocks, error = {}, f"frame capture failed: {exc}"
        with self._done:
            if gen == self._generation:
                self._blocks = blocks
                if error:
                    self.push_error(-240, error)
            self._busy = False
            self._done.notify_all()

    def _fetch(self, kind: sp.FrameKind) -> bytes:
        with self._lock:
            if self.busy():
                raise ScpiFault(-230, "scan in progress; wait for STAT:SCAN? to report READY")
            block = self._blocks.get(kind)
        if block is None:
            raise ScpiFault(-230, "no completed scan; send INIT:SCAN first")
        if self.faults.take("corrupt_crc"):
            damaged = bytearray(block)
            damaged[sp.HEADER_SIZE + len(damaged[sp.HEADER_SIZE:]) // 2] ^= 0x5A
            block = bytes(damaged)
        return encode_block(block)

    def _reset(self) -> None:
        with self._done:
            self._settings = dict(sp.DEFAULT_SETTINGS)
            self._blocks = {}
            self._generation += 1
            self._busy = False
            self._ready_at = 0.0
            self._esr = 0
            self._done.notify_all()

    def _scan_state(self) -> str:
        with self._lock:
            state = "BUSY" if self.busy() else ("READY" if self._blocks else "IDLE")
            return f"{state},{self._sequence}"

    # ---- commands -------------------------------------------------------------------

    def _command_table(self) -> list[tuple[tuple[_Node, ...], bool, Callable[[list[str]], bytes | None]]]:
        """(pattern, is_query, handler(args) -> reply or None)."""
        table: list[tuple[tuple[_Node, ...], bool, Callable[[list[str]], bytes | None]]] = []

        def add(spec: str, query: bool, fn: Callable[[list[str]], bytes | None]) -> None:
            table.append((_pattern(spec), query, fn))

        for name, header in sp.SETTING_COMMANDS.items():
            add(header, False, functools.partial(self._set_setting, name))
            add(header, True, _plain(functools.partial(self._get_setting, name)))
        add("INITiate:SCAN", False, _plain(self._trigger))
        add("INITiate[:IMMediate]", False, _plain(self._trigger))
        add("ABORt", False, _plain(self._abort))
        add("STATus:SCAN", True, _plain(lambda: self._scan_state().encode()))
        add("FETCh:RANGe", True, _plain(lambda: self._fetch(sp.FrameKind.RANGE)))
        add("FETCh:RGB", True, _plain(lambda: self._fetch(sp.FrameKind.RGB)))
        add("SYSTem:ERRor[:NEXT]", True, _plain(self._next_error))
        add("SYSTem:ERRor:COUNt", True, _plain(lambda: str(len(self._errors)).encode()))
        return table

    def _abort(self) -> bytes | None:
        with self._done:
            self._generation += 1
            self._busy = False
            self._ready_at = 0.0
            self._done.notify_all()
        return None

    def _get_setting(self, name: str) -> bytes:
        with self._lock:
            return _num(self._settings[name])

    def _set_setting(self, name: str, args: list[str]) -> bytes | None:
        if len(args) != 1:
            raise ScpiFault(-109 if not args else -108, f"{sp.SETTING_COMMANDS[name]} takes one number")
        lo, hi = sp.SETTING_LIMITS[name]
        word = args[0].upper()
        if word in ("MIN", "MINIMUM"):
            value = lo
        elif word in ("MAX", "MAXIMUM"):
            value = hi
        elif word in ("DEF", "DEFAULT"):
            value = sp.DEFAULT_SETTINGS[name]
        else:
            try:
                value = float(args[0])
            except ValueError:
                raise ScpiFault(-104, f"{args[0][:20]!r} is not a number") from None
            if not math.isfinite(value):
                raise ScpiFault(-104, "number must be finite")
        if not lo <= value <= hi:
            raise ScpiFault(-222, f"{name} must be {lo:g}..{hi:g}, got {value:g}")
        with self._lock:
            if self.busy():
                raise ScpiFault(-221, "settings cannot change during a scan")
            self._settings[name] = value
        return None

    def _next_error(self) -> bytes:
        with self._lock:
            code, text = self._errors.popleft() if self._errors else (0, ERROR_TEXT[0])
        return f'{code},"{text}"'.encode()

    def common(self, header: str, args: list[str], session: ScpiSession) -> bytes | None:
        """IEEE 488.2 common commands. Raises ScpiFault(-113) for unknown ones."""
        h = header.upper()
        if h not in ("*IDN?", "*RST", "*CLS", "*OPC", "*OPC?", "*ESR?", "*ESE", "*ESE?", "*STB?", "*TST?"):
            raise ScpiFault(-113, f"unknown common command {header[:20]}")
        if h == "*ESE":
            if len(args) != 1 or not args[0].isdigit() or int(args[0]) > 255:
                raise ScpiFault(-222 if args and args[0].isdigit() else -109, "*ESE takes 0..255")
            self._ese = int(args[0])
            return None
        _no_args(args)
        if h == "*IDN?":
            return f"{MANUFACTURER},{MODEL},{self.serial},{FIRMWARE}".encode()
        if h == "*RST":
            self._reset()
        elif h == "*CLS":
            with self._lock:
                self._errors.clear()
                self._esr = 0
        elif h == "*OPC":
            if self.wait_idle(60.0):
                with self._lock:
                    self._esr |= ESR_OPC
        elif h == "*OPC?":
            session.defer_until_idle = True
            return b"1"
        elif h == "*ESR?":
            with self._lock:
                value, self._esr = self._esr, 0
            return str(value).encode()
        elif h == "*ESE?":
            return str(self._ese).encode()
        elif h == "*STB?":
            return str(self._stb(session)).encode()
        elif h == "*TST?":
            return b"0"
        return None

    def _stb(self, session: ScpiSession) -> int:
        with self._lock:
            stb = (STB_EAV if self._errors else 0) | (STB_MAV if session.has_output() else 0)
            if self._esr & self._ese:
                stb |= STB_ESB
            if stb & (STB_EAV | STB_MAV | STB_ESB):
                stb |= STB_MSS
            return stb

    def dispatch(self, tokens: list[str], query: bool, args: list[str]) -> bytes | None:
        for nodes, is_query, fn in self._commands:
            if is_query == query and _match(nodes, tokens):
                return fn(args)
        raise ScpiFault(-113, ":".join(tokens)[:40] + ("?" if query else ""))


class ScpiSession:
    """Parser and output queue of one connection (IEEE 488.2 message exchange)."""

    def __init__(self, device: ScannerDevice) -> None:
        self.device = device
        self._output: deque[bytes] = deque()
        self._deferred: bytes | None = None  # a response waiting for *OPC? (scan completion)
        self.defer_until_idle = False

    def has_output(self) -> bool:
        return bool(self._output) or self._deferred is not None

    def clear(self) -> None:
        """Device clear: drop pending output."""
        self._output.clear()
        self._deferred = None

    def execute(self, message: bytes) -> None:
        """Run one program message (units separated by ';'); queue its response, if any."""
        dev = self.device
        if self.has_output():
            dev.push_error(-410, "a new command arrived before the previous reply was read")
            self.clear()
        if len(message) > INPUT_BUFFER_SIZE:
            dev.push_error(-363, f"message longer than {INPUT_BUFFER_SIZE} bytes")
            return
        try:
            text = message.decode("ascii").strip()
        except UnicodeDecodeError:
            dev.push_error(-101, "message is not ASCII")
            return
        parts: list[bytes] = []
        has_query = False
        prefix: list[str] = []
        self.defer_until_idle = False
        for unit in text.split(";"):
            unit = unit.strip()
            if not unit:
                continue
            header, _, rest = unit.partition(" ")
            args = [a.strip() for a in rest.split(",")] if rest.strip() else []
            query = header.endswith("?")
            has_query |= query
            try:
                if any(not a for a in args):
                    raise ScpiFault(-102, "empty parameter")
                if header.startswith("*"):
                    reply = dev.common(header, args, self)
                else:
                    tokens, prefix = _resolve(header.rstrip("?"), prefix)
                    reply = dev.dispatch(tokens, query, args)
            except ScpiFault as f:
                dev.push_error(f.code, f.detail)
                continue
            if reply is not None:
                parts.append(reply)
        if not parts:
            return
        if has_query and dev.faults.take("no_reply"):
            return
        response = b";".join(parts) + b"\n"
        if self.defer_until_idle:
            self._deferred = response
        else:
            self._output.append(response)

    def take_response(self, wait_s: float) -> bytes | None:
        """The next response message; waits up to ``wait_s`` for one deferred by *OPC?."""
        if self._output:
            return self._output.popleft()
        if self._deferred is not None and self.device.wait_idle(wait_s):
            out, self._deferred = self._deferred, None
            return out
        return None


def _resolve(header: str, prefix: list[str]) -> tuple[list[str], list[str]]:
    """Header tokens with the SCPI path rule: after ';' a relative header continues the
    previous header's path. Returns (tokens, new prefix)."""
    absolute = header.startswith(":")
    tokens = [t for t in header.lstrip(":").split(":")]
    if not tokens or any(not t.isalnum() or not t[0].isalpha() for t in tokens):
        raise ScpiFault(-102, f"bad header {header[:30]!r}")
    full = tokens if absolute else prefix + tokens
    return full, full[:-1]


def _no_args(args: list[str]) -> None:
    if args:
        raise ScpiFault(-108, "this command takes no parameters")


def _plain(fn: Callable[[], bytes | None]) -> Callable[[list[str]], bytes | None]:
    """Handler of a command without parameters."""
    def run(args: list[str]) -> bytes | None:
        _no_args(args)
        return fn()
    return run


def _num(value: float) -> bytes:
    return repr(float(value)).encode()


def encode_block(data: bytes) -> bytes:
    digits = str(len(data))
    return b"#" + str(len(digits)).encode() + digits.encode() + data


def encode_frames(range_mm: NDArray[np.float32], rgb: NDArray[np.uint8], settings: Mapping[str, float],
                  sequence: int, trigger_us: int, complete_us: int) -> dict[sp.FrameKind, bytes]:
    """Both frame blocks (header + payload) of one scan, as the firmware builds them."""
    offset = sp.range_offset_mm(settings["focus_mm"])
    scale = sp.DEFAULT_SCALE_MM
    with np.errstate(invalid="ignore"):
        counts_f = np.rint((range_mm.astype(np.float64) - offset) / scale)
        valid = np.isfinite(counts_f) & (counts_f >= 1) & (counts_f <= 65535)
    counts = np.where(valid, counts_f, 0).astype("<u2")
    values = tuple(float(settings[k]) for k in sp.SETTING_NAMES)
    h, w = counts.shape
    common: dict[str, Any] = {"sequence": sequence, "trigger_us": trigger_us, "complete_us": complete_us,
                              "settings": values, "payload_length": 0, "payload_crc32": 0}
    range_head = sp.FrameHeader(sp.FrameKind.RANGE, sp.SampleType.U16, w, h, missing_value=sp.MISSING_COUNT,
                                scale_mm=scale, offset_mm=offset, **common)
    rgb_head = sp.FrameHeader(sp.FrameKind.RGB, sp.SampleType.U8X3, rgb.shape[1], rgb.shape[0],
                              missing_value=0, scale_mm=1.0, offset_mm=0.0, **common)
    return {sp.FrameKind.RANGE: sp.encode_frame(range_head, counts.tobytes()),
            sp.FrameKind.RGB: sp.encode_frame(rgb_head, rgb.tobytes())}
