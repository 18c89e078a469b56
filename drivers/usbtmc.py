"""USBTMC 1.0 wire codec: bulk message headers and class-specific control requests.

Pure functions, no I/O; shared by the pyusb link (drivers.usbtmc_link) and the device
emulator (simulator.usb_backend). Byte layouts are in docs/scanner-protocol.md §2.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from drivers.errors import ProtocolError

HEADER_SIZE = 12
# The largest TransferSize this project sends or accepts in one bulk message (header excluded).
MAX_TRANSFER_SIZE = 4 * 1024 * 1024

USBTMC_INTERFACE_CLASS = 0xFE
USBTMC_INTERFACE_SUBCLASS = 0x03
USBTMC_PROTOCOL_PLAIN = 0x00
USBTMC_PROTOCOL_USB488 = 0x01

# bmRequestType of the class requests (USBTMC 1.0 Table 15): IN, class, endpoint / interface.
REQUEST_TYPE_ENDPOINT_IN = 0xA2
REQUEST_TYPE_INTERFACE_IN = 0xA1


class MsgId(IntEnum):
    """MsgID of a bulk message (USBTMC 1.0 Table 2)."""

    DEV_DEP_MSG_OUT = 1
    REQUEST_DEV_DEP_MSG_IN = 2
    DEV_DEP_MSG_IN = 2  # same value, Bulk-IN direction
    VENDOR_SPECIFIC_OUT = 126
    REQUEST_VENDOR_SPECIFIC_IN = 127


class Request(IntEnum):
    """bRequest of the USBTMC class control requests (USBTMC 1.0 Table 15)."""

    INITIATE_ABORT_BULK_OUT = 1
    CHECK_ABORT_BULK_OUT_STATUS = 2
    INITIATE_ABORT_BULK_IN = 3
    CHECK_ABORT_BULK_IN_STATUS = 4
    INITIATE_CLEAR = 5
    CHECK_CLEAR_STATUS = 6
    GET_CAPABILITIES = 7
    INDICATOR_PULSE = 64


class Status(IntEnum):
    """USBTMC_status values returned by the class requests (USBTMC 1.0 Table 16)."""

    SUCCESS = 0x01
    PENDING = 0x02
    FAILED = 0x80
    TRANSFER_NOT_IN_PROGRESS = 0x81
    SPLIT_NOT_IN_PROGRESS = 0x82
    SPLIT_IN_PROGRESS = 0x83


# wLength of each request's data stage.
REPLY_LENGTH = {
    Request.INITIATE_ABORT_BULK_OUT: 2,
    Request.CHECK_ABORT_BULK_OUT_STATUS: 8,
    Request.INITIATE_ABORT_BULK_IN: 2,
    Request.CHECK_ABORT_BULK_IN_STATUS: 8,
    Request.INITIATE_CLEAR: 1,
    Request.CHECK_CLEAR_STATUS: 2,
    Request.GET_CAPABILITIES: 0x18,
}

ATTR_EOM = 0x01  # DEV_DEP_MSG_OUT / DEV_DEP_MSG_IN: last transfer of the message
ATTR_TERM_CHAR = 0x02  # REQUEST_DEV_DEP_MSG_IN: end the transfer at TermChar

_HEADER = struct.Struct("<BBBxIBBxx")


def next_btag(btag: int) -> int:
    """The bTag after ``btag``: 1..255, wrapping to 1 (0 is never used)."""
    return 1 if btag >= 255 else btag + 1


def padded_length(n: int) -> int:
    """Length of a bulk transfer of ``n`` bytes after the header once padded to 4 bytes."""
    return HEADER_SIZE + ((n + 3) & ~3)


def _check_btag(btag: int) -> None:
    if not 1 <= btag <= 255:
        raise ValueError(f"bTag must be 1..255, got {btag}")


def encode_dev_dep_msg_out(btag: int, payload: bytes, eom: bool = True) -> bytes:
    """A complete DEV_DEP_MSG_OUT transfer: header, payload, zero padding to 4 bytes."""
    _check_btag(btag)
    if len(payload) > MAX_TRANSFER_SIZE:
        raise ValueError(f"message of {len(payload)} bytes exceeds {MAX_TRANSFER_SIZE}")
    head = _HEADER.pack(MsgId.DEV_DEP_MSG_OUT, btag, btag ^ 0xFF, len(payload), ATTR_EOM if eom else 0, 0)
    return head + payload + b"\x00" * (-len(payload) % 4)


def encode_request_dev_dep_msg_in(btag: int, transfer_size: int, term_char: int | None = None) -> bytes:
    """A REQUEST_DEV_DEP_MSG_IN transfer asking for at most ``transfer_size`` bytes."""
    _check_btag(btag)
    if not 0 < transfer_size <= 0xFFFFFFFF:
        raise ValueError(f"TransferSize must be 1..2**32-1, got {transfer_size}")
    attrs = 0 if term_char is None else ATTR_TERM_CHAR
    return _HEADER.pack(MsgId.REQUEST_DEV_DEP_MSG_IN, btag, btag ^ 0xFF, transfer_size, attrs,
                        term_char or 0)


def encode_dev_dep_msg_in(btag: int, payload: bytes | memoryview, eom: bool) -> bytes:
    """A complete DEV_DEP_MSG_IN transfer as the device sends it (header, data, padding)."""
    _check_btag(btag)
    head = _HEADER.pack(MsgId.DEV_DEP_MSG_IN, btag, btag ^ 0xFF, len(payload), ATTR_EOM if eom else 0, 0)
    return b"".join((head, payload, b"\x00" * (-len(payload) % 4)))


@dataclass(frozen=True)
class BulkHeader:
    """A decoded 12-byte bulk header.

    ``attributes`` is bmTransferAttributes; ``term_char`` is byte 9 (only meaningful in
    REQUEST_DEV_DEP_MSG_IN with ATTR_TERM_CHAR set).
    """

    msg_id: int
    btag: int
    transfer_size: int
    attributes: int
    term_char: int

    @property
    def eom(self) -> bool:
        return bool(self.attributes & ATTR_EOM)

    @property
    def term_char_enabled(self) -> bool:
        return bool(self.attributes & ATTR_TERM_CHAR)


def decode_header(data: bytes | bytearray | memoryview) -> BulkHeader:
    """Decode and check the first 12 bytes of a bulk transfer.

    Raises ProtocolError on a short header, a bTag/~bTag mismatch, bTag 0, an unknown
    MsgID or a TransferSize above MAX_TRANSFER_SIZE.
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"USBTMC header too short: {len(data)} of {HEADER_SIZE} bytes")
    msg_id, btag, inv, size, attrs, term = _HEADER.unpack_from(data, 0)
    if btag ^ 0xFF != inv:
        raise ProtocolError(f"USBTMC header corrupt: bTag {btag:#04x} and ~bTag {inv:#04x} do not match")
    if btag == 0:
        raise ProtocolError("USBTMC header has bTag 0, which the spec forbids")
    if msg_id not in (MsgId.DEV_DEP_MSG_OUT, MsgId.REQUEST_DEV_DEP_MSG_IN,
                      MsgId.VENDOR_SPECIFIC_OUT, MsgId.REQUEST_VENDOR_SPECIFIC_IN):
        raise ProtocolError(f"USBTMC header has unknown MsgID {msg_id}")
    if size > MAX_TRANSFER_SIZE:
        raise ProtocolError(f"USBTMC TransferSize {size} exceeds the {MAX_TRANSFER_SIZE}-byte limit")
    return BulkHeader(msg_id, btag, size, attrs, term)


