"""SCPI / IEEE 488.2 message helpers: command formatting, reply parsing, definite-length blocks.

Pure functions, no I/O. Every parser raises ProtocolError (never anything else) on bad bytes,
and block parsing checks the claimed length against MAX_BLOCK_SIZE before anything is allocated.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from drivers.errors import ProtocolError

# Largest definite-length block accepted (data bytes). A frame block is ~480 kB.
MAX_BLOCK_SIZE = 2 * 1024 * 1024
# Largest text reply accepted.
MAX_TEXT_REPLY = 4096
TERMINATOR = b"\n"

_HEADER_RE = re.compile(r"^(\*[A-Za-z]+\??|:?[A-Za-z][A-Za-z0-9]*(:[A-Za-z][A-Za-z0-9]*)*\??)$")


def format_number(value: float) -> str:
    """An NR3-style decimal that round-trips a float exactly (repr is shortest-exact)."""
    if not math.isfinite(value):
        raise ValueError(f"cannot send non-finite number {value!r}")
    return repr(float(value))


def format_command(header: str, *args: float | int | str) -> bytes:
    """One program message unit, newline-terminated: ``HEADER arg,arg\\n``.

    Numbers are written so the device reads back exactly the same float.
    """
    if not _HEADER_RE.match(header):
        raise ValueError(f"not a SCPI header: {header!r}")
    parts: list[str] = []
    for a in args:
        if isinstance(a, bool) or not isinstance(a, int | float | str):
            raise ValueError(f"unsupported SCPI argument {a!r}")
        if isinstance(a, str):
            if not re.fullmatch(r"[A-Za-z0-9_.+-]+", a):
                raise ValueError(f"SCPI character argument must be a plain word, got {a!r}")
            parts.append(a)
        elif isinstance(a, int):
            parts.append(str(a))
        else:
            parts.append(format_number(a))
    text = header if not parts else f"{header} {','.join(parts)}"
    return text.encode("ascii") + TERMINATOR


def decode_text(reply: bytes | bytearray | memoryview) -> str:
    """A response message as text, its trailing newline (if any) removed."""
    if len(reply) > MAX_TEXT_REPLY:
        raise ProtocolError(f"text reply of {len(reply)} bytes is longer than {MAX_TEXT_REPLY}")
    raw = bytes(reply)
    if raw.endswith(b"\n"):
        raw = raw[:-1]
    if raw.endswith(b"\r"):  # some devices end replies with CR LF
        raw = raw[:-1]
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"reply is not ASCII text: {raw[:40]!r}") from exc
    if any(c in text for c in "\r\n\x00"):
        raise ProtocolError(f"reply has control characters inside it: {raw[:40]!r}")
    return text


def parse_float(reply: bytes | bytearray | memoryview) -> float:
    """An NR1/NR2/NR3 numeric reply as a finite float."""
    text = decode_text(reply).strip()
    if not re.fullmatch(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d{1,3})?", text):
        raise ProtocolError(f"expected a number, got {text[:40]!r}")
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(f"number out of range: {text[:40]!r}")
    return value


def parse_int(reply: bytes | bytearray | memoryview) -> int:
    """An NR1 integer reply."""
    text = decode_text(reply).strip()
    if not re.fullmatch(r"[+-]?\d{1,12}", text):
        raise ProtocolError(f"expected an integer, got {text[:40]!r}")
    return int(text)


def parse_bool(reply: bytes | bytearray | memoryview) -> bool:
    """A boolean reply: 0 or 1."""
    value = parse_int(reply)
    if value not in (0, 1):
        raise ProtocolError(f"expected 0 or 1, got {value}")
    return value == 1


@dataclass(frozen=True)
class ScpiError:
    """One entry of the SCPI error queue (``SYST:ERR?``): code 0 means no error."""

    code: int
    message: str

    def __str__(self) -> str:
        return f'{self.code},"{self.message}"'


_ERROR_RE = re.compile(r'^\s*([+-]?\d{1,6})\s*,\s*"((?:[^"]|"")*)"\s*$')


def parse_error(reply: bytes | bytearray | memoryview) -> ScpiError:
    """Parse a ``SYST:ERR?`` reply such as ``-113,"Undefined header"``."""
    text = decode_text(reply)
    m = _ERROR_RE.match(text)
    if not m:
        raise ProtocolError(f"malformed SYST:ERR? reply {text[:60]!r}; expected <code>,\"<text>\"")
    return ScpiError(int(m.group(1)), m.group(2).replace('""', '"'))


def parse_identity(reply: bytes | bytearray | memoryview) -> tuple[str, str, str, str]:
    """Split a ``*IDN?`` reply into (manufacturer, model, serial, firmware)."""
    fields = [f.strip() for f in decode_text(reply).split(",")]
    if len(fields) != 4 or not all(fields[:2]):
        raise ProtocolError(f"malformed *IDN? reply {decode_text(reply)[:80]!r}; expected 4 comma-separated fields")
    return fields[0], fields[1], fields[2], fields[3]


@dataclass(frozen=True)
class BlockHeader:
    """The ``#<n><len>`` prefix of a definite-length block: data starts at ``start``."""

    start: int
    length: int

    @property
    def end(self) -> int:
        return self.start + self.length


