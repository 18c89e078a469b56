"""Golden bytes of SCPI messages, IEEE 488.2 blocks and the frame header, written by hand from
docs/scanner-protocol.md (not from the code's output), then a raw-socket exchange with the
TCP emulator byte for byte."""

from __future__ import annotations

import socket
import struct
import zlib
from collections.abc import Iterator

import numpy as np
import pytest

from drivers import scanner_protocol as sp
from drivers import scpi
from drivers.errors import ProtocolError
from drivers.scanner import RangeFrame, ScanSettings
from simulator.scanner_device import ScannerDevice
from simulator.tcp_server import serve_tcp
from tests.scanner_scenes import SphereWallScene


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


# ---- SCPI -----------------------------------------------------------------------------------

def test_command_formatting() -> None:
    assert scpi.format_command("SENS:FOC", 1000.0) == b"SENS:FOC 1000.0\n"
    assert scpi.format_command("SOUR:LAS:POW", 0.1) == b"SOUR:LAS:POW 0.1\n"
    assert scpi.format_command("*IDN?") == b"*IDN?\n"
    assert scpi.format_command("SENS:GAIN", "MAX") == b"SENS:GAIN MAX\n"
    with pytest.raises(ValueError):
        scpi.format_command("SENS:FOC;*RST")


def test_reply_parsing() -> None:
    assert scpi.parse_error(b'-113,"Undefined header"\n') == scpi.ScpiError(-113, "Undefined header")
    assert scpi.parse_error(b'0,"No error"') == scpi.ScpiError(0, "No error")
    assert scpi.parse_error(b'-100,"say ""hi"""\n').message == 'say "hi"'
    assert scpi.parse_float(b"+1.25E+03\n") == 1250.0
    assert scpi.parse_int(b"-7") == -7
    assert scpi.parse_identity(b"FACESCAN,VIVID-E1,VV000001,1.0.0\n") == ("FACESCAN", "VIVID-E1", "VV000001", "1.0.0")
    for bad_error in (b"113 Undefined", b'-113,"open', b"-113,Undefined"):
        with pytest.raises(ProtocolError):
            scpi.parse_error(bad_error)
    for bad_number in (b"nan", b"1e999", b"1,0", b""):
        with pytest.raises(ProtocolError):
            scpi.parse_float(bad_number)


def test_definite_length_blocks() -> None:
    assert scpi.encode_block(b"HELLO") == b"#15HELLO"
    assert bytes(scpi.block_data(b"#15HELLO\n")) == b"HELLO"
    assert bytes(scpi.block_data(b"#210" + b"\n" * 10)) == b"\n" * 10  # newlines inside are data
    assert scpi.parse_block_header(b"#3") is None  # needs more bytes
    assert scpi.parse_block_header(b"#3123") == scpi.BlockHeader(5, 123)
    for bad, why in ((b"#0HELLO\n", "indefinite"), (b"#A", "digit count"), (b"#3abc", "decimal"),
                     (b"#9999999999", "limit"), (b"HELLO", "'#'"), (b"#15HEL", "truncated"),
                     (b"#15HELLOX", "unexpected")):
        with pytest.raises(ProtocolError, match=why):
            scpi.block_data(bad)


# ---- frame header -----------------------------------------------------------------------------

def golden_range_block() -> tuple[bytes, bytes]:
    """A 2x1 range frame, counts [1, 65535], every field by hand at its documented offset."""
    payload = hx("01 00 FF FF")
    head = bytearray()
    head += b"VVFR" + hx("01 00") + hx("80 00")          # 0 magic, 4 version 1, 6 header size 128
    head += hx("01") + hx("01") + hx("00 00")            # 8 kind range, 9 sample u16, 10 flags
    head += hx("02 00") + hx("01 00")                    # 12 width 2, 14 height 1
    head += hx("07 00 00 00") + hx("00 00") + hx("00 00")  # 16 sequence 7, 20 missing 0, 22 reserved
    head += hx("00 00 00 00 00 00 90 3F")                # 24 scale_mm 1/64
    head += hx("00 00 00 00 00 80 7E 40")                # 32 offset_mm 488.0
    head += hx("40 42 0F 00 00 00 00 00")                # 40 trigger_us 1 000 000
    head += hx("00 6A 18 00 00 00 00 00")                # 48 complete_us 1 600 000
    head += hx("00 00 00 00 00 00 4E 40")                # 56 laser_power_pct 60.0
    head += hx("00 00 00 00 00 40 8F 40")                # 64 focus_mm 1000.0
    head += hx("00 00 00 00 00 00 38 40")                # 72 fov_deg 24.0
    head += hx("00 00 00 00 00 00 20 40")                # 80 exposure_ms 8.0
    head += hx("00 00 00 00 00 00 00 00")                # 88 gain_db 0.0
    head += hx("04 00 00 00")                            # 96 payload length 4
    head += struct.pack("<I", zlib.crc32(payload))       # 100 payload CRC-32
    head += bytes(20)                                    # 104 reserved
    assert len(head) == 124
    head += struct.pack("<I", zlib.crc32(head))          # 124 header CRC-32 of bytes 0..123
    return bytes(head), payload