# ---- control-request replies -------------------------------------------------------------

@dataclass(frozen=True)
class AbortReply:
    """Reply of INITIATE_ABORT_BULK_OUT/IN: status and the bTag being aborted."""

    status: int
    btag: int


@dataclass(frozen=True)
class CheckAbortReply:
    """Reply of CHECK_ABORT_BULK_OUT/IN_STATUS.

    ``fifo_has_data`` (bmAbortBulkIn bit 0, IN only) asks the host to read Bulk-IN again;
    ``nbytes`` is NBYTES_RXD (OUT) or NBYTES_TXD (IN).
    """

    status: int
    fifo_has_data: bool
    nbytes: int


@dataclass(frozen=True)
class ClearStatusReply:
    """Reply of CHECK_CLEAR_STATUS: status and bmClear bit 0 (host must read Bulk-IN)."""

    status: int
    fifo_has_data: bool


@dataclass(frozen=True)
class Capabilities:
    """Reply of GET_CAPABILITIES (USBTMC 1.0 Table 37, USB488 Table 8)."""

    status: int
    bcd_usbtmc: int
    indicator_pulse: bool
    talk_only: bool
    listen_only: bool
    term_char: bool
    bcd_usb488: int
    usb488_caps: int
    usb488_dev_caps: int


def _need(data: bytes | bytearray | memoryview, n: int, what: str) -> None:
    if len(data) < n:
        raise ProtocolError(f"{what} reply too short: {len(data)} of {n} bytes")


def decode_abort_reply(data: bytes | bytearray | memoryview) -> AbortReply:
    _need(data, 2, "INITIATE_ABORT")
    return AbortReply(data[0], data[1])


def encode_abort_reply(status: int, btag: int) -> bytes:
    return bytes((status, btag))


def decode_check_abort_reply(data: bytes | bytearray | memoryview) -> CheckAbortReply:
    _need(data, 8, "CHECK_ABORT_STATUS")
    status, flags, nbytes = struct.unpack_from("<BBxxI", data, 0)
    return CheckAbortReply(status, bool(flags & 1), nbytes)


def encode_check_abort_reply(status: int, fifo_has_data: bool, nbytes: int) -> bytes:
    return struct.pack("<BBxxI", status, 1 if fifo_has_data else 0, nbytes)


def decode_clear_reply(data: bytes | bytearray | memoryview) -> int:
    _need(data, 1, "INITIATE_CLEAR")
    return int(data[0])


def decode_check_clear_reply(data: bytes | bytearray | memoryview) -> ClearStatusReply:
    _need(data, 2, "CHECK_CLEAR_STATUS")
    return ClearStatusReply(data[0], bool(data[1] & 1))


def encode_capabilities(caps: Capabilities) -> bytes:
    intf = (4 if caps.indicator_pulse else 0) | (2 if caps.talk_only else 0) | (1 if caps.listen_only else 0)
    dev = 1 if caps.term_char else 0
    return struct.pack("<BxHBB6xHBB8x", caps.status, caps.bcd_usbtmc, intf, dev,
                       caps.bcd_usb488, caps.usb488_caps, caps.usb488_dev_caps)


def decode_capabilities(data: bytes | bytearray | memoryview) -> Capabilities:
    _need(data, 0x18, "GET_CAPABILITIES")
    status, bcd, intf, dev, bcd488, c488, d488 = struct.unpack_from("<BxHBB6xHBB8x", data, 0)
    return Capabilities(status, bcd, bool(intf & 4), bool(intf & 2), bool(intf & 1), bool(dev & 1),
                        bcd488, c488, d488)
