"""USBTMC link over pyusb: discovery, bulk message exchange, abort/clear recovery.

The backend is chosen at find() time: libusb-package's bundled libusb-1.0 by default, or any
pyusb backend passed in (the emulator in simulator.usb_backend is one). Wire codec: drivers.usbtmc.
"""

from __future__ import annotations

import array
import contextlib
import errno
import functools
import time
from typing import Any

import usb.core
import usb.util

from drivers import usbtmc
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    ProtocolError,
)

SCANNER_VID = 0x1209
SCANNER_PID = 0xFACE
UDEV_RULE = ('SUBSYSTEM=="usb", ATTR{idVendor}=="1209", ATTR{idProduct}=="face", '
             'MODE="0660", GROUP="plugdev", TAG+="uaccess"')
UDEV_HINT = (f"install the udev rule\n    {UDEV_RULE}\nas /etc/udev/rules.d/70-facescan-scanner.rules, "
             "run `sudo udevadm control --reload && sudo udevadm trigger`, then replug the scanner")
# Largest single REQUEST_DEV_DEP_MSG_IN; longer messages come in several transfers.
READ_CHUNK = 4 * 1024 * 1024
_CONTROL_TIMEOUT_MS = 1000
_STATUS_POLL_S = 0.001
_STATUS_POLL_LIMIT = 200
_DISCONNECT_ERRNOS = {errno.ENODEV, errno.ENXIO, errno.ESHUTDOWN, errno.EIO}


def default_backend() -> Any:
    """libusb-1.0 from the libusb-package wheel (no system libusb needed)."""
    import libusb_package
    import usb.backend.libusb1

    backend = usb.backend.libusb1.get_backend(find_library=libusb_package.find_library)
    if backend is None:
        raise DeviceError("libusb-1.0 could not be loaded; reinstall the libusb-package wheel")
    return backend


def _is_usbtmc(dev: Any) -> bool:
    for cfg in dev:
        if usb.util.find_descriptor(cfg, bInterfaceClass=usbtmc.USBTMC_INTERFACE_CLASS,
                                    bInterfaceSubClass=usbtmc.USBTMC_INTERFACE_SUBCLASS) is not None:
            return True
    return False


def _ms(deadline: float) -> int:
    return max(1, int((deadline - time.monotonic()) * 1000))


