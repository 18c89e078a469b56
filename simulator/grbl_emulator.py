"""A GRBL 1.1h turntable emulator on a pseudo-terminal.

The emulator owns the master side of a pty; the driver opens the slave tty (``.port``, a stable
symlink such as /dev/serial/by-id would be) with pyserial as a real serial port. It answers byte for
byte as GRBL 1.1h does (see /work/shared/reference/grbl-1.1h-observed.md):

- ``\\r\\n`` line endings, no echo, one ``ok``/``error:N`` per line, real-time bytes ``? ! ~ 0x18``
  handled at once with no ``ok``; a 128-byte receive buffer fed at the 115200-baud wire rate,
  so bytes beyond it are dropped as on the real board;
- banner ``\\r\\nGrbl 1.1h ['$' for help]\\r\\n`` about 27 ms after a reset, bytes received while booting
  are lost; reset while moving gives ``ALARM:3`` and the alarm lock;
- ``$$ $# $G $I $N $X $H $N=value``; G-code ``G0 G1 G4 G10 L2/L20 G17 G20 G21 G54 G90 G91 G92 G92.1 G94
  M0 M2 M30 F N`` on axes X Y Z; other G/M words give ``error:20`` as the firmware does;
- motion on a trapezoidal profile from ``$110`` (max rate, deg/min) and ``$120`` (acceleration, deg/s²),
  one block at a time from rest to rest (no junction blending; a turntable moves one block at a time);
- status reports with GRBL's WCO/Ov refresh counters, ``Pn:`` listing the configured floating inputs;
- feed hold ``Hold:1`` -> ``Hold:0`` after decelerating at ``$120``; resume; soft limits (ALARM:2);
- settings and G54 offsets persisted in a JSON "EEPROM" file when a path is given.

Not emulated: ``$C`` check mode, ``$J`` jogging, ``$SLP``, ``$RST``, overrides, arcs, probing, spindle
and coolant (they answer ``error:3`` / ``error:20``).

Machine X is the physical table angle in degrees; ``on_position`` receives it as the axis moves.
Time: ``time_scale`` > 1 runs the firmware's clock faster than the wall clock (motion, boot delay).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import re
import select
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

VERSION_LINE = "[VER:1.1h.20190830:]"
OPTIONS_LINE = "[OPT:V,15,128]"
BANNER = "Grbl 1.1h ['$' for help]"
RX_BUFFER = 128  # RX_BUFFER_SIZE; GRBL's ring has one spare slot, so all 128 bytes are usable
PLANNER_BLOCKS = 15
LINE_BUFFER = 80
BOOT_DELAY_S = 0.027
WIRE_BYTES_PER_S = 11520  # 115200 baud, 8N1
IDLE_REFRESH = 10  # REPORT_WCO/OVR_REFRESH_IDLE_COUNT in GRBL's config.h
WCO_BUSY_REFRESH = 30
OVR_BUSY_REFRESH = 20
MAX_STEP_RATE_HZ = 30000

# GRBL's defaults.h values, with the turntable's X (degrees) replacing the first axis.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 80.0, 101: 250.0, 102: 250.0, 110: 3600.0, 111: 500.0, 112: 500.0,
    120: 360.0, 121: 10.0, 122: 10.0, 130: 360.0, 131: 200.0, 132: 200.0,
}
INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
_UNSUPPORTED_G = frozenset({2, 3, 7, 8, 9, 11, 12, 13, 14, 15, 16})
_WORD_RE = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))?")
_JUNK = bytes(b for b in range(256) if b != 0x0A)  # anything but a newline
_NUMBER_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")


@dataclass
class Faults:
    """Faults to inject; each counter is consumed as it fires. Change them at any time."""

    garbage_lines: int = 0  # junk lines (random bytes) sent before each of the next N replies
    garbage_long_bytes: int = 0  # one burst of this many junk bytes with no newline, then "\r\n"
    drop_ok: int = 0  # the next N "ok" replies are never sent
    stall_short_deg: float = 0.0  # the next move stops this far short and reports Idle there
    alarm_during_move: int | None = None  # ALARM:N half-way through the next move
    idle_after_ok_s: float | None = None  # the next move starts this long (device s) after its ok


@dataclass(frozen=True)
class MoveRecord:
    """One executed motion block, as the firmware's clock saw it (device seconds, machine degrees)."""

    start_deg: float
    target_deg: float
    end_deg: float
    feed_deg_per_min: float
    planned_s: float  # ideal trapezoidal duration
    measured_s: float  # emulator clock from first to last step (>= planned, tick-quantised)


