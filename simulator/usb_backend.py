"""A pyusb backend (usb.backend.IBackend) that serves the emulated scanner as a USBTMC device.

``usb.core.find(backend=EmulatedUsbBackend(device))`` enumerates it with real descriptors;
claiming, bulk and control transfers of the unmodified driver run against the device-side
USBTMC function below, which decodes the same bytes a real scanner's firmware would.
"""

from __future__ import annotations

import array
import errno
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import usb.backend
import usb.core

import drivers.usbtmc as usbtmc
from simulator.scanner_device import MANUFACTURER, MODEL, ScannerDevice, ScpiSession

VID = 0x1209
PID = 0xFACE
EP_OUT = 0x01
EP_IN = 0x81
MAX_PACKET = 512
LANGID_EN_US = 0x0409
# Largest DEV_DEP_MSG_IN the emulated firmware sends at once (its transmit buffer).
DEFAULT_MAX_IN_TRANSFER = 1024 * 1024

_LIBUSB_ERROR = {errno.EIO: -1, errno.EACCES: -3, errno.ENODEV: -4, errno.EBUSY: -6, errno.ETIMEDOUT: -7,
                 errno.EOVERFLOW: -8, errno.EPIPE: -9}


def _usb_error(code: int, text: str) -> usb.core.USBError:
    if code == errno.ETIMEDOUT:
        return usb.core.USBTimeoutError(text, _LIBUSB_ERROR[code], code)
    return usb.core.USBError(text, _LIBUSB_ERROR.get(code, -99), code)


@dataclass
class _Desc:
    """A descriptor: attributes named as in the USB 2.0 spec, as pyusb reads them."""

    fields: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        try:
            return self.fields[name]
        except KeyError:
            raise AttributeError(name) from None


@dataclass
class _DeviceId:
    bus: int
    address: int


@dataclass
class _Handle:
    dev: _DeviceId
    claimed: set[int] = field(default_factory=set)


