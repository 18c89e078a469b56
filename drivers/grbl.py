"""GRBL 1.1 wire codec: parse what the firmware sends, format what we send. No I/O.

Specification: the GRBL 1.1 interface documentation (gnea/grbl wiki "Grbl v1.1 Interface",
doc/csv/error_codes_en_US.csv, doc/csv/alarm_codes_en_US.csv), checked against bytes observed from
GRBL 1.1h firmware (docs in /work/shared/reference/grbl-1.1h-observed.md).

The turntable axis is X; GRBL calls its units "mm" but for the turntable every X value here is
degrees (positions) and degrees per minute (feed rates).

Every parse function raises :class:`drivers.errors.ProtocolError`, and nothing else, on bad input.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from drivers.errors import ProtocolError

# Real-time command bytes: picked off by the firmware immediately, never answered with ``ok``.
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"

RX_BUFFER_SIZE = 128  # serial receive buffer of GRBL on an ATmega328P ([OPT:...,128])
LINE_MAX_CHARS = 79  # GRBL's line buffer is 80 bytes including the terminator
MAX_WIRE_LINE = 255  # longest line GRBL itself ever sends is far shorter; longer means garbage

# Error codes of GRBL 1.1: code -> (short name, description), from the firmware's documentation.
ERROR_CODES: dict[int, tuple[str, str]] = {
    1: ("Expected command letter", "G-code words consist of a letter and a value. Letter was not found."),
    2: ("Bad number format", "Missing the expected G-code word value or numeric value format is not valid."),
    3: ("Invalid statement", "Grbl '$' system command was not recognized or supported."),
    4: ("Value < 0", "Negative value received for an expected positive value."),
    5: ("Setting disabled", "Homing cycle failure. Homing is not enabled via settings."),
    6: ("Value < 3 usec", "Minimum step pulse time must be greater than 3usec."),
    7: ("EEPROM read fail. Using defaults",
        "An EEPROM read failed. Auto-restoring affected EEPROM to default values."),
    8: ("Not idle", "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job."),
    9: ("G-code lock", "G-code commands are locked out during alarm or jog state."),
    10: ("Homing not enabled", "Soft limits cannot be enabled without homing also enabled."),
    11: ("Line overflow", "Max characters per line exceeded. Received command line was not executed."),
    12: ("Step rate > 30kHz",
         "Grbl '$' setting value cause the step rate to exceed the maximum supported."),
    13: ("Check Door", "Safety door detected as opened and door state initiated."),
    14: ("Line length exceeded",
         "Build info or startup line exceeded EEPROM line length limit. Line not stored."),
    15: ("Travel exceeded", "Jog target exceeds machine travel. Jog command has been ignored."),
    16: ("Invalid jog command", "Jog command has no '=' or contains prohibited g-code."),
    17: ("Setting disabled", "Laser mode requires PWM output."),
    20: ("Unsupported command", "Unsupported or invalid g-code command found in block."),
    21: ("Modal group violation", "More than one g-code command from same modal group found in block."),
    22: ("Undefined feed rate", "Feed rate has not yet been set or is undefined."),
    23: ("Invalid gcode ID:23", "G-code command in block requires an integer value."),
    24: ("Invalid gcode ID:24", "More than one g-code command that requires axis words found in block."),
    25: ("Invalid gcode ID:25", "Repeated g-code word found in block."),
    26: ("Invalid gcode ID:26",
         "No axis words found in block for g-code command or current modal state which requires them."),
    27: ("Invalid gcode ID:27", "Line number value is invalid."),
    28: ("Invalid gcode ID:28", "G-code command is missing a required value word."),
    29: ("Invalid gcode ID:29", "G59.x work coordinate systems are not supported."),
    30: ("Invalid gcode ID:30", "G53 only allowed with G0 and G1 motion modes."),
    31: ("Invalid gcode ID:31", "Axis words found in block when no command or current modal state uses them."),
    32: ("Invalid gcode ID:32", "G2 and G3 arcs require at least one in-plane axis word."),
    33: ("Invalid gcode ID:33", "Motion command target is invalid."),
    34: ("Invalid gcode ID:34", "Arc radius value is invalid."),
    35: ("Invalid gcode ID:35", "G2 and G3 arcs require at least one in-plane offset word."),
    36: ("Invalid gcode ID:36", "Unused value words found in block."),
    37: ("Invalid gcode ID:37",
         "G43.1 dynamic tool length offset is not assigned to configured tool length axis."),
    38: ("Invalid gcode ID:38", "Tool number greater than max supported value."),
}

# Alarm codes of GRBL 1.1: code -> (short name, description).
ALARM_CODES: dict[int, tuple[str, str]] = {
    1: ("Hard limit", "Hard limit has been triggered. Machine position is likely lost due to sudden halt. "
        "Re-homing is highly recommended."),
    2: ("Soft limit", "Soft limit alarm. G-code motion target exceeds machine travel. Machine position "
        "retained. Alarm may be safely unlocked."),
    3: ("Abort during cycle", "Reset while in motion. Machine position is likely lost due to sudden halt. "
        "Re-homing is highly recommended."),
    4: ("Probe fail", "Probe fail. Probe is not in the expected initial state before starting probe cycle "
        "when G38.2 and G38.3 is not triggered and G38.4 and G38.5 is triggered."),
    5: ("Probe fail", "Probe fail. Probe did not contact the workpiece within the programmed travel for "
        "G38.2 and G38.4."),
    6: ("Homing fail", "Homing fail. The active homing cycle was reset."),
    7: ("Homing fail", "Homing fail. Safety door was opened during homing cycle."),
    8: ("Homing fail", "Homing fail. Pull off travel failed to clear limit switch. Try increasing pull-off "
        "setting or check wiring."),
    9: ("Homing fail", "Homing fail. Could not find limit switch within search distances. Try increasing "
        "max travel, decreasing pull-off distance, or check wiring."),
    10: ("Homing fail", "Homing fail. On dual axis machines, could not find the second limit switch for "
         "self-squaring."),
}

# Alarms after which the step counter no longer matches the mechanism.
POSITION_LOST_ALARMS = frozenset({1, 3, 6, 7, 8, 9, 10})

STATES = frozenset({"Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep"})
_SUBSTATES = {"Hold": range(0, 2), "Door": range(0, 4)}


def error_message(code: int) -> str:
    """GRBL's own text for ``error:code`` (unknown codes are named as such)."""
    name, text = ERROR_CODES.get(code, ("Unknown error", "Not a GRBL 1.1 error code."))
    return f"error:{code} ({name}) {text}"