class UsbtmcLink:
    """One claimed USBTMC interface. Implements drivers.link.Link."""

    def __init__(self, dev: Any, intf: Any, description: str) -> None:
        self._dev = dev
        self._intf = intf.bInterfaceNumber
        self._description = description
        ep_out = usb.util.find_descriptor(intf, custom_match=lambda e: (
            usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_OUT
            and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK))
        ep_in = usb.util.find_descriptor(intf, custom_match=lambda e: (
            usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_IN
            and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK))
        if ep_out is None or ep_in is None:
            raise ProtocolError(f"{description}: USBTMC interface lacks a bulk-OUT or bulk-IN endpoint")
        self._ep_out = int(ep_out.bEndpointAddress)
        self._ep_in = int(ep_in.bEndpointAddress)
        self._packet = int(ep_in.wMaxPacketSize) or 512
        self._btag = 0
        # Bulk-IN staging (pyusb fills array('B') in place) and message assembly buffers,
        # each made once so a frame read does no per-call allocation.
        rx_size = usbtmc.padded_length(READ_CHUNK) + self._packet
        self._rx = array.array("B", bytes(rx_size))
        self._rx_view = memoryview(self._rx).cast("B")
        self._msg = bytearray(READ_CHUNK)
        self._closed = False

    # ---- opening ----------------------------------------------------------------------

    @classmethod
    def open(cls, vid: int = SCANNER_VID, pid: int = SCANNER_PID, serial: str | None = None, *,
             backend: Any = None, timeout_s: float = 2.0) -> UsbtmcLink:
        """Find, configure and claim the USBTMC interface of device ``vid:pid`` [``serial``].

        Raises DeviceNotFound (with a udev hint), DevicePermissionDenied (with the udev rule),
        ConnectionLost if the device vanishes while opening.
        """
        be = default_backend() if backend is None else backend
        ident = f"{vid:04x}:{pid:04x}" + (f" serial {serial}" if serial else "")
        try:
            candidates = list(usb.core.find(find_all=True, backend=be, idVendor=vid, idProduct=pid,
                                            custom_match=_is_usbtmc))
            dev = None
            for cand in candidates:
                if serial is None or cand.serial_number == serial:
                    dev = cand
                    break
            if dev is None:
                seen = ""
                if candidates and serial is not None:
                    seen = " (found serial(s) " + ", ".join(str(c.serial_number) for c in candidates) + ")"
                raise DeviceNotFound(f"no USBTMC scanner {ident} found{seen}. Check the cable and power; "
                                     f"`lsusb -d {vid:04x}:{pid:04x}` must list it. If lsusb lists it, "
                                     f"{UDEV_HINT}")
            try:
                cfg = dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
                cfg = dev.get_active_configuration()
            intf = usb.util.find_descriptor(cfg, bInterfaceClass=usbtmc.USBTMC_INTERFACE_CLASS,
                                            bInterfaceSubClass=usbtmc.USBTMC_INTERFACE_SUBCLASS)
            if intf is None:
                raise DeviceNotFound(f"scanner {ident}: the active configuration has no USBTMC interface")
            try:
                if dev.is_kernel_driver_active(intf.bInterfaceNumber):
                    dev.detach_kernel_driver(intf.bInterfaceNumber)  # the Linux usbtmc module
            except NotImplementedError:
                pass
            usb.util.claim_interface(dev, intf.bInterfaceNumber)
            serial_text = serial or dev.serial_number or ""
        except usb.core.USBError as exc:
            raise _open_error(exc, ident) from exc
        except ValueError as exc:  # pyusb: no LANGIDs readable, typically a permission problem
            raise DevicePermissionDenied(f"scanner {ident}: cannot read its string descriptors ({exc}); "
                                         f"{UDEV_HINT}") from exc
        link = cls(dev, intf, f"usb://{vid:04X}:{pid:04X}" + (f"/{serial_text}" if serial_text else ""))
        try:
            link.clear(timeout_s)
        except BaseException:
            link.close()
            raise
        return link

    # ---- Link API ---------------------------------------------------------------------

    @property
    def description(self) -> str:
        return self._description

    def write(self, message: bytes, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        btag = self._next_btag()
        packet = usbtmc.encode_dev_dep_msg_out(btag, message)
        try:
            n = self._dev.write(self._ep_out, packet, _ms(deadline))
        except usb.core.USBTimeoutError as exc:
            self._recover(lambda: self._abort_bulk_out(btag))
            raise DeviceTimeout(f"{self._description}: the scanner did not accept a command within "
                                f"{timeout_s:.3g} s; the link was reset (USBTMC abort + clear)") from exc
        except usb.core.USBError as exc:
            self._raise_transfer_error(exc, self._ep_out, "Bulk-OUT")
        if n != len(packet):
            self._recover(lambda: self._abort_bulk_out(btag))
            raise ProtocolError(f"{self._description}: short Bulk-OUT write ({n} of {len(packet)} bytes)")

    def read(self, timeout_s: float, max_bytes: int) -> memoryview:
        deadline = time.monotonic() + timeout_s
        if max_bytes > len(self._msg):
            raise ValueError(f"max_bytes {max_bytes} exceeds the link buffer {len(self._msg)}")
        got = 0
        while True:
            btag = self._next_btag()
            want = min(READ_CHUNK, max_bytes - got)
            if want <= 0:
                self._recover(lambda: None)
                raise ProtocolError(f"{self._description}: reply longer than {max_bytes} bytes")
            request = usbtmc.encode_request_dev_dep_msg_in(btag, want)
            try:
                self._dev.write(self._ep_out, request, _ms(deadline))
            except usb.core.USBTimeoutError as exc:
                self._recover(functools.partial(self._abort_bulk_out, btag))
                raise DeviceTimeout(f"{self._description}: the scanner did not accept a read request within "
                                    f"{timeout_s:.3g} s; the link was reset (USBTMC abort + clear)") from exc
            except usb.core.USBError as exc:
                self._raise_transfer_error(exc, self._ep_out, "Bulk-OUT")
            try:
                n = self._dev.read(self._ep_in, self._rx, _ms(deadline))
            except usb.core.USBTimeoutError as exc:
                self._recover(functools.partial(self._abort_bulk_in, btag))
                raise DeviceTimeout(f"{self._description}: no reply within {timeout_s:.3g} s; "
                                    "the link was reset (USBTMC abort + clear)") from exc
            except usb.core.USBError as exc:
                self._raise_transfer_error(exc, self._ep_in, "Bulk-IN")
            head = self._check_in_header(n, btag, want)
            size = head.transfer_size
            self._msg[got:got + size] = self._rx_view[usbtmc.HEADER_SIZE:usbtmc.HEADER_SIZE + size]
            got += size
            if head.eom:
                break
            if time.monotonic() >= deadline:
                self._recover(lambda: None)
                raise DeviceTimeout(f"{self._description}: reply not complete within {timeout_s:.3g} s")
        if got and self._msg[got - 1] == 0x0A:
            got -= 1
        return memoryview(self._msg)[:got]

    def clear(self, timeout_s: float) -> None:
        """USBTMC INITIATE_CLEAR / CHECK_CLEAR_STATUS, then clear the Bulk-OUT halt."""
        del timeout_s  # each control request has its own short timeout
        try:
            status = usbtmc.decode_clear_reply(self._ctrl(usbtmc.Request.INITIATE_CLEAR, 0, self._intf))
            if status == usbtmc.Status.SUCCESS:
                for _ in range(_STATUS_POLL_LIMIT):
                    reply = usbtmc.decode_check_clear_reply(
                        self._ctrl(usbtmc.Request.CHECK_CLEAR_STATUS, 0, self._intf))
                    if reply.status != usbtmc.Status.PENDING:
                        break
                    if reply.fifo_has_data:
                        self._drain_in()
                    time.sleep(_STATUS_POLL_S)
                else:
                    raise ProtocolError(f"{self._description}: device clear never completed; power-cycle the scanner")
            self._dev.clear_halt(self._ep_out)
        except usb.core.USBError as exc:
            raise self._lost_or_protocol(exc, "device clear") from exc

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(usb.core.USBError):  # already gone: nothing left to release
            usb.util.release_interface(self._dev, self._intf)
        usb.util.dispose_resources(self._dev)

    # ---- internals --------------------------------------------------------------------

    def _next_btag(self) -> int:
        self._btag = usbtmc.next_btag(self._btag)
        return self._btag

    def _check_in_header(self, n: int, btag: int, want: int) -> usbtmc.BulkHeader:
        try:
            head = usbtmc.decode_header(self._rx_view[:n])
        except ProtocolError as exc:
            self._recover(lambda: self._abort_bulk_in(btag))
            raise ProtocolError(f"{self._description}: {exc}") from exc
        problem = None
        if head.msg_id != usbtmc.MsgId.DEV_DEP_MSG_IN:
            problem = f"expected DEV_DEP_MSG_IN, got MsgID {head.msg_id}"
        elif head.btag != btag:
            problem = f"reply has bTag {head.btag}, expected {btag}"
        elif head.transfer_size > want:
            problem = f"device sent {head.transfer_size} bytes, more than the {want} requested"
        elif n < usbtmc.HEADER_SIZE + head.transfer_size:
            problem = (f"short transfer: header says {head.transfer_size} bytes, "
                       f"{n - usbtmc.HEADER_SIZE} arrived")
        if problem:
            self._recover(lambda: self._abort_bulk_in(btag))
            raise ProtocolError(f"{self._description}: {problem}; the link was reset, retry the command")
        return head

    def _ctrl(self, request: usbtmc.Request, value: int, index: int) -> memoryview:
        rtype = (usbtmc.REQUEST_TYPE_INTERFACE_IN if request in (
            usbtmc.Request.INITIATE_CLEAR, usbtmc.Request.CHECK_CLEAR_STATUS, usbtmc.Request.GET_CAPABILITIES)
            else usbtmc.REQUEST_TYPE_ENDPOINT_IN)
        data = self._dev.ctrl_transfer(rtype, int(request), value, index, usbtmc.REPLY_LENGTH[request],
                                       _CONTROL_TIMEOUT_MS)
        return memoryview(bytes(data))

    def _drain_in(self) -> None:
        """Read and discard Bulk-IN until it is empty (a short or failed read)."""
        for _ in range(64):
            try:
                n = self._dev.read(self._ep_in, self._rx, 20)
            except usb.core.USBTimeoutError:
                return
            if n < len(self._rx):
                return

    def _abort_bulk_in(self, btag: int) -> None:
        reply = usbtmc.decode_abort_reply(self._ctrl(usbtmc.Request.INITIATE_ABORT_BULK_IN, btag, self._ep_in))
        if reply.status != usbtmc.Status.SUCCESS:
            return  # nothing in flight for that bTag
        self._drain_in()
        for _ in range(_STATUS_POLL_LIMIT):
            check = usbtmc.decode_check_abort_reply(
                self._ctrl(usbtmc.Request.CHECK_ABORT_BULK_IN_STATUS, 0, self._ep_in))
            if check.status != usbtmc.Status.PENDING:
                return
            if check.fifo_has_data:
                self._drain_in()
            time.sleep(_STATUS_POLL_S)

    def _abort_bulk_out(self, btag: int) -> None:
        reply = usbtmc.decode_abort_reply(self._ctrl(usbtmc.Request.INITIATE_ABORT_BULK_OUT, btag, self._ep_out))
        if reply.status == usbtmc.Status.SUCCESS:
            for _ in range(_STATUS_POLL_LIMIT):
                check = usbtmc.decode_check_abort_reply(
                    self._ctrl(usbtmc.Request.CHECK_ABORT_BULK_OUT_STATUS, 0, self._ep_out))
                if check.status != usbtmc.Status.PENDING:
                    break
                time.sleep(_STATUS_POLL_S)
        self._dev.clear_halt(self._ep_out)

    def _recover(self, abort: Any) -> None:
        """Run an abort then the clear sequence; a device that vanished becomes ConnectionLost."""
        try:
            abort()
        except usb.core.USBError as exc:
            raise self._lost_or_protocol(exc, "abort") from exc
        except ProtocolError:
            pass  # a garbled abort reply: the clear below resynchronises anyway
        self.clear(1.0)

    def _raise_transfer_error(self, exc: usb.core.USBError, ep: int, name: str) -> None:
        if exc.errno == errno.EPIPE:
            try:
                self._dev.clear_halt(ep)
            except usb.core.USBError as exc2:
                raise self._lost_or_protocol(exc2, "clear halt") from exc
            self.clear(1.0)
            raise ProtocolError(f"{self._description}: {name} endpoint stalled (pipe error); the halt "
                                "was cleared and the link reset, retry the command") from exc
        raise self._lost_or_protocol(exc, f"{name} transfer") from exc

    def _lost_or_protocol(self, exc: usb.core.USBError, what: str) -> DeviceError:
        if exc.errno in _DISCONNECT_ERRNOS:
            return ConnectionLost(f"{self._description}: scanner disconnected during {what} ({exc}); "
                                  "check the cable, then reopen the scanner")
        if exc.errno == errno.EACCES:
            return DevicePermissionDenied(f"{self._description}: permission denied during {what}; {UDEV_HINT}")
        return ProtocolError(f"{self._description}: USB error during {what}: {exc}")


def _open_error(exc: usb.core.USBError, ident: str) -> DeviceError:
    if exc.errno == errno.EACCES:
        return DevicePermissionDenied(f"scanner {ident}: permission denied opening the USB device; {UDEV_HINT}")
    if exc.errno in _DISCONNECT_ERRNOS:
        return ConnectionLost(f"scanner {ident} disappeared while opening ({exc}); check the cable and retry")
    if exc.errno == errno.EBUSY:
        return DeviceError(f"scanner {ident} is in use by another program (interface busy); close it and retry")
    return DeviceError(f"scanner {ident}: USB error while opening: {exc}")