class _Profile:
    """Rest-to-rest trapezoid (or triangle) along one axis; ``v`` deg/s, ``a`` deg/s²."""

    def __init__(self, start: float, end: float, v: float, a: float, v0: float = 0.0) -> None:
        self.start, self.end = start, end
        self.dir = 1.0 if end >= start else -1.0
        d = abs(end - start)
        self.a = a
        self.v0 = min(v0, math.sqrt(2 * a * d)) if d > 0 else 0.0
        # Peak speed reachable after accelerating from v0 and still stopping within d.
        vp = min(v, math.sqrt(max(0.0, (2 * a * d + self.v0**2) / 2)))
        vp = max(vp, self.v0)
        self.vp = vp
        self.t_acc = (vp - self.v0) / a
        self.d_acc = (vp**2 - self.v0**2) / (2 * a)
        self.d_dec = vp**2 / (2 * a)
        d_cruise = max(0.0, d - self.d_acc - self.d_dec)
        self.t_cruise = d_cruise / vp if vp > 0 else 0.0
        self.t_dec = vp / a
        self.duration = self.t_acc + self.t_cruise + self.t_dec
        self.length = d

    def at(self, t: float) -> tuple[float, float]:
        """(position deg, speed deg/s) at time t since the start of the block."""
        a, t = self.a, min(max(t, 0.0), self.duration)
        if t <= self.t_acc:
            s, v = self.v0 * t + 0.5 * a * t * t, self.v0 + a * t
        elif t <= self.t_acc + self.t_cruise:
            s, v = self.d_acc + self.vp * (t - self.t_acc), self.vp
        else:
            td = t - self.t_acc - self.t_cruise
            s = self.d_acc + self.vp * self.t_cruise + self.vp * td - 0.5 * a * td * td
            v = max(0.0, self.vp - a * td)
        s = min(s, self.length)
        return self.start + self.dir * s, v


@dataclass
class _Block:
    target: tuple[float, float, float]  # machine position, per axis
    feed: float  # deg/min
    stall_short: float = 0.0
    alarm: int | None = None
    start_delay: float = 0.0