def alarm_message(code: int) -> str:
    """GRBL's own text for ``ALARM:code``."""
    name, text = ALARM_CODES.get(code, ("Unknown alarm", "Not a GRBL 1.1 alarm code."))
    return f"ALARM:{code} ({name}) {text}"


# --- messages --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ok:
    """``ok``: the line was parsed and executed (for motion: planned, not finished)."""


@dataclass(frozen=True)
class ErrorReply:
    """``error:N``: the line was rejected."""

    code: int


@dataclass(frozen=True)
class AlarmMessage:
    """``ALARM:N`` push message."""

    code: int


@dataclass(frozen=True)
class Banner:
    """Start-up banner ``Grbl 1.1h ['$' for help]``."""

    version: str


@dataclass(frozen=True)
class Setting:
    """One ``$$`` line, ``$100=80.000``."""

    number: int
    value: float


@dataclass(frozen=True)
class Feedback:
    """A bracketed push or query message: ``[MSG:...]``, ``[VER:...]``, ``[OPT:...]``, ``[G54:...]``..."""

    key: str
    text: str


@dataclass(frozen=True)
class StartupEcho:
    """``>G54:ok``: a stored start-up line was executed."""

    text: str


@dataclass(frozen=True)
class Empty:
    """An empty line (GRBL prints one before the banner)."""