class UsbtmcFunction:
    """Device side of the USBTMC interface: bulk endpoints, halts, abort and clear."""

    def __init__(self, device: ScannerDevice, max_in_transfer: int) -> None:
        self.device = device
        self.session: ScpiSession = device.new_session()
        self.max_in_transfer = max_in_transfer
        self.halted: set[int] = set()
        self.disconnected = False
        self._lock = threading.RLock()
        self._out_partial = bytearray()  # payload of a message whose EOM has not come
        self._last_out_btag = 0
        self._nbytes_rxd = 0
        self._request: tuple[int, int] | None = None  # (bTag, TransferSize) armed on Bulk-IN
        self._response = b""  # rest of the current response message
        self._response_pos = 0
        self._in_pending = memoryview(b"")  # rest of the current Bulk-IN transfer
        self._nbytes_txd = 0
        self._zlp = False  # a zero-length packet is queued after an abort
        self.class_requests: list[int] = []  # bRequest of every class request, for tests to inspect

    # ---- bulk -----------------------------------------------------------------------

    def bulk_out(self, data: memoryview, timeout_ms: int) -> int:
        with self._lock:
            self._alive()
            if EP_OUT in self.halted or self.device.faults.take("stall_out"):
                self.halted.add(EP_OUT)
                raise _usb_error(errno.EPIPE, "Pipe error")
            try:
                head = usbtmc.decode_header(data)
                if (head.msg_id == usbtmc.MsgId.DEV_DEP_MSG_OUT
                        and len(data) < usbtmc.HEADER_SIZE + head.transfer_size):
                    raise usbtmc.ProtocolError("transfer shorter than its TransferSize")
            except usbtmc.ProtocolError:
                self.halted.add(EP_OUT)  # USBTMC: a bad header halts Bulk-OUT
                raise _usb_error(errno.EPIPE, "Pipe error") from None
            self._last_out_btag = head.btag
            if head.msg_id == usbtmc.MsgId.DEV_DEP_MSG_OUT and self.device.faults.take("out_timeout"):
                # the device took the header, then its FIFO stayed full until the host gave up
                self._out_partial += b"\0"
                self._nbytes_rxd = 0
                self._lock.release()
                try:
                    time.sleep(timeout_ms / 1000)
                finally:
                    self._lock.acquire()
                raise _usb_error(errno.ETIMEDOUT, "Operation timed out")
            if head.msg_id == usbtmc.MsgId.DEV_DEP_MSG_OUT:
                payload = bytes(data[usbtmc.HEADER_SIZE:usbtmc.HEADER_SIZE + head.transfer_size])
                self._nbytes_rxd = len(payload)
                if self.device.faults.take("drop_transfer"):
                    return len(data)  # acknowledged, then lost inside the device
                self._out_partial += payload
                if head.eom:
                    message, self._out_partial = bytes(self._out_partial), bytearray()
                    self._response, self._response_pos = b"", 0
                    self.session.execute(message)
            elif head.msg_id == usbtmc.MsgId.REQUEST_DEV_DEP_MSG_IN:
                if head.term_char_enabled:  # not supported (GET_CAPABILITIES says so)
                    self.halted.add(EP_OUT)
                    raise _usb_error(errno.EPIPE, "Pipe error")
                self._request = (head.btag, head.transfer_size)
            else:
                self.halted.add(EP_OUT)
                raise _usb_error(errno.EPIPE, "Pipe error")
            return len(data)

    def bulk_read(self, buff: array.array[int], timeout_ms: int) -> int:
        deadline = time.monotonic() + timeout_ms / 1000
        with self._lock:
            self._alive()
            if EP_IN in self.halted or self.device.faults.take("stall_in"):
                self.halted.add(EP_IN)
                raise _usb_error(errno.EPIPE, "Pipe error")
            if self._zlp:
                self._zlp = False
                return 0
            if not self._in_pending:
                self._build_transfer(deadline)
            return self._deliver(buff)

    def _build_transfer(self, deadline: float) -> None:
        if self._request is None:
            self._nak_until(deadline)
        assert self._request is not None
        if self._response_pos >= len(self._response):
            reply = self.session.take_response(max(0.0, deadline - time.monotonic()))
            if reply is None:
                self._nak_until(deadline)
                return
            self._response, self._response_pos = reply, 0
        btag, size = self._request
        size = min(size, self.max_in_transfer)
        start = self._response_pos
        chunk = memoryview(self._response)[start:start + size]
        self._response_pos += len(chunk)
        eom = self._response_pos >= len(self._response)
        transfer = usbtmc.encode_dev_dep_msg_in(btag, chunk, eom)
        faults = self.device.faults
        if faults.take("short_transfer"):
            transfer = transfer[:len(transfer) // 2]
        elif len(transfer) > 4096 and faults.disconnect_mid_frame:
            faults.disconnect_mid_frame = False
            transfer = transfer[:len(transfer) // 2]
            self.disconnected = True  # takes effect after this last, partial transfer
        self._request = None
        self._in_pending = memoryview(transfer)
        self._nbytes_txd = len(chunk)

    def _deliver(self, buff: array.array[int]) -> int:
        n = len(self._in_pending)
        room = len(buff)
        if room < n and room % MAX_PACKET:
            self._in_pending = memoryview(b"")
            raise _usb_error(errno.EOVERFLOW, "Overflow")
        n = min(n, room)
        memoryview(buff).cast("B")[:n] = self._in_pending[:n]
        self._in_pending = self._in_pending[n:]
        return n

    def _nak_until(self, deadline: float) -> None:
        """Nothing to send: the device NAKs the IN tokens until the host's timeout."""
        self._lock.release()
        try:
            time.sleep(max(0.0, deadline - time.monotonic()))
        finally:
            self._lock.acquire()
        raise _usb_error(errno.ETIMEDOUT, "Operation timed out")

    def _alive(self) -> None:
        if self.disconnected:
            raise _usb_error(errno.ENODEV, "No such device (it may have been disconnected)")

    # ---- class control requests ------------------------------------------------------

    def class_request(self, request: int, value: int, index: int) -> bytes:
        with self._lock:
            self._alive()
            self.class_requests.append(request)
            S = usbtmc.Status
            if request == usbtmc.Request.INITIATE_ABORT_BULK_OUT:
                if self._out_partial and value == self._last_out_btag:
                    self._out_partial = bytearray()
                    return usbtmc.encode_abort_reply(S.SUCCESS, value)
                status = S.TRANSFER_NOT_IN_PROGRESS if self._out_partial else S.FAILED
                return usbtmc.encode_abort_reply(status, self._last_out_btag)
            if request == usbtmc.Request.CHECK_ABORT_BULK_OUT_STATUS:
                return usbtmc.encode_check_abort_reply(S.SUCCESS, False, self._nbytes_rxd)
            if request == usbtmc.Request.INITIATE_ABORT_BULK_IN:
                armed = self._request is not None or bool(self._in_pending)
                current = self._request[0] if self._request else value
                if not armed:
                    return usbtmc.encode_abort_reply(S.FAILED, value)
                if current != value:
                    return usbtmc.encode_abort_reply(S.TRANSFER_NOT_IN_PROGRESS, current)
                self._drop_in()
                self._zlp = True
                return usbtmc.encode_abort_reply(S.SUCCESS, value)
            if request == usbtmc.Request.CHECK_ABORT_BULK_IN_STATUS:
                return usbtmc.encode_check_abort_reply(S.SUCCESS, False, self._nbytes_txd)
            if request == usbtmc.Request.INITIATE_CLEAR:
                self._drop_in()
                self._out_partial = bytearray()
                self.session.clear()
                return bytes((S.SUCCESS,))
            if request == usbtmc.Request.CHECK_CLEAR_STATUS:
                return bytes((S.SUCCESS, 0))
            if request == usbtmc.Request.GET_CAPABILITIES:
                return usbtmc.encode_capabilities(usbtmc.Capabilities(
                    S.SUCCESS, 0x0100, indicator_pulse=False, talk_only=False, listen_only=False,
                    term_char=False, bcd_usb488=0x0100, usb488_caps=0, usb488_dev_caps=0))
            raise _usb_error(errno.EPIPE, "Pipe error")  # unsupported request: control STALL

    def _drop_in(self) -> None:
        self._request = None
        self._in_pending = memoryview(b"")
        self._response, self._response_pos = b"", 0
        self.session.clear()


class EmulatedUsbBackend(usb.backend.IBackend):
    """One emulated scanner on an emulated bus; pass as ``backend=`` to pyusb or the driver."""

    def __init__(self, device: ScannerDevice, *, max_in_transfer: int = DEFAULT_MAX_IN_TRANSFER,
                 bus: int = 1, address: int = 7) -> None:
        super().__init__()
        self.device = device
        self.function = UsbtmcFunction(device, max_in_transfer)
        self._id = _DeviceId(bus, address)
        self._strings = {1: MANUFACTURER, 2: MODEL, 3: device.serial}
        self._claims: dict[int, _Handle] = {}
        self.configuration = 1

    def unplug(self) -> None:
        self.function.disconnected = True

    def plug(self) -> None:
        """Re-enumerate after a disconnect: a fresh USBTMC function, as after power-up."""
        self.function = UsbtmcFunction(self.device, self.function.max_in_transfer)
        self._claims.clear()

    # ---- descriptors -----------------------------------------------------------------

    def enumerate_devices(self) -> Any:
        if not self.function.disconnected:
            yield self._id

    def get_parent(self, dev: Any) -> Any:
        return None

    def get_device_descriptor(self, dev: Any) -> _Desc:
        return _Desc({"bLength": 18, "bDescriptorType": 1, "bcdUSB": 0x0200, "bDeviceClass": 0,
                      "bDeviceSubClass": 0, "bDeviceProtocol": 0, "bMaxPacketSize0": 64, "idVendor": VID,
                      "idProduct": PID, "bcdDevice": 0x0100, "iManufacturer": 1, "iProduct": 2,
                      "iSerialNumber": 3, "bNumConfigurations": 1, "address": dev.address, "bus": dev.bus,
                      "port_number": 1, "port_numbers": (1,), "speed": 3})  # 3 = high speed

    def get_configuration_descriptor(self, dev: Any, config: int) -> _Desc:
        if config != 0:
            raise IndexError(config)
        return _Desc({"bLength": 9, "bDescriptorType": 2, "wTotalLength": 32, "bNumInterfaces": 1,
                      "bConfigurationValue": 1, "iConfiguration": 0, "bmAttributes": 0xC0, "bMaxPower": 50,
                      "extra_descriptors": []})

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> _Desc:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError((intf, alt, config))
        return _Desc({"bLength": 9, "bDescriptorType": 4, "bInterfaceNumber": 0, "bAlternateSetting": 0,
                      "bNumEndpoints": 2, "bInterfaceClass": usbtmc.USBTMC_INTERFACE_CLASS,
                      "bInterfaceSubClass": usbtmc.USBTMC_INTERFACE_SUBCLASS,
                      "bInterfaceProtocol": usbtmc.USBTMC_PROTOCOL_USB488, "iInterface": 0,
                      "extra_descriptors": []})

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int, config: int) -> _Desc:
        if (intf, alt, config) != (0, 0, 0) or ep not in (0, 1):
            raise IndexError((ep, intf, alt, config))
        return _Desc({"bLength": 7, "bDescriptorType": 5, "bEndpointAddress": (EP_OUT, EP_IN)[ep],
                      "bmAttributes": 0x02, "wMaxPacketSize": MAX_PACKET, "bInterval": 0, "bRefresh": 0,
                      "bSynchAddress": 0, "extra_descriptors": []})

    def _descriptor_bytes(self, dtype: int, index: int, langid: int) -> bytes:
        if dtype == 1:
            return struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 64, VID, PID, 0x0100, 1, 2, 3, 1)
        if dtype == 2 and index == 0:
            return (struct.pack("<BBHBBBBB", 9, 2, 32, 1, 1, 0, 0xC0, 50)
                    + struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 2, 0xFE, 0x03, 0x01, 0)
                    + struct.pack("<BBBBHB", 7, 5, EP_OUT, 0x02, MAX_PACKET, 0)
                    + struct.pack("<BBBBHB", 7, 5, EP_IN, 0x02, MAX_PACKET, 0))
        if dtype == 3 and index == 0:
            return struct.pack("<BBH", 4, 3, LANGID_EN_US)
        if dtype == 3 and index in self._strings and langid == LANGID_EN_US:
            text = self._strings[index].encode("utf-16-le")
            return bytes((2 + len(text), 3)) + text
        raise _usb_error(errno.EPIPE, "Pipe error")  # a real device STALLs unknown descriptors

    # ---- handles and transfers -----------------------------------------------------------

    def open_device(self, dev: Any) -> _Handle:
        self.function._alive()
        if self.device.faults.deny_open:
            raise _usb_error(errno.EACCES, "Access denied (insufficient permissions)")
        return _Handle(dev)

    def close_device(self, dev_handle: _Handle) -> None:
        for intf in list(dev_handle.claimed):
            self.release_interface(dev_handle, intf)

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        self.function._alive()
        self.configuration = config_value

    def get_configuration(self, dev_handle: _Handle) -> int:
        self.function._alive()
        return self.configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        if altsetting != 0:
            raise _usb_error(errno.EPIPE, "Pipe error")

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        self.function._alive()
        owner = self._claims.get(intf)
        if owner is not None and owner is not dev_handle:
            raise _usb_error(errno.EBUSY, "Resource busy")
        self._claims[intf] = dev_handle
        dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        if self._claims.get(intf) is dev_handle:
            del self._claims[intf]
        dev_handle.claimed.discard(intf)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    def _check_claimed(self, dev_handle: _Handle, intf: int) -> None:
        if intf not in dev_handle.claimed:
            raise _usb_error(errno.EIO, "interface not claimed")

    def bulk_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array[int], timeout: int) -> int:
        self._check_claimed(dev_handle, intf)
        if ep != EP_OUT:
            raise _usb_error(errno.EIO, f"no bulk-OUT endpoint {ep:#04x}")
        return self.function.bulk_out(memoryview(data).cast("B"), timeout if timeout > 0 else 3_600_000)

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array[int], timeout: int) -> int:
        self._check_claimed(dev_handle, intf)
        if ep != EP_IN:
            raise _usb_error(errno.EIO, f"no bulk-IN endpoint {ep:#04x}")
        return self.function.bulk_read(buff, timeout if timeout > 0 else 3_600_000)

    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: array.array[int], timeout: int) -> int:
        self.function._alive()
        if bmRequestType == 0x80 and bRequest == 0x06:  # GET_DESCRIPTOR
            reply = self._descriptor_bytes(wValue >> 8, wValue & 0xFF, wIndex)
        elif bmRequestType in (usbtmc.REQUEST_TYPE_ENDPOINT_IN, usbtmc.REQUEST_TYPE_INTERFACE_IN):
            expected = usbtmc.REPLY_LENGTH.get(usbtmc.Request(bRequest)) if bRequest in (
                r.value for r in usbtmc.Request) else None
            if expected is None or len(data) != expected:
                raise _usb_error(errno.EPIPE, "Pipe error")
            target = wIndex & 0xFF
            if bmRequestType == usbtmc.REQUEST_TYPE_ENDPOINT_IN and target not in (EP_OUT, EP_IN):
                raise _usb_error(errno.EPIPE, "Pipe error")
            reply = self.function.class_request(bRequest, wValue, wIndex)
        else:
            raise _usb_error(errno.EPIPE, "Pipe error")
        n = min(len(reply), len(data))
        memoryview(data).cast("B")[:n] = reply[:n]
        return n

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        self.function._alive()
        self.function.halted.discard(ep)

    def reset_device(self, dev_handle: _Handle) -> None:
        self.plug()