class GrblEmulator:
    """GRBL 1.1h on a pty, run in a background thread. Use as a context manager or start()/stop().

    ``settings`` override the build defaults (DEFAULT_SETTINGS, what a blank EEPROM restores);
    ``on_position(machine_deg)`` is called from the emulator thread whenever the reported step position
    changes; ``faults`` may be changed at any time; ``eeprom_path`` persists settings and G54 as JSON;
    ``floating_pins`` is what ``Pn:`` lists (the reference board's floating inputs by default);
    ``seed`` fixes the random start delays (``idle_start_probability``) and the garbage bytes.
    """

    def __init__(
        self,
        settings: dict[int, float] | None = None,
        time_scale: float = 1.0,
        on_position: Callable[[float], None] | None = None,
        faults: Faults | None = None,
        *,
        eeprom_path: str | os.PathLike[str] | None = None,
        floating_pins: str = "PXYZRHS",
        seed: int = 0,
        idle_start_probability: float = 23 / 300,
    ) -> None:
        if time_scale <= 0:
            raise ValueError("time_scale must be > 0")
        unknown = set(settings or {}) - set(DEFAULT_SETTINGS)
        if unknown:
            raise ValueError(f"unknown GRBL settings {sorted(unknown)}")
        self.defaults = {**DEFAULT_SETTINGS, **(settings or {})}
        self.time_scale = float(time_scale)
        self.on_position = on_position
        self.faults = faults or Faults()
        self.floating_pins = floating_pins
        self.eeprom_path = Path(eeprom_path) if eeprom_path is not None else None
        self.idle_start_probability = idle_start_probability
        self.moves: list[MoveRecord] = []
        self.status_query_times: deque[float] = deque(maxlen=10000)  # wall clock of each '?' received
        self.rx_overflow_bytes = 0
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._requests: deque[str] = deque()
        self._done = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._running = False
        self._dir = tempfile.mkdtemp(prefix="grbl-emu-")
        self._link = os.path.join(self._dir, "ttyGRBL0")
        self._master = -1
        self._slave = -1
        self._tty = ""
        self._out = bytearray()
        self._wall0 = time.monotonic()
        self._power_up()

    # --- public API ---------------------------------------------------------------------------------

    @property
    def port(self) -> str:
        """Stable path of the serial port (a symlink to the current slave tty, like /dev/serial/by-id)."""
        return self._link

    @property
    def tty(self) -> str:
        """The slave tty the symlink points to right now."""
        return self._tty

    @property
    def machine_position_deg(self) -> float:
        """Current machine X (physical table angle), degrees, quantised to steps."""
        return self._quantised(self._pos[0])

    def start(self) -> GrblEmulator:
        """Open the pty and run the firmware in a background thread."""
        if self._thread is not None:
            return self
        self._open_pty()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="grbl-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the pty."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._close_pty()
        with contextlib.suppress(OSError):
            os.rmdir(self._dir)

    def unplug(self) -> None:
        """Simulate pulling the USB cable: the master closes, the driver's port hangs up."""
        self._request("unplug")

    def replug(self, power_cycle: bool = True) -> None:
        """Plug back in on a new tty behind the same ``.port`` path; a USB-powered board reboots."""
        self._request("replug-cold" if power_cycle else "replug-warm")

    def __enter__(self) -> GrblEmulator:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # --- firmware clock -------------------------------------------------------------------------------

    def _now(self) -> float:
        return (time.monotonic() - self._wall0) * self.time_scale

    # --- power-up, EEPROM ---------------------------------------------------------------------------

    def _power_up(self) -> None:
        self.settings = dict(self.defaults)
        self._g54 = [0.0, 0.0, 0.0]
        eeprom_ok = True
        if self.eeprom_path is not None:
            eeprom_ok = self._load_eeprom()
            if not eeprom_ok:
                self._save_eeprom()
        self._pos = [0.0, 0.0, 0.0]
        self._state = "Alarm" if self.settings[22] else "Idle"
        self._boot_output: list[str] = [] if eeprom_ok else ["error:7"]
        self._reset_firmware(alarm=None)

    def _load_eeprom(self) -> bool:
        assert self.eeprom_path is not None
        try:
            data = json.loads(self.eeprom_path.read_text())
            stored = {int(k): float(v) for k, v in data["settings"].items()}
            g54 = [float(v) for v in data["g54"]]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return False
        if set(stored) != set(DEFAULT_SETTINGS) or len(g54) != 3:
            return False
        self.settings, self._g54 = stored, g54
        return True

    def _save_eeprom(self) -> None:
        if self.eeprom_path is None:
            return
        tmp = self.eeprom_path.with_name(self.eeprom_path.name + ".tmp")
        tmp.write_text(json.dumps({"settings": {str(k): v for k, v in sorted(self.settings.items())},
                                   "g54": self._g54}))
        os.replace(tmp, self.eeprom_path)

    def _reset_firmware(self, alarm: int | None) -> None:
        """Soft reset: stop motion, flush buffers, reinitialise the parser, boot after BOOT_DELAY_S."""
        self._rx = bytearray()
        self._line_overflow = False
        self._in_comment = ""
        self._planner: deque[_Block] = deque()
        self._block: _Block | None = None
        self._profile: _Profile | None = None
        self._block_t0 = 0.0
        self._hold_pending = False
        self._critical = False
        self._homing: _Profile | None = None
        self._homing_end = 0.0
        if alarm is not None or self._state == "Alarm":
            self._state = "Alarm"
        elif self._state not in ("Idle", "Alarm"):
            self._state = "Idle"
        self._hold_sub = 0
        self._speed = 0.0
        self._distance_abs = True
        self._motion = 0
        self._feed: float | None = None
        self._inches = False
        self._g92 = [0.0, 0.0, 0.0]
        self._gc_pos = [self._quantised(p) for p in self._pos]
        self._wco_counter = 0
        self._ovr_counter = 0
        self._booting_until = self._now() + BOOT_DELAY_S
        boot = [*getattr(self, "_boot_output", [])]
        self._boot_output = []
        boot += ["", BANNER]
        if self._state == "Alarm":
            boot.append("[MSG:'$H'|'$X' to unlock]")
        self._pending_boot = boot

    # --- pty handling --------------------------------------------------------------------------------

    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self._tty = os.ttyname(self._slave)
        tmp = self._link + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self._tty, tmp)
        os.replace(tmp, self._link)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        self._out.clear()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self._link)

    def _request(self, what: str) -> None:
        with self._done:
            self._requests.append(what)
            if not self._done.wait_for(lambda: what not in self._requests, timeout=5):
                raise RuntimeError(f"GRBL emulator did not handle {what!r}")

    def _handle_requests(self) -> None:
        with self._done:
            while self._requests:
                what = self._requests[0]
                if what == "unplug":
                    self._close_pty()
                elif what.startswith("replug"):
                    if self._master < 0:
                        self._open_pty()
                    if what == "replug-cold":
                        self._power_up()
                self._requests.popleft()
                self._done.notify_all()

    # --- main loop ---------------------------------------------------------------------------------

    def _run(self) -> None:
        last = time.monotonic()
        while self._running:
            self._handle_requests()
            busy = self._block is not None or self._homing is not None or self._pending_boot or self._planner
            timeout = 0.002 if busy or self._out else 0.02
            if self._master < 0:
                time.sleep(timeout)
                continue
            try:
                readable, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                continue
            now_wall = time.monotonic()
            budget = max(1, int((now_wall - last) * WIRE_BYTES_PER_S))
            last = now_wall
            if readable:
                try:
                    data = os.read(self._master, min(budget, 4096))
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""  # EIO: nobody holds the slave open besides us; keep waiting
                self._receive(data)
            self._step()
            self._flush()

    def _flush(self) -> None:
        if self._master < 0 or not self._out:
            return
        try:
            n = os.write(self._master, bytes(self._out))
            del self._out[:n]
        except BlockingIOError:
            pass
        except OSError:
            self._out.clear()

    def _send(self, line: str) -> None:
        f = self.faults
        with self._lock:
            if line == "ok" and f.drop_ok > 0:
                f.drop_ok -= 1
                return
            if f.garbage_lines > 0:
                f.garbage_lines -= 1
                junk = bytes(self._rng.choice(_JUNK) for _ in range(self._rng.randint(1, 40)))
                self._out += junk + b"\r\n"
            if f.garbage_long_bytes > 0:
                self._out += bytes(self._rng.randrange(0x21, 0x7F) for _ in range(f.garbage_long_bytes)) + b"\r\n"
                f.garbage_long_bytes = 0
        self._out += line.encode("ascii") + b"\r\n"

    # --- bytes in --------------------------------------------------------------------------------------

    def _receive(self, data: bytes) -> None:
        for byte in data:
            if self._pending_boot:
                continue  # still booting: the UART is not listening yet
            if byte == 0x18:
                self._soft_reset()
            elif byte == ord("?"):
                self.status_query_times.append(time.monotonic())
                self._send(self._status_report())
            elif byte == ord("!"):
                self._feed_hold()
            elif byte == ord("~"):
                self._cycle_start()
            elif byte >= 0x80:
                continue  # extended real-time commands (overrides, jog cancel): not emulated
            elif len(self._rx) >= RX_BUFFER:
                self.rx_overflow_bytes += 1
            else:
                self._rx.append(byte)
            self._process_lines()
        self._process_lines()

    def _process_lines(self) -> None:
        while not self._pending_boot and not self._critical and self._homing is None:
            if len(self._planner) >= PLANNER_BLOCKS:
                return
            ends = [i for i in (self._rx.find(b"\n"), self._rx.find(b"\r")) if i >= 0]
            if not ends:
                return
            end = min(ends)
            raw = bytes(self._rx[:end])
            del self._rx[: end + 1]
            self._execute_line(raw)

    def _clean_line(self, raw: bytes) -> str | None:
        """GRBL's line filter: drop spaces, comments and control bytes, upper-case; None on overflow."""
        out: list[str] = []
        paren = False
        for ch in raw.decode("latin-1"):
            if paren:
                paren = ch != ")"
                continue
            if ch == "(":
                paren = True
            elif ch == ";":
                break
            elif ch <= " " or ch == "\x7f":
                continue
            else:
                out.append(ch.upper() if "a" <= ch <= "z" else ch)
        text = "".join(out)
        return None if len(text) >= LINE_BUFFER else text

    def _execute_line(self, raw: bytes) -> None:
        line = self._clean_line(raw)
        if line is None:
            self._send("error:11")
            return
        if line == "":
            self._send("ok")
            return
        code = self._system_command(line) if line.startswith("$") else self._gcode(line)
        if code is None:
            return  # the line caused a critical alarm: no reply
        self._send("ok" if code == 0 else f"error:{code}")

    # --- real-time commands ---------------------------------------------------------------------------

    def _moving(self) -> bool:
        return self._state == "Run" or (self._state == "Hold" and self._hold_sub == 1) or self._homing is not None

    def _soft_reset(self) -> None:
        alarm = None
        if self._homing is not None:
            alarm = 6
        elif self._moving():
            alarm = 3
        if alarm is not None:
            self._pos = [self._quantised(p) for p in self._pos]
            self._state = "Alarm"
            self._send(f"ALARM:{alarm}")
        self._reset_firmware(alarm)

    def _feed_hold(self) -> None:
        if self._state == "Run":
            self._state, self._hold_sub = "Hold", 1
            self._begin_deceleration()
        elif self._state == "Idle":
            self._state, self._hold_sub = "Hold", 0
            if self._block is not None:
                self._block_t0 = math.inf  # planned but not started: it waits for the resume

    def _cycle_start(self) -> None:
        if self._state == "Hold" and self._hold_sub == 0:
            if self._block is not None or self._planner:
                self._state = "Run"
                if self._block is not None:
                    self._start_profile(self._block, self._now())
            else:
                self._state = "Idle"

    def _begin_deceleration(self) -> None:
        """Feed hold: stop at $120 from the current speed (or finish the block if it stops sooner)."""
        if self._profile is None or self._block is None:
            return
        now = self._now()
        pos, v = self._profile.at(now - self._block_t0)
        remaining = abs(self._profile.end - pos)
        if v**2 / (2 * self._accel()) >= remaining:
            return  # already braking into the block's end
        stop = pos + self._profile.dir * v**2 / (2 * self._accel())
        self._profile = _Profile(pos, stop, v, self._accel(), v0=v)
        self._block_t0 = now

    # --- status report --------------------------------------------------------------------------------

    def _quantised(self, deg: float, axis: int = 0) -> float:
        spd = self.settings[100 + axis]
        return round(deg * spd) / spd

    def _wco(self) -> list[float]:
        return [self._g54[i] + self._g92[i] for i in range(3)]

    def _status_report(self) -> str:
        state = f"Hold:{self._hold_sub}" if self._state == "Hold" else self._state
        mpos = [self._quantised(p, i) for i, p in enumerate(self._pos)]
        mask = int(self.settings[10])
        wco = self._wco()
        parts = [state]
        if mask & 1:
            parts.append("MPos:" + ",".join(f"{v:.3f}" for v in mpos))
        else:
            parts.append("WPos:" + ",".join(f"{m - w:.3f}" for m, w in zip(mpos, wco, strict=True)))
        if mask & 2:
            parts.append(f"Bf:{PLANNER_BLOCKS - len(self._planner) - (self._block is not None)},"
                         f"{RX_BUFFER - len(self._rx)}")
        parts.append(f"FS:{round(self._speed * 60)},0")
        if self.floating_pins:
            parts.append("Pn:" + self.floating_pins)
        busy = self._state in ("Run", "Hold", "Home", "Door")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (WCO_BUSY_REFRESH if busy else IDLE_REFRESH) - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            parts.append("WCO:" + ",".join(f"{v:.3f}" for v in wco))
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (OVR_BUSY_REFRESH if busy else IDLE_REFRESH) - 1
            parts.append("Ov:100,100,100")
        return "<" + "|".join(parts) + ">"

    # --- $ commands -------------------------------------------------------------------------------------

    def _system_command(self, line: str) -> int | None:
        idle_or_alarm = self._state in ("Idle", "Alarm")
        if line == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
        elif line == "$$":
            if self._state in ("Run", "Hold"):
                return 8
            for n, v in sorted(self.settings.items()):
                self._send(f"${n}={int(v)}" if n in INTEGER_SETTINGS else f"${n}={v:.3f}")
        elif line == "$#":
            if self._state in ("Run", "Hold"):
                return 8
            for name in ("G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30", "G92"):
                vec = self._g54 if name == "G54" else self._g92 if name == "G92" else [0.0, 0.0, 0.0]
                self._send(f"[{name}:" + ",".join(f"{v:.3f}" for v in vec) + "]")
            self._send("[TLO:0.000]")
            self._send("[PRB:0.000,0.000,0.000:0]")
        elif line == "$G":
            dist = "G90" if self._distance_abs else "G91"
            units = "G20" if self._inches else "G21"
            feed = self._feed if self._feed is not None else 0.0
            self._send(f"[GC:G{self._motion} G54 G17 {units} {dist} G94 M5 M9 T0 F{feed:g} S0]")
        elif line == "$I":
            if not idle_or_alarm:
                return 8
            self._send(VERSION_LINE)
            self._send(OPTIONS_LINE)
        elif line == "$N":
            if not idle_or_alarm:
                return 8
            self._send("$N0=")
            self._send("$N1=")
        elif line == "$X":
            if not idle_or_alarm:
                return 8
            if self._state == "Alarm":
                self._send("[MSG:Caution: Unlocked]")
                self._state = "Idle"
        elif line == "$H":
            if not self.settings[22]:
                return 5
            if not idle_or_alarm:
                return 8
            self._start_homing()
            return None  # "ok" comes when the cycle completes
        elif "=" in line and line[1:2].isdigit():
            if not idle_or_alarm:
                return 8
            return self._store_setting(line)
        else:
            return 3
        return 0

    def _store_setting(self, line: str) -> int:
        key, _, text = line[1:].partition("=")
        if not key.isdigit():
            return 3
        if not _NUMBER_RE.fullmatch(text):
            return 2
        n, value = int(key), float(text)
        if n not in self.settings:
            return 3
        if value < 0:
            return 4
        if n == 0 and value < 3:
            return 6
        if n in INTEGER_SETTINGS:
            value = float(int(value))
        if n == 20 and value and not self.settings[22]:
            return 10
        axis = n % 10
        if 110 <= n <= 112 and value * self.settings[100 + axis] > MAX_STEP_RATE_HZ * 60:
            return 12
        if 100 <= n <= 102 and value * self.settings[110 + axis] > MAX_STEP_RATE_HZ * 60:
            return 12
        if (100 <= n <= 102 or 120 <= n <= 122) and value == 0:
            return 4  # a zero would stop the firmware's step arithmetic
        self.settings[n] = value
        self._save_eeprom()
        if n == 22 and not value and self.settings[20]:
            self.settings[20] = 0.0  # soft limits need homing; GRBL clears them with it
            self._save_eeprom()
        return 0

    # --- G-code ------------------------------------------------------------------------------------------

    def _gcode(self, line: str) -> int | None:
        if self._state == "Alarm":
            return 9
        words: list[tuple[str, float]] = []
        pos = 0
        while pos < len(line):
            m = _WORD_RE.match(line, pos)
            if not m:
                return 1
            if m.group(2) is None:
                return 2
            words.append((m.group(1), float(m.group(2))))
            pos = m.end()
        g_words = [v for k, v in words if k == "G"]
        m_words = [v for k, v in words if k == "M"]
        values: dict[str, float] = {}
        for k, v in words:
            if k in ("G", "M"):
                continue
            if k in values:
                return 25
            if k not in "XYZFNLPS":
                return 20
            values[k] = v
        motion: int | None = None
        nonmodal: float | None = None
        groups: set[str] = set()
        for g in g_words:
            gi = round(g * 10)
            if gi % 10 and gi not in (921,):
                return 20
            code = gi // 10 if gi % 10 == 0 else gi / 10
            if code in _UNSUPPORTED_G or code not in (0, 1, 4, 10, 17, 20, 21, 54, 90, 91, 92, 92.1, 94):
                return 20
            group = ("motion" if code in (0, 1) else "nonmodal" if code in (4, 10, 92, 92.1) else
                     "units" if code in (20, 21) else "distance" if code in (90, 91) else str(code))
            if group in groups:
                return 21
            groups.add(group)
            if group == "motion":
                motion = int(code)
            elif group == "nonmodal":
                nonmodal = code
            elif code in (20, 21):
                self._inches = code == 20
            elif code in (90, 91):
                self._distance_abs = code == 90
        for mcode in m_words:
            if mcode not in (0, 1, 2, 30, 5, 9):
                return 20
        if "F" in values:
            if values["F"] < 0:
                return 4
            self._feed = values["F"] * (25.4 if self._inches else 1.0)
        if motion is not None:
            self._motion = motion
        unit = 25.4 if self._inches else 1.0
        axes = {i: values[a] * unit for i, a in enumerate("XYZ") if a in values}
        if nonmodal == 4:
            return 0 if "P" in values else 28
        if nonmodal == 10:
            return self._g10(values, axes)
        if nonmodal == 92:
            if not axes:
                return 26
            for i, v in axes.items():
                self._g92[i] = self._gc_pos[i] - self._g54[i] - v
            self._wco_counter = 0
            return 0
        if nonmodal == 92.1:
            self._g92 = [0.0, 0.0, 0.0]
            self._wco_counter = 0
            return 0
        if not axes:
            return 0
        return self._plan_motion(axes)

    def _g10(self, values: dict[str, float], axes: dict[int, float]) -> int:
        if "L" not in values or "P" not in values:
            return 28
        if values["L"] not in (2, 20) or values["P"] not in (0, 1):
            return 20 if values["L"] not in (2, 20) else 29
        if not axes:
            return 26
        for i, v in axes.items():
            if values["L"] == 20:
                self._g54[i] = self._gc_pos[i] - self._g92[i] - v
            else:
                self._g54[i] = v
        self._save_eeprom()
        self._wco_counter = 0
        return 0

    def _plan_motion(self, axes: dict[int, float]) -> int | None:
        if self._motion == 1 and not self._feed:
            return 22
        target = list(self._gc_pos)
        wco = self._wco()
        for i, v in axes.items():
            target[i] = v + wco[i] if self._distance_abs else self._gc_pos[i] + v
        target = [self._quantised(t, i) for i, t in enumerate(target)]
        if self.settings[20] and any(t > 0 or t < -self.settings[130 + i] for i, t in enumerate(target)):
            self._critical_alarm(2)
            return None
        if self.settings[21] and "X" in self.floating_pins:
            self._critical_alarm(1)
            return None
        feed = self.settings[110] if self._motion == 0 else min(float(self._feed or 0), self.settings[110])
        if target == self._gc_pos:
            return 0
        f = self.faults
        with self._lock:
            block = _Block(tuple(target), feed, f.stall_short_deg, f.alarm_during_move)  # type: ignore[arg-type]
            f.stall_short_deg, f.alarm_during_move = 0.0, None
            if f.idle_after_ok_s is not None:
                block.start_delay, f.idle_after_ok_s = f.idle_after_ok_s, None
            elif self._rng.random() < self.idle_start_probability:
                block.start_delay = 0.05
        self._planner.append(block)
        self._gc_pos = target
        return 0

    def _critical_alarm(self, code: int) -> None:
        """Hard/soft limit: everything stops, only reset and status reports work until a reset."""
        self._block, self._profile = None, None
        self._planner.clear()
        self._speed = 0.0
        self._state = "Alarm"
        self._critical = True
        self._send(f"ALARM:{code}")
        self._send("[MSG:Reset to continue]")

    def _accel(self) -> float:
        return max(self.settings[120], 1e-6)

    # --- motion -----------------------------------------------------------------------------------------

    def _start_profile(self, block: _Block, now: float) -> None:
        end = block.target[0] - math.copysign(block.stall_short, block.target[0] - self._pos[0])
        self._profile = _Profile(self._pos[0], end, block.feed / 60.0, self._accel())
        self._block_t0 = now

    def _start_homing(self) -> None:
        self._state = "Home"
        seek = max(self.settings[25], 1.0) / 60.0
        self._homing = _Profile(self._pos[0], 0.0, seek, self._accel())
        self._homing_end = self._now() + self._homing.duration
        self._block_t0 = self._now()

    def _step(self) -> None:
        now = self._now()
        if self._pending_boot and now >= self._booting_until:
            for line in self._pending_boot:
                self._send(line)
            self._pending_boot = []
            self._process_lines()
        if self._homing is not None:
            x, self._speed = self._homing.at(now - self._block_t0)
            self._set_x(x)
            if now >= self._homing_end:
                pulloff = self.settings[27]
                home = -self.settings[130] + pulloff if int(self.settings[23]) & 1 else -pulloff
                self._homing, self._speed = None, 0.0
                self._set_x(home)
                self._gc_pos = [self._quantised(p) for p in self._pos]
                self._state = "Idle"
                self._send("ok")
                self._process_lines()
            return
        if self._block is None and self._planner and self._state in ("Idle", "Run"):
            block = self._planner.popleft()
            self._block = block
            self._block_start_x = self._pos[0]
            self._block_started = now + block.start_delay
            self._start_profile(block, self._block_started)
            self._process_lines()
        if self._block is None or self._profile is None:
            return
        if now < self._block_t0:
            return  # planned, stepper not yet started: status still says Idle at the start
        if self._state == "Idle":
            self._state = "Run"
        t = now - self._block_t0
        block = self._block
        if block.alarm is not None and t >= self._profile.duration / 2 and self._state == "Run":
            x, _ = self._profile.at(t)
            self._set_x(x)
            self._critical_alarm(block.alarm)
            return
        x, self._speed = self._profile.at(t)
        self._set_x(x)
        if t < self._profile.duration:
            return
        if self._state == "Hold":
            self._hold_sub, self._speed = 0, 0.0
            if abs(self._pos[0] - self._profile.end) < 1e-9 and self._profile.end == self._stall_end(block):
                self._finish_block(now)
            return
        self._finish_block(now)

    def _stall_end(self, block: _Block) -> float:
        return block.target[0] - math.copysign(block.stall_short, block.target[0] - self._block_start_x)

    def _finish_block(self, now: float) -> None:
        block = self._block
        assert block is not None and self._profile is not None
        end = self._stall_end(block)
        self._set_x(end)
        start = self._block_start_x
        planned = _Profile(start, block.target[0], block.feed / 60.0, self._accel()).duration
        self.moves.append(MoveRecord(start, block.target[0], self._quantised(end), block.feed,
                                     planned, now - self._block_started))
        if block.stall_short:
            # The mechanism stalled; the firmware counts steps it never made, so its step count
            # is wrong. A closed-loop board reports where the table really is: the stall position.
            self._gc_pos[0] = self._quantised(end)
        self._block, self._profile, self._speed = None, None, 0.0
        if self._state == "Run":
            self._state = "Run" if self._planner else "Idle"
        self._process_lines()

    def _set_x(self, x: float) -> None:
        old = self._quantised(self._pos[0])
        self._pos[0] = x
        new = self._quantised(x)
        if self.on_position is not None and new != old:
            self.on_position(new)