@dataclass(frozen=True)
class StatusReport:
    """One real-time status report. Positions are per axis (X first), in degrees for X.

    ``mpos`` and ``wpos`` are exclusive on the wire ($10 bit 0); ``wco`` appears only now and then.
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    pins: frozenset[str] = field(default_factory=frozenset)
    overrides: tuple[int, int, int] | None = None
    buffer: tuple[int, int] | None = None  # (planner blocks free, rx bytes free)
    line_number: int | None = None
    accessories: frozenset[str] = field(default_factory=frozenset)

    def work_x(self, wco_x: float | None) -> float | None:
        """Work position of X (degrees) = MPos − WCO, or WPos as sent; None if WCO is needed but unknown."""
        if self.wpos is not None:
            return self.wpos[0]
        if self.mpos is None:
            return None
        wco = self.wco[0] if self.wco is not None else wco_x
        return None if wco is None else self.mpos[0] - wco

    def machine_x(self, wco_x: float | None) -> float | None:
        """Machine position of X (degrees) = WPos + WCO, or MPos as sent."""
        if self.mpos is not None:
            return self.mpos[0]
        if self.wpos is None:
            return None
        wco = self.wco[0] if self.wco is not None else wco_x
        return None if wco is None else self.wpos[0] + wco


Message = Ok | ErrorReply | AlarmMessage | Banner | Setting | Feedback | StartupEcho | Empty | StatusReport

# A GRBL decimal: optional sign, digits with an optional fraction. No exponents, no inf/nan.
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_NUM_RE = re.compile(_NUM)
_INT_RE = re.compile(r"\d{1,6}")
_BANNER_RE = re.compile(r"Grbl (1\.1[a-z]?) \['\$' for help\]")
_SETTING_RE = re.compile(r"\$(\d{1,4})=(" + _NUM + r")")
_FEEDBACK_RE = re.compile(r"\[([A-Z][A-Z0-9]{0,7}):(.*)\]")
_CODE_RE = re.compile(r"(error|ALARM):(\d{1,3})")
_PINS = frozenset("XYZABCPDHRS")
_ACCESSORIES = frozenset("SCFM")


def _number(text: str, what: str) -> float:
    if len(text) > 24 or not _NUM_RE.fullmatch(text):
        raise ProtocolError(f"GRBL sent {what} {text[:40]!r}, which is not a decimal number")
    return float(text)


def _integer(text: str, what: str) -> int:
    if not _INT_RE.fullmatch(text):
        raise ProtocolError(f"GRBL sent {what} {text[:40]!r}, which is not a small integer")
    return int(text)


def _vector(text: str, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    if not 1 <= len(parts) <= 6:
        raise ProtocolError(f"GRBL sent {what} with {len(parts)} axes; expected 1 to 6")
    return tuple(_number(p, what) for p in parts)


def _split_state(text: str) -> tuple[str, int | None]:
    name, sep, sub = text.partition(":")
    if name not in STATES:
        raise ProtocolError(f"GRBL status report has unknown state {text[:20]!r}")
    if not sep:
        return name, None
    allowed = _SUBSTATES.get(name)
    if allowed is None or not sub.isdigit() or len(sub) > 2 or int(sub) not in allowed:
        raise ProtocolError(f"GRBL status report has invalid sub-state {text[:20]!r}")
    return name, int(sub)


def parse_status(line: str) -> StatusReport:
    """Parse ``<State|MPos:…|…>``; optional fields may come in any subset and order, each at most once."""
    if len(line) > MAX_WIRE_LINE:
        raise ProtocolError(f"GRBL status report is {len(line)} characters long; a real one is under 200")
    if not (line.startswith("<") and line.endswith(">")):
        raise ProtocolError(f"not a GRBL status report (must be enclosed in <>): {line[:40]!r}")
    fields = line[1:-1].split("|")
    state, substate = _split_state(fields[0])
    values: dict[str, object] = {}
    for item in fields[1:]:
        key, sep, text = item.partition(":")
        if not sep:
            raise ProtocolError(f"GRBL status field {item[:20]!r} has no ':'")
        if key in values:
            raise ProtocolError(f"GRBL status report repeats field {key!r}")
        if key in ("MPos", "WPos", "WCO"):
            values[key] = _vector(text, key)
        elif key == "FS":
            fs = _vector(text, key)
            if len(fs) != 2:
                raise ProtocolError(f"GRBL status field FS needs feed,speed; got {text[:20]!r}")
            values[key] = fs
        elif key == "F":
            values[key] = _number(text, key)
        elif key == "Bf":
            bf = text.split(",")
            if len(bf) != 2:
                raise ProtocolError(f"GRBL status field Bf needs blocks,bytes; got {text[:20]!r}")
            values[key] = (_integer(bf[0], "Bf"), _integer(bf[1], "Bf"))
        elif key == "Ln":
            values[key] = _integer(text, key)
        elif key == "Ov":
            ov = text.split(",")
            if len(ov) != 3:
                raise ProtocolError(f"GRBL status field Ov needs feed,rapid,spindle; got {text[:20]!r}")
            values[key] = (_integer(ov[0], "Ov"), _integer(ov[1], "Ov"), _integer(ov[2], "Ov"))
        elif key in ("Pn", "A"):
            letters = frozenset(text)
            allowed = _PINS if key == "Pn" else _ACCESSORIES
            if not text or not letters <= allowed or len(letters) != len(text):
                raise ProtocolError(f"GRBL status field {key} has unexpected letters {text[:20]!r}")
            values[key] = letters
        else:
            raise ProtocolError(f"GRBL status report has unknown field {key[:20]!r}")
    if "MPos" in values and "WPos" in values:
        raise ProtocolError("GRBL status report carries both MPos and WPos")
    if "FS" in values and "F" in values:
        raise ProtocolError("GRBL status report carries both FS and F")
    fs_val = values.get("FS")
    feed: float | None
    spindle: float | None = None
    if isinstance(fs_val, tuple):
        feed, spindle = fs_val[0], fs_val[1]
    else:
        f_val = values.get("F")
        feed = f_val if isinstance(f_val, float) else None
    return StatusReport(
        state=state,
        substate=substate,
        mpos=values.get("MPos"),  # type: ignore[arg-type]
        wpos=values.get("WPos"),  # type: ignore[arg-type]
        wco=values.get("WCO"),  # type: ignore[arg-type]
        feed=feed,
        spindle=spindle,
        pins=values.get("Pn", frozenset()),  # type: ignore[arg-type]
        overrides=values.get("Ov"),  # type: ignore[arg-type]
        buffer=values.get("Bf"),  # type: ignore[arg-type]
        line_number=values.get("Ln"),  # type: ignore[arg-type]
        accessories=values.get("A", frozenset()),  # type: ignore[arg-type]
    )


def parse_setting(line: str) -> Setting:
    """Parse one ``$$`` line such as ``$100=80.000`` or ``$10=1``."""
    m = _SETTING_RE.fullmatch(line) if len(line) <= 40 else None
    if not m:
        raise ProtocolError(f"not a GRBL setting line ($N=value): {line[:40]!r}")
    return Setting(int(m.group(1)), float(m.group(2)))


def parse_banner(line: str) -> Banner:
    """Parse ``Grbl 1.1h ['$' for help]``; only GRBL 1.1 is accepted."""
    m = _BANNER_RE.fullmatch(line) if len(line) <= 40 else None
    if not m:
        raise ProtocolError(f"not a GRBL 1.1 start-up banner: {line[:40]!r}")
    return Banner(m.group(1))


def decode_line(raw: bytes) -> str:
    """Bytes of one line without its terminator -> text; GRBL sends printable ASCII only."""
    if len(raw) > MAX_WIRE_LINE:
        raise ProtocolError(f"GRBL line of {len(raw)} bytes is far longer than any the firmware sends")
    if any(b < 0x20 or b > 0x7E for b in raw):
        raise ProtocolError(f"GRBL line holds non-printable bytes: {raw[:40]!r}")
    return raw.decode("ascii")


def parse_line(line: str) -> Message:
    """Classify and parse one line received from GRBL (terminator already removed)."""
    if len(line) > MAX_WIRE_LINE:
        raise ProtocolError(f"GRBL line of {len(line)} characters is far longer than any the firmware sends")
    if line == "":
        return Empty()
    if line == "ok":
        return Ok()
    if line.startswith("<"):
        return parse_status(line)
    if line.startswith("$"):
        return parse_setting(line)
    if line.startswith("Grbl "):
        return parse_banner(line)
    if line.startswith("["):
        fm = _FEEDBACK_RE.fullmatch(line)
        if not fm:
            raise ProtocolError(f"malformed GRBL feedback message: {line[:40]!r}")
        return Feedback(fm.group(1), fm.group(2))
    if line.startswith(">") and line.endswith(":ok"):
        return StartupEcho(line[1:-3])
    cm = _CODE_RE.fullmatch(line)
    if cm:
        code = int(cm.group(2))
        return ErrorReply(code) if cm.group(1) == "error" else AlarmMessage(code)
    raise ProtocolError(f"unrecognised line from GRBL: {line[:40]!r}")


def parse_version(feedback: Feedback) -> str:
    """``[VER:1.1h.20190830:]`` -> ``1.1h.20190830``."""
    if feedback.key != "VER":
        raise ProtocolError(f"expected [VER:...], got [{feedback.key}:...]")
    return feedback.text.partition(":")[0]


def parse_options(feedback: Feedback) -> tuple[str, int, int]:
    """``[OPT:V,15,128]`` -> (option letters, planner blocks, serial rx buffer bytes)."""
    parts = feedback.text.split(",")
    if feedback.key != "OPT" or len(parts) != 3:
        raise ProtocolError(f"expected [OPT:codes,blocks,rxbytes], got [{feedback.key}:{feedback.text[:30]}]")
    return parts[0], _integer(parts[1], "OPT blocks"), _integer(parts[2], "OPT rx buffer")


def parse_offset(feedback: Feedback) -> tuple[float, ...]:
    """A ``$#`` line such as ``[G54:10.000,0.000,0.000]`` or ``[G92:...]`` -> offset per axis."""
    return _vector(feedback.text, feedback.key)


