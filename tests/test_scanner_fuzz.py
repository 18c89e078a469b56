"""Property-based fuzzing of every scanner parser: SCPI replies, definite-length blocks,
USBTMC headers and control replies, frame headers, the TCP and USBTMC links' stream
readers and the emulator's SCPI parser. Only typed DeviceError subclasses may escape, and a
header claiming a huge block must be refused without allocating it."""

from __future__ import annotations

import array
import contextlib
import socket
import struct
import tracemalloc
import zlib
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import scanner_protocol as sp
from drivers import scpi, usbtmc
from drivers.errors import DeviceError, ProtocolError
from drivers.scanner import Scanner
from drivers.tcp_link import TcpLink
from simulator.scanner_device import ScannerDevice
from simulator.usb_backend import EmulatedUsbBackend
from tests.scanner_scenes import SphereWallScene
from tests.test_scanner_golden import golden_range_block

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

SCPI_ALPHABET = st.sampled_from(list(b"*:;?,. #\"-+0123456789eEABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz")
                                + [0x0A, 0x00, 0xFF, 0x0D])
scpi_like = st.lists(SCPI_ALPHABET, max_size=80).map(bytes)
any_bytes = st.one_of(st.binary(max_size=120), scpi_like)


def only_device_errors(fn: Callable[[], object]) -> None:
    with contextlib.suppress(DeviceError):
        fn()


@FUZZ
@given(any_bytes)
def test_reply_parsers(data: bytes) -> None:
    for parse in (scpi.parse_error, scpi.parse_float, scpi.parse_int, scpi.parse_bool, scpi.parse_identity,
                  scpi.decode_text):
        only_device_errors(lambda p=parse: p(data))  # type: ignore[misc]


blocks = st.builds(lambda nd, length, body, tail: b"#" + nd + length + body + tail,
                   st.sampled_from([b"0", b"1", b"2", b"5", b"9", b"A", b""]),
                   st.text("0123456789x", max_size=10).map(str.encode),
                   st.binary(max_size=64), st.sampled_from([b"", b"\n", b"\n\n", b"x"]))


@FUZZ
@given(st.one_of(blocks, any_bytes))
def test_block_parsers(data: bytes) -> None:
    try:
        head = scpi.parse_block_header(data)
    except ProtocolError:
        return
    if head is not None:
        assert head.length <= scpi.MAX_BLOCK_SIZE and head.start <= 11
    only_device_errors(lambda: scpi.block_data(data))


@FUZZ
@given(st.binary(max_size=40))
def test_usbtmc_decoders(data: bytes) -> None:
    for decode in (usbtmc.decode_header, usbtmc.decode_abort_reply, usbtmc.decode_check_abort_reply,
                   usbtmc.decode_clear_reply, usbtmc.decode_check_clear_reply, usbtmc.decode_capabilities):
        only_device_errors(lambda d=decode: d(data))  # type: ignore[misc]


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 131), st.integers(0, 255)), max_size=6), st.booleans(),
       st.integers(0, 140))
