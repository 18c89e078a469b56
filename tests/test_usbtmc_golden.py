"""Golden bytes of USBTMC 1.0 bulk headers and class requests, written by hand from the spec
(USBTMC 1.0 Tables 1-4, 15-16, 37), then checked against the codec and the emulated device."""

from __future__ import annotations

import array

import pytest
import usb.core

from drivers import usbtmc
from drivers.errors import ProtocolError
from simulator.scanner_device import ScannerDevice
from simulator.usb_backend import EmulatedUsbBackend
from tests.scanner_scenes import SphereWallScene


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


def test_dev_dep_msg_out_idn() -> None:
    # MsgID=1, bTag=1, ~bTag=FE, reserved, TransferSize=6 LE, EOM, 3 reserved; payload; pad to 4
    expected = hx("01 01 FE 00 06 00 00 00 01 00 00 00" "2A 49 44 4E 3F 0A" "00 00")
    assert usbtmc.encode_dev_dep_msg_out(1, b"*IDN?\n") == expected


def test_dev_dep_msg_out_padding_and_no_eom() -> None:
    assert usbtmc.encode_dev_dep_msg_out(2, b"*RST\n") == hx(
        "01 02 FD 00 05 00 00 00 01 00 00 00 2A 52 53 54 0A 00 00 00")
    assert usbtmc.encode_dev_dep_msg_out(0x10, b"ABC\n") == hx("01 10 EF 00 04 00 00 00 01 00 00 00 41 42 43 0A")
    assert usbtmc.encode_dev_dep_msg_out(0x80, b"X", eom=False) == hx("01 80 7F 00 01 00 00 00 00 00 00 00 58 00 00 00")


def test_request_dev_dep_msg_in() -> None:
    assert usbtmc.encode_request_dev_dep_msg_in(3, 4096) == hx("02 03 FC 00 00 10 00 00 00 00 00 00")
    # TermCharEnabled (bit 1) with TermChar '\n' in byte 9
    assert usbtmc.encode_request_dev_dep_msg_in(4, 64, term_char=0x0A) == hx("02 04 FB 00 40 00 00 00 02 0A 00 00")
    assert usbtmc.encode_request_dev_dep_msg_in(255, 0x12345678) == hx("02 FF 00 00 78 56 34 12 00 00 00 00")


def test_decode_dev_dep_msg_in() -> None:
    head = usbtmc.decode_header(hx("02 05 FA 00 03 00 00 00 01 00 00 00 31 3B 0A 00"))
    assert (head.msg_id, head.btag, head.transfer_size, head.eom) == (2, 5, 3, True)
    head = usbtmc.decode_header(hx("02 06 F9 00 00 00 01 00 00 00 00 00"))
    assert (head.btag, head.transfer_size, head.eom) == (6, 65536, False)


