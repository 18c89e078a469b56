"""One test per injected fault: the unmodified driver either recovers (and the frames it
returns are exactly the scene's) or raises a clear typed error. It never returns a bad frame."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from drivers.errors import (
    ConnectionLost,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    ProtocolError,
)
from drivers.scanner import Scanner, ScanResult
from drivers.usbtmc import Request
from simulator.scanner_device import Faults, ScannerDevice
from simulator.tcp_server import serve_tcp
from simulator.usb_backend import EmulatedUsbBackend
from tests.scanner_scenes import SphereWallScene

TIMEOUT_S = 0.2


@contextmanager
def usb_scanner(device: ScannerDevice) -> Iterator[tuple[Scanner, EmulatedUsbBackend]]:
    backend = EmulatedUsbBackend(device)
    with Scanner.open("usb://1209:FACE", backend=backend, timeout_s=TIMEOUT_S) as sc:
        yield sc, backend


@contextmanager
def tcp_scanner(device: ScannerDevice) -> Iterator[Scanner]:
    server = serve_tcp(device)
    try:
        with Scanner.open(server.uri, timeout_s=TIMEOUT_S) as sc:
            yield sc
    finally:
        server.shutdown()


@contextmanager
def any_scanner(transport: str, device: ScannerDevice) -> Iterator[Scanner]:
    if transport == "usb":
        with usb_scanner(device) as (sc, _):
            yield sc
    else:
        with tcp_scanner(device) as sc:
            yield sc


def make() -> tuple[ScannerDevice, Faults, SphereWallScene]:
    scene = SphereWallScene()
    device = ScannerDevice(scene)
    return device, device.faults, scene


def assert_is_scene(result: ScanResult, scene: SphereWallScene) -> None:
    truth = scene.capture(result.range.settings.as_dict())
    mm = result.range.mm()
    assert np.array_equal(np.isnan(mm), np.isnan(truth.range_mm))
    assert np.array_equal(np.nan_to_num(mm), np.nan_to_num(truth.range_mm))
    assert np.array_equal(result.rgb.pixels, truth.rgb)


def test_short_transfer_recovers_and_persistent_one_fails() -> None:
    device, faults, scene = make()
    with usb_scanner(device) as (sc, backend):
        faults.short_transfer = 1
        assert_is_scene(sc.scan(), scene)
        assert faults.short_transfer == 0
        assert Request.INITIATE_CLEAR in backend.function.class_requests
        faults.short_transfer = 1000
        with pytest.raises(ProtocolError, match="short"):
            sc.scan()
        faults.short_transfer = 0
        assert_is_scene(sc.scan(), scene)


def test_dropped_transfer_recovers() -> None:
    device, faults, _ = make()
    with usb_scanner(device) as (sc, backend):
        faults.drop_transfer = 1  # the set command is lost: read-back notices, command resent
        assert sc.configure(focus_mm=1234.0).focus_mm == 1234.0
        faults.drop_transfer = 1  # a query is lost: no reply, abort + clear, retried
        backend.function.class_requests.clear()
        assert sc.identify().model == "VIVID-E1"
        assert Request.INITIATE_ABORT_BULK_IN in backend.function.class_requests
        faults.drop_transfer = 1  # the trigger is lost: the sequence number shows it, trigger resent
        first = sc.scan().range.sequence
        assert sc.scan().range.sequence == first + 1


@pytest.mark.parametrize("fault", ["stall_in", "stall_out"])
def test_stalled_endpoint_recovers(fault: str) -> None:
    device, faults, scene = make()
    with usb_scanner(device) as (sc, backend):
        setattr(faults, fault, 1)
        assert sc.identify().serial == device.serial
        assert not backend.function.halted
        setattr(faults, fault, 1)
        assert_is_scene(sc.scan(), scene)


def test_usb_write_timeout_aborts_bulk_out_and_recovers() -> None:
    device, faults, _ = make()
    with usb_scanner(device) as (sc, backend):
        faults.out_timeout = 1
        backend.function.class_requests.clear()
        assert sc.identify().serial == device.serial  # the query is retried after the abort
        seen = backend.function.class_requests
        assert seen[:3] == [Request.INITIATE_ABORT_BULK_OUT, Request.CHECK_ABORT_BULK_OUT_STATUS,
                            Request.INITIATE_CLEAR]
        faults.out_timeout = 100
        with pytest.raises(DeviceTimeout, match="did not accept a command"):
            sc.identify()
        faults.out_timeout = 0
        assert sc.identify().serial == device.serial


def test_usb_timeout_runs_abort_and_clear_and_link_stays_usable() -> None:
    device, faults, _ = make()
    with usb_scanner(device) as (sc, backend):
        faults.no_reply = 1
        assert sc.identify().serial == device.serial  # retried after the abort
        faults.no_reply = 100
        backend.function.class_requests.clear()
        with pytest.raises(DeviceTimeout, match="abort"):
            sc.identify()
        seen = backend.function.class_requests
        assert seen.count(Request.INITIATE_ABORT_BULK_IN) == sc.attempts
        assert Request.CHECK_ABORT_BULK_IN_STATUS in seen and Request.INITIATE_CLEAR in seen
        faults.no_reply = 0
        assert sc.identify().serial == device.serial


def test_tcp_timeout_reconnects_and_link_stays_usable() -> None:
    device, faults, _ = make()
    with tcp_scanner(device) as sc:
        faults.no_reply = 1
        assert sc.identify().serial == device.serial
        faults.no_reply = 100
        with pytest.raises(DeviceTimeout, match="no complete reply"):
            sc.settings()
        faults.no_reply = 0
        assert sc.identify().serial == device.serial


@pytest.mark.parametrize("transport", ["usb", "tcp"])
def test_corrupted_crc_is_refetched_or_refused(transport: str) -> None:
    device, faults, scene = make()
    with any_scanner(transport, device) as sc:
        faults.corrupt_crc = 1
        assert_is_scene(sc.scan(), scene)
        assert faults.corrupt_crc == 0
        faults.corrupt_crc = 1000
        with pytest.raises(ProtocolError, match="CRC32 mismatch"):
            sc.scan()


@pytest.mark.parametrize("transport", ["usb", "tcp"])
def test_device_busy_is_waited_out_or_reported(transport: str) -> None:
    device, faults, scene = make()
    with any_scanner(transport, device) as sc:
        faults.busy_for(0.3)
        assert_is_scene(sc.scan(timeout_s=5.0), scene)
        faults.busy_for(30.0)
        with pytest.raises(DeviceTimeout, match="stayed busy"):
            sc.scan(timeout_s=0.4)
        faults.busy_until = 0.0


def test_scan_that_never_completes_times_out_and_is_aborted() -> None:
    device, _, _ = make()
    device.scan_time_s = 30.0
    with usb_scanner(device) as (sc, _):
        with pytest.raises(DeviceTimeout, match="not complete"):
            sc.scan(timeout_s=0.3)
        assert sc.state().state == "IDLE"


def test_usb_disconnect_mid_frame() -> None:
    device, faults, _ = make()
    backend = EmulatedUsbBackend(device)
    with Scanner.open("usb://1209:FACE", backend=backend, timeout_s=TIMEOUT_S) as sc:
        faults.disconnect_mid_frame = True
        with pytest.raises(ConnectionLost, match="disconnected"):
            sc.scan()
        with pytest.raises(ConnectionLost):
            sc.identify()
    with pytest.raises(DeviceNotFound, match="1209:face"):
        Scanner.open("usb://1209:FACE", backend=backend)
    backend.plug()
    with Scanner.open("usb://1209:FACE", backend=backend) as sc:
        assert sc.scan().range.valid.any()


def test_tcp_disconnect_mid_frame() -> None:
    device, faults, _ = make()
    with tcp_scanner(device) as sc:
        faults.disconnect_mid_frame = True
        with pytest.raises(ConnectionLost, match="middle of a reply"):
            sc.scan()
        with pytest.raises(ConnectionLost):
            sc.identify()


def test_permission_denied_gives_udev_rule() -> None:
    device, faults, _ = make()
    faults.deny_open = True
    with pytest.raises(DevicePermissionDenied, match=r'ATTR\{idVendor\}=="1209", ATTR\{idProduct\}=="face"'):
        Scanner.open("usb://1209:FACE", backend=EmulatedUsbBackend(device))


def test_not_found_names_vid_pid_and_serials() -> None:
    device, _, _ = make()
    with pytest.raises(DeviceNotFound, match=r"1209:face serial NOPE.*found serial\(s\) VV000001.*udev"):
        Scanner.open("usb://1209:FACE/NOPE", backend=EmulatedUsbBackend(device))
    with pytest.raises(DeviceNotFound, match="1209:beef"):
        Scanner.open("usb://1209:BEEF", backend=EmulatedUsbBackend(device))
    with serve_tcp(device) as server:
        host, port = server.address
    with pytest.raises(DeviceNotFound, match="connection refused"):
        Scanner.open(f"tcp://{host}:{port}", timeout_s=TIMEOUT_S)