def test_frame_decoder_on_mutated_frames(edits: list[tuple[int, int]], fix_crc: bool, cut: int) -> None:
    head, payload = golden_range_block()
    frame = bytearray(head + payload)
    for pos, value in edits:
        frame[pos] = value
    if fix_crc:  # reach the checks behind the header CRC
        frame[124:128] = struct.pack("<I", zlib.crc32(frame[:124]))
    frame = frame[:len(frame) - cut // 10] if cut > 130 else frame
    try:
        h, data = sp.decode_frame(frame)
    except ProtocolError:
        return
    assert len(data) == h.payload_length == h.width * h.height * h.sample_type.bytes_per_sample
    assert zlib.crc32(data) == h.payload_crc32


def test_frame_header_claiming_12_gb_is_refused_without_allocating() -> None:
    head, _ = golden_range_block()
    evil = bytearray(head)
    evil[8:10] = bytes((2, 2))  # RGB, u8x3
    evil[12:16] = struct.pack("<HH", 65535, 65535)  # 65535 x 65535 x 3 = 12.9 GB
    evil[96:100] = struct.pack("<I", 0xFFFFFFFF)
    evil[124:128] = struct.pack("<I", zlib.crc32(evil[:124]))
    tracemalloc.start()
    with pytest.raises(ProtocolError, match="dimensions"):
        sp.decode_frame(evil)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1 << 20


def tcp_read(stream: bytes, max_bytes: int = scpi.MAX_BLOCK_SIZE + 16) -> None:
    """Feed ``stream`` to a real TcpLink over a socket pair; the peer then closes."""
    ours, theirs = socket.socketpair()
    link = TcpLink("127.0.0.1", 9, ours)  # port 9: a reconnect after an error is refused at once
    try:
        theirs.sendall(stream)
        theirs.shutdown(socket.SHUT_WR)
        link.read(0.5, max_bytes)
    finally:
        link.close()
        theirs.close()


@settings(max_examples=150, deadline=None)
@given(st.one_of(blocks, any_bytes))
def test_tcp_link_reader(stream: bytes) -> None:
    only_device_errors(lambda: tcp_read(stream))


@pytest.mark.parametrize("stream, why", [
    (b"#9999999999" + b"\0" * 1000, "limit"),  # the largest block a header can claim
    (b"x" * 100_000, "longer than"),  # a text reply that never ends
])
def test_tcp_link_refuses_huge_claims_without_allocating(stream: bytes, why: str) -> None:
    tracemalloc.start()
    with pytest.raises(ProtocolError, match=why):
        tcp_read(stream, scpi.MAX_TEXT_REPLY if why == "longer than" else scpi.MAX_BLOCK_SIZE + 16)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20  # the link's own preallocated 2 MiB buffer, nothing claimed by the peer


class HostileBackend(EmulatedUsbBackend):
    """The emulated scanner, except that Bulk-IN returns the queued hostile transfers."""

    def __init__(self) -> None:
        super().__init__(ScannerDevice(SphereWallScene()))
        self.hostile: list[bytes] = []

    def bulk_read(self, dev_handle: object, ep: int, intf: int, buff: array.array[int], timeout: int) -> int:
        if self.hostile:
            data = self.hostile.pop(0)[:len(buff)]
            memoryview(buff).cast("B")[:len(data)] = data
            return len(data)
        return super().bulk_read(dev_handle, ep, intf, buff, timeout)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def hostile() -> tuple[Scanner, HostileBackend]:
    backend = HostileBackend()
    return Scanner.open("usb://1209:FACE", backend=backend, timeout_s=0.2, attempts=1), backend


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.binary(max_size=64), st.tuples(
    st.booleans(), st.integers(0, 255), st.integers(0, 255),
    st.sampled_from([0, 1, 5, 40, 4096, 0x3FFFFF, 0x7FFFFFFF, 0xFFFFFFFF]), st.integers(0, 3),
    st.binary(max_size=48))))
def test_usbtmc_link_reader(hostile: tuple[Scanner, HostileBackend],
                            transfer: bytes | tuple[bool, int, int, int, int, bytes]) -> None:
    sc, backend = hostile
    if isinstance(transfer, tuple):  # a DEV_DEP_MSG_IN header, often with the bTag the link expects
        right_tag, btag, msg_id, size, attrs, body = transfer
        if right_tag:
            btag = usbtmc.next_btag(usbtmc.next_btag(sc._link._btag))  # type: ignore[attr-defined]
            msg_id = 2
        transfer = bytes((msg_id, btag, btag ^ 0xFF, 0)) + struct.pack("<I", size) + bytes((attrs, 0, 0, 0)) + body
    backend.hostile = [transfer]
    tracemalloc.start()
    only_device_errors(sc.identify)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 4 << 20
    backend.hostile = []
    assert sc.identify().model == "VIVID-E1"  # the abort/clear left the link usable


@FUZZ
@given(st.lists(st.one_of(scpi_like, st.binary(max_size=60)), max_size=4))
def test_emulator_scpi_parser(messages: list[bytes]) -> None:
    device = ScannerDevice(SphereWallScene())
    session = device.new_session()
    for m in messages:
        session.execute(m)
        session.take_response(0.0)
    session.execute(b"*IDN?")
    assert session.take_response(1.0) == b"FACESCAN,VIVID-E1,VV000001,1.0.0\n"