@pytest.mark.parametrize("raw, reason", [
    ("02 05 FB 00 03 00 00 00 01 00 00 00", "~bTag"),
    ("02 00 FF 00 03 00 00 00 01 00 00 00", "bTag 0"),
    ("09 05 FA 00 03 00 00 00 01 00 00 00", "MsgID"),
    ("02 05 FA 00 FF FF FF FF 01 00 00 00", "TransferSize"),
    ("02 05 FA 00 03 00", "too short"),
])
def test_decode_rejects(raw: str, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        usbtmc.decode_header(hx(raw))


def test_btag_cycles_skipping_zero() -> None:
    assert usbtmc.next_btag(0) == 1
    assert usbtmc.next_btag(1) == 2
    assert usbtmc.next_btag(254) == 255
    assert usbtmc.next_btag(255) == 1
    with pytest.raises(ValueError):
        usbtmc.encode_dev_dep_msg_out(0, b"x")


def test_request_and_status_codes() -> None:
    R, S = usbtmc.Request, usbtmc.Status
    assert [R.INITIATE_ABORT_BULK_OUT, R.CHECK_ABORT_BULK_OUT_STATUS, R.INITIATE_ABORT_BULK_IN,
            R.CHECK_ABORT_BULK_IN_STATUS, R.INITIATE_CLEAR, R.CHECK_CLEAR_STATUS,
            R.GET_CAPABILITIES] == [1, 2, 3, 4, 5, 6, 7]
    assert (S.SUCCESS, S.PENDING, S.FAILED, S.TRANSFER_NOT_IN_PROGRESS, S.SPLIT_NOT_IN_PROGRESS,
            S.SPLIT_IN_PROGRESS) == (0x01, 0x02, 0x80, 0x81, 0x82, 0x83)
    assert (usbtmc.REQUEST_TYPE_ENDPOINT_IN, usbtmc.REQUEST_TYPE_INTERFACE_IN) == (0xA2, 0xA1)


def test_control_replies() -> None:
    r = usbtmc.decode_check_abort_reply(hx("01 00 00 00 00 02 00 00"))
    assert (r.status, r.fifo_has_data, r.nbytes) == (1, False, 512)
    r = usbtmc.decode_check_abort_reply(hx("02 01 00 00 10 00 00 00"))
    assert (r.status, r.fifo_has_data, r.nbytes) == (2, True, 16)
    assert usbtmc.decode_abort_reply(hx("81 07")) == usbtmc.AbortReply(0x81, 7)
    c = usbtmc.decode_check_clear_reply(hx("02 01"))
    assert (c.status, c.fifo_has_data) == (2, True)
    caps = usbtmc.decode_capabilities(hx("01 00 00 01 04 01" "00 00 00 00 00 00" "00 01 00 00" + " 00" * 8))
    assert (caps.status, caps.bcd_usbtmc, caps.indicator_pulse, caps.term_char, caps.bcd_usb488) == (
        1, 0x0100, True, True, 0x0100)
    with pytest.raises(ProtocolError):
        usbtmc.decode_check_abort_reply(hx("01 00"))


# ---- the emulated device answers with the bytes the spec prescribes --------------------------

@pytest.fixture
def backend() -> EmulatedUsbBackend:
    return EmulatedUsbBackend(ScannerDevice(SphereWallScene(), serial="VV000001"))


def test_emulator_idn_exchange_bytes(backend: EmulatedUsbBackend) -> None:
    handle = backend.open_device(next(iter(backend.enumerate_devices())))
    backend.claim_interface(handle, 0)
    out = hx("01 01 FE 00 06 00 00 00 01 00 00 00 2A 49 44 4E 3F 0A 00 00")
    assert backend.bulk_write(handle, 0x01, 0, array.array("B", out), 1000) == 20
    req = hx("02 02 FD 00 00 10 00 00 00 00 00 00")
    backend.bulk_write(handle, 0x01, 0, array.array("B", req), 1000)
    buf = array.array("B", bytes(4608))
    n = backend.bulk_read(handle, 0x81, 0, buf, 1000)
    # DEV_DEP_MSG_IN, bTag 2, TransferSize 33, EOM, "FACESCAN,VIVID-E1,VV000001,1.0.0\n", 3 alignment bytes
    expected = hx("02 02 FD 00 21 00 00 00 01 00 00 00") + b"FACESCAN,VIVID-E1,VV000001,1.0.0\n" + b"\0\0\0"
    assert buf[:n].tobytes() == expected


def test_emulator_descriptors_and_class_requests(backend: EmulatedUsbBackend) -> None:
    dev = usb.core.find(backend=backend, idVendor=0x1209, idProduct=0xFACE)
    assert dev is not None
    # device descriptor: bLength 18, type 1, bcdUSB 2.00, class 0/0/0, EP0 64, VID 1209, PID FACE,
    # bcdDevice 1.00, iManufacturer 1, iProduct 2, iSerialNumber 3, 1 configuration
    raw = dev.ctrl_transfer(0x80, 0x06, 0x0100, 0, 18)
    assert raw.tobytes() == hx("12 01 00 02 00 00 00 40 09 12 CE FA 00 01 01 02 03 01")
    assert (dev.manufacturer, dev.product, dev.serial_number) == ("FACESCAN", "VIVID-E1", "VV000001")
    intf = dev.get_active_configuration()[(0, 0)]
    assert (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (0xFE, 0x03, 0x01)
    assert [(e.bEndpointAddress, e.bmAttributes, e.wMaxPacketSize) for e in intf] == [(0x01, 2, 512), (0x81, 2, 512)]
    # INITIATE_CLEAR -> STATUS_SUCCESS; CHECK_CLEAR_STATUS -> SUCCESS, bmClear 0
    assert dev.ctrl_transfer(0xA1, 5, 0, 0, 1).tobytes() == hx("01")
    assert dev.ctrl_transfer(0xA1, 6, 0, 0, 2).tobytes() == hx("01 00")
    # GET_CAPABILITIES: SUCCESS, bcdUSBTMC 1.00, no TermChar, bcdUSB488 1.00
    caps = dev.ctrl_transfer(0xA1, 7, 0, 0, 0x18).tobytes()
    assert caps == hx("01 00 00 01 00 00" + " 00" * 6 + "00 01 00 00" + " 00" * 8)
    # INITIATE_ABORT_BULK_IN with nothing in flight: STATUS_FAILED
    assert dev.ctrl_transfer(0xA2, 3, 0x05, 0x81, 2).tobytes()[0] == 0x80
    usb.util.dispose_resources(dev)
