"""Frame block format of the VIVID-class scanner: a 128-byte little-endian header + payload.

Pure codec shared by the driver (decode) and the emulator (encode). The layout, byte by
byte, is in docs/scanner-protocol.md §5. Range samples: ``mm = offset_mm + scale_mm * count``
with count == missing_value (0) meaning no return.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

from drivers.errors import ProtocolError

MAGIC = b"VVFR"
VERSION = 1
HEADER_SIZE = 128
MAX_DIMENSION = 4096
# Largest payload accepted; checked against the header before any buffer is made.
MAX_PAYLOAD = 2 * 1024 * 1024 - HEADER_SIZE
DEFAULT_SCALE_MM = 1.0 / 64.0
MISSING_COUNT = 0
# The range window starts this far in front of the focus distance (mm); see docs.
RANGE_WINDOW_BEFORE_FOCUS_MM = 512

SETTING_NAMES = ("laser_power_pct", "focus_mm", "fov_deg", "exposure_ms", "gain_db")
# Accepted range of each setting (inclusive), as the device enforces it (-222 outside).
SETTING_LIMITS: dict[str, tuple[float, float]] = {
    "laser_power_pct": (0.0, 100.0),
    "focus_mm": (600.0, 2500.0),
    "fov_deg": (5.0, 60.0),
    "exposure_ms": (0.1, 1000.0),
    "gain_db": (0.0, 48.0),
}
# Values after power-up and *RST.
DEFAULT_SETTINGS: dict[str, float] = {
    "laser_power_pct": 60.0, "focus_mm": 1000.0, "fov_deg": 24.0, "exposure_ms": 8.0, "gain_db": 0.0,
}
# SCPI header (long form) of each setting; the query is the header followed by '?'.
SETTING_COMMANDS: dict[str, str] = {
    "laser_power_pct": "SOURce:LASer:POWer",
    "focus_mm": "SENSe:FOCus",
    "fov_deg": "SENSe:FOV",
    "exposure_ms": "SENSe:EXPosure",
    "gain_db": "SENSe:GAIN",
}


def range_offset_mm(focus_mm: float) -> float:
    """Start of the 1024 mm range window for a focus distance: a whole number of mm, >= 0."""
    return float(max(0, int(focus_mm) - RANGE_WINDOW_BEFORE_FOCUS_MM))

# magic, version, header_size, kind, sample_type, flags, width, height, sequence,
# missing_value, reserved, scale_mm, offset_mm, trigger_us, complete_us, 5 settings,
# payload_length, payload_crc32, reserved[20]; header_crc32 follows at offset 124.
_LAYOUT = struct.Struct("<4sHHBBHHHIHHddQQdddddII20x")
_CRC = struct.Struct("<I")
assert _LAYOUT.size + _CRC.size == HEADER_SIZE


class FrameKind(IntEnum):
    RANGE = 1
    RGB = 2


class SampleType(IntEnum):
    U16 = 1  # little-endian uint16 range counts, row-major
    U8X3 = 2  # interleaved R, G, B bytes, row-major

    @property
    def bytes_per_sample(self) -> int:
        return 2 if self is SampleType.U16 else 3


KIND_SAMPLE = {FrameKind.RANGE: SampleType.U16, FrameKind.RGB: SampleType.U8X3}


@dataclass(frozen=True)
class FrameHeader:
    """Decoded frame header. Times are device-clock microseconds; settings in their units."""

    kind: FrameKind
    sample_type: SampleType
    width: int
    height: int
    sequence: int
    missing_value: int
    scale_mm: float
    offset_mm: float
    trigger_us: int
    complete_us: int
    settings: tuple[float, float, float, float, float]  # in SETTING_NAMES order
    payload_length: int
    payload_crc32: int

    def settings_dict(self) -> dict[str, float]:
        return dict(zip(SETTING_NAMES, self.settings, strict=True))


def expected_payload_length(sample_type: SampleType, width: int, height: int) -> int:
    return width * height * sample_type.bytes_per_sample


def encode_header(h: FrameHeader) -> bytes:
    """The 128 header bytes, header CRC included."""
    body = _LAYOUT.pack(MAGIC, VERSION, HEADER_SIZE, int(h.kind), int(h.sample_type), 0, h.width, h.height,
                        h.sequence, h.missing_value, 0, h.scale_mm, h.offset_mm, h.trigger_us, h.complete_us,
                        *h.settings, h.payload_length, h.payload_crc32)
    return body + _CRC.pack(zlib.crc32(body))


def decode_header(data: bytes | bytearray | memoryview) -> FrameHeader:
    """Decode and check a frame header; raises ProtocolError on anything inconsistent.

    Checks magic, version, header CRC, kind/sample type, dimension caps and that the
    payload length matches the dimensions, so the caller can allocate safely.
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"frame block too short for its header: {len(data)} of {HEADER_SIZE} bytes")
    (magic, version, header_size, kind, sample, _flags, width, height, sequence, missing, _res,
     scale, offset, t_trig, t_done, p0, p1, p2, p3, p4, plen, pcrc) = _LAYOUT.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError(f"frame block has bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise ProtocolError(f"frame format version {version} is not supported (this driver reads {VERSION}); "
                            "update the driver or the scanner firmware")
    if header_size != HEADER_SIZE:
        raise ProtocolError(f"frame header size {header_size} is not {HEADER_SIZE}")
    (hcrc,) = _CRC.unpack_from(data, _LAYOUT.size)
    if zlib.crc32(memoryview(data)[:_LAYOUT.size]) != hcrc:
        raise ProtocolError("frame header CRC mismatch: the header was corrupted in transit")
    try:
        fkind, stype = FrameKind(kind), SampleType(sample)
    except ValueError as exc:
        raise ProtocolError(f"frame header has unknown kind {kind} or sample type {sample}") from exc
    if KIND_SAMPLE[fkind] is not stype:
        raise ProtocolError(f"{fkind.name} frame with sample type {stype.name}")
    if not (1 <= width <= MAX_DIMENSION and 1 <= height <= MAX_DIMENSION):
        raise ProtocolError(f"frame dimensions {width}x{height} outside 1..{MAX_DIMENSION}")
    need = expected_payload_length(stype, width, height)
    if plen != need or plen > MAX_PAYLOAD:
        raise ProtocolError(f"frame payload length {plen} does not match {width}x{height} {stype.name} "
                            f"({need} bytes, limit {MAX_PAYLOAD})")
    values = (scale, offset, p0, p1, p2, p3, p4)
    if any(v != v or v in (float("inf"), float("-inf")) for v in values):
        raise ProtocolError("frame header holds a non-finite scale, offset or setting")
    if fkind is FrameKind.RANGE and not scale > 0:
        raise ProtocolError(f"range frame scale_mm {scale} must be positive")
    if t_done < t_trig:
        raise ProtocolError(f"frame completed ({t_done} us) before it was triggered ({t_trig} us)")
    return FrameHeader(fkind, stype, width, height, sequence, missing, scale, offset, t_trig, t_done,
                       (p0, p1, p2, p3, p4), plen, pcrc)


def encode_frame(h: FrameHeader, payload: bytes | bytearray | memoryview) -> bytes:
    """Header + payload; ``h.payload_length`` and ``h.payload_crc32`` are filled in here."""
    full = FrameHeader(h.kind, h.sample_type, h.width, h.height, h.sequence, h.missing_value, h.scale_mm,
                       h.offset_mm, h.trigger_us, h.complete_us, h.settings, len(payload), zlib.crc32(payload))
    return encode_header(full) + bytes(payload)


def decode_frame(block: bytes | bytearray | memoryview) -> tuple[FrameHeader, memoryview]:
    """Split a frame block into its checked header and payload view (payload CRC verified)."""
    view = memoryview(block)
    h = decode_header(view)
    payload = view[HEADER_SIZE:]
    if len(payload) != h.payload_length:
        raise ProtocolError(f"frame payload is {len(payload)} bytes, header says {h.payload_length}")
    if zlib.crc32(payload) != h.payload_crc32:
        raise ProtocolError(f"{h.kind.name} frame {h.sequence}: payload CRC32 mismatch; the data was corrupted")
    return h, payload