def parse_block_header(data: bytes | bytearray | memoryview,
                       max_length: int = MAX_BLOCK_SIZE) -> BlockHeader | None:
    """Parse the prefix of a definite-length arbitrary block (IEEE 488.2 §8.7.9).

    Returns None while fewer bytes than the prefix needs are available (streaming readers
    call again with more). The indefinite form ``#0`` is rejected: its end cannot be found
    inside binary data. A length above ``max_length`` is rejected before any allocation.
    """
    if len(data) < 2:
        if len(data) == 1 and data[0] != 0x23:
            raise ProtocolError(f"expected a block starting with '#', got {bytes(data[:1])!r}")
        return None
    if data[0] != 0x23:  # '#'
        raise ProtocolError(f"expected a block starting with '#', got {bytes(data[:8])!r}")
    nd = data[1] - 0x30
    if nd == 0:
        raise ProtocolError("indefinite-length block (#0) is not supported; the device must send #<n><len>")
    if not 1 <= nd <= 9:
        raise ProtocolError(f"bad block header: digit count {bytes(data[1:2])!r} is not 1-9")
    if len(data) < 2 + nd:
        return None
    digits = bytes(data[2:2 + nd])
    if not digits.isdigit():
        raise ProtocolError(f"bad block header: length {digits!r} is not decimal digits")
    length = int(digits)
    if length > max_length:
        raise ProtocolError(f"block claims {length} bytes, more than the {max_length}-byte limit; "
                            "the device or the link is faulty")
    return BlockHeader(2 + nd, length)


def encode_block(payload: bytes | bytearray | memoryview) -> bytes:
    """``#<n><len><payload>`` (no terminator)."""
    digits = str(len(payload))
    if len(digits) > 9:
        raise ValueError("block too large for a definite-length header")
    return b"".join((b"#", str(len(digits)).encode(), digits.encode(), payload))


def block_data(message: bytes | bytearray | memoryview, max_length: int = MAX_BLOCK_SIZE) -> memoryview:
    """The data bytes of a complete response message holding one block (+ optional newline)."""
    view = memoryview(message)
    head = parse_block_header(view, max_length)
    if head is None:
        raise ProtocolError(f"block reply truncated inside its header ({len(view)} bytes)")
    if len(view) < head.end:
        raise ProtocolError(f"block reply truncated: header says {head.length} bytes, got {len(view) - head.start}")
    rest = bytes(view[head.end:])
    if rest not in (b"", b"\n"):
        raise ProtocolError(f"{len(rest)} unexpected bytes after the block: {rest[:16]!r}")
    return view[head.start:head.end]