def test_crc_is_crc32_iso_hdlc() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the check value of the CRC the doc names


def test_frame_header_encode_and_decode() -> None:
    head_bytes, payload = golden_range_block()
    h = sp.FrameHeader(sp.FrameKind.RANGE, sp.SampleType.U16, 2, 1, 7, 0, 1 / 64, 488.0, 1_000_000, 1_600_000,
                       (60.0, 1000.0, 24.0, 8.0, 0.0), 0, 0)
    assert sp.encode_frame(h, payload) == head_bytes + payload
    got, data = sp.decode_frame(head_bytes + payload)
    assert (got.width, got.height, got.sequence, got.offset_mm, got.payload_length) == (2, 1, 7, 488.0, 4)
    assert got.settings_dict()["focus_mm"] == 1000.0
    frame = RangeFrame(np.frombuffer(data, "<u2").reshape(1, 2).astype(np.uint16), got.scale_mm, got.offset_mm,
                       got.missing_value, got.sequence, got.trigger_us, got.complete_us,
                       ScanSettings.from_mapping(got.settings_dict()))
    assert frame.mm().tolist() == [[488.015625, 1511.984375]]


@pytest.mark.parametrize("offset, value, why", [
    (0, b"XXFR", "magic"), (4, hx("02 00"), "version"), (12, hx("03 00"), "CRC"),
    (100, hx("00 00 00 00"), "CRC"),
])
def test_frame_header_rejects(offset: int, value: bytes, why: str) -> None:
    head, payload = golden_range_block()
    bad = bytearray(head + payload)
    bad[offset:offset + len(value)] = value
    with pytest.raises(ProtocolError, match=why):
        sp.decode_frame(bad)


def test_frame_header_size_caps_checked_before_use() -> None:
    head, _ = golden_range_block()
    huge = bytearray(head)
    huge[12:16] = hx("FF FF FF FF")  # 65535 x 65535
    huge[96:100] = hx("FE FF FF FF")
    huge[124:128] = struct.pack("<I", zlib.crc32(huge[:124]))
    with pytest.raises(ProtocolError, match="dimensions"):
        sp.decode_header(huge)


# ---- a raw exchange with the TCP emulator -----------------------------------------------------

@pytest.fixture
def raw() -> Iterator[socket.socket]:
    server = serve_tcp(ScannerDevice(SphereWallScene(), serial="VV000001"))
    sock = socket.create_connection(server.address, timeout=5)
    yield sock
    sock.close()
    server.shutdown()


def ask(sock: socket.socket, message: bytes, reply_len: int | None = None) -> bytes:
    sock.sendall(message)
    data = b""
    while not data.endswith(b"\n") or (reply_len is not None and len(data) < reply_len):
        chunk = sock.recv(1 << 20)
        assert chunk, "emulator closed the connection"
        data += chunk
    return data


def test_tcp_exchange_bytes(raw: socket.socket) -> None:
    assert ask(raw, b"*IDN?\n") == b"FACESCAN,VIVID-E1,VV000001,1.0.0\n"
    assert ask(raw, b"sens:foc?\n") == b"1000.0\n"
    raw.sendall(b"SENS:FOC 5000\n")
    assert ask(raw, b"SYST:ERR?\n") == b'-222,"Data out of range; focus_mm must be 600..2500, got 5000"\n'
    raw.sendall(b"FOO:BAR?\n")
    assert ask(raw, b"SYST:ERR?\n") == b'-113,"Undefined header; FOO:BAR?"\n'
    assert ask(raw, b"SYST:ERR?\n") == b'0,"No error"\n'
    raw.sendall(b"SENSE:FOCUS 900;EXP 10\n")  # long form, then a header relative to SENSe:
    assert ask(raw, b"SENS:FOC?;EXP?;:SOUR:LAS:POW?\n") == b"900.0;10.0;60.0\n"
    assert ask(raw, b"STAT:SCAN?\n") == b"IDLE,0\n"
    assert ask(raw, b"INIT:SCAN;*OPC?\n") == b"1\n"
    assert ask(raw, b"STAT:SCAN?\n") == b"READY,1\n"
    block = ask(raw, b"FETC:RANG?\n", 7 + 80128 + 1)
    assert block[:7] == b"#580128" and len(block) == 7 + 80128 + 1 and block[-1:] == b"\n"
    assert block[7:11] == b"VVFR"
    assert ask(raw, b"FETC:RGB?\n", 8 + 480128 + 1)[:12] == b"#6480128VVFR"
    assert ask(raw, b"*ESR?\n") == b"48\n"  # CME 32 (the -113) + EXE 16 (the -222); reading clears it
    assert ask(raw, b"*ESR?\n") == b"0\n"