# --- what we send ----------------------------------------------------------------------------------

_MAX_DEG = 1.0e6  # keeps every formatted number short and finite


def _fixed(value: float, decimals: int, what: str) -> str:
    if not math.isfinite(value) or abs(value) >= _MAX_DEG:
        raise ProtocolError(f"{what} must be a finite number below {_MAX_DEG:g}; got {value!r}")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if float(text) == 0.0 else text  # never send "-0.000"


def gcode_absolute() -> str:
    """Absolute distance mode."""
    return "G90"


def gcode_move(x_deg: float, feed_deg_per_min: float) -> str:
    """Linear move of X to ``x_deg`` (work coordinates, degrees) at ``feed_deg_per_min``."""
    if not math.isfinite(feed_deg_per_min) or feed_deg_per_min <= 0:
        raise ProtocolError(f"feed rate must be a positive number of degrees per minute; got {feed_deg_per_min!r}")
    return f"G1 X{_fixed(x_deg, 3, 'target angle')} F{_fixed(feed_deg_per_min, 1, 'feed rate')}"


def gcode_set_work_x(x_deg: float = 0.0) -> str:
    """Make the current position read ``x_deg`` in work coordinates (G54), persistently."""
    return f"G10 L20 P1 X{_fixed(x_deg, 3, 'work position')}"


def setting_line(number: int, value: float) -> str:
    """``$number=value`` for writing a setting; integers without decimals, others with three."""
    if not 0 <= number <= 255:
        raise ProtocolError(f"GRBL setting numbers are 0..255; got {number}")
    if not math.isfinite(value):
        raise ProtocolError(f"${number} must be finite; got {value!r}")
    text = str(int(value)) if float(value).is_integer() else _fixed(value, 3, f"${number}")
    return f"${number}={text}"


def encode_line(text: str) -> bytes:
    """A command line as bytes with its newline; refuses anything GRBL would mangle."""
    if len(text) > LINE_MAX_CHARS:
        raise ProtocolError(f"GRBL lines are at most {LINE_MAX_CHARS} characters; {text[:30]!r}… has {len(text)}")
    if any(c in text for c in "?!~\x18\r\n") or not text.isascii() or not text.isprintable():
        raise ProtocolError(f"a GRBL line must be printable ASCII without real-time characters: {text[:40]!r}")
    return text.encode("ascii") + b"\n"
