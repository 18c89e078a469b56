"""Host checks the station's doctor needs from the driver layer: libusb, USB matches, serial ports."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import libusb_package
import serial.tools.list_ports
import usb.core
import usb.util

from drivers.errors import DeviceError
from drivers.usbtmc_link import SCANNER_PID, SCANNER_VID, default_backend


@dataclass(frozen=True)
class UsbBackendInfo:
    """Which libusb pyusb will use; ``library`` is None when none loads."""

    library: str | None
    backend: str


def usb_backend_info() -> UsbBackendInfo:
    """Probe the backend the scanner driver uses by default (libusb-package's libusb-1.0)."""
    try:
        backend = default_backend()
    except DeviceError:
        return UsbBackendInfo(None, "none")
    path = libusb_package.get_library_path()
    return UsbBackendInfo(str(path) if path else "system libusb-1.0", type(backend).__module__)


def matching_usb_devices(backend: Any = None) -> list[str]:
    """USB devices with the scanner's VID:PID, as 'bus B address A serial S' strings.

    backend: any pyusb backend; libusb-package's libusb-1.0 by default.
    """
    if backend is None:
        try:
            backend = default_backend()
        except DeviceError:
            return []
    out = []
    for dev in usb.core.find(find_all=True, idVendor=SCANNER_VID, idProduct=SCANNER_PID, backend=backend) or []:
        try:
            serial_no = usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else "?"
        except (usb.core.USBError, ValueError, NotImplementedError):
            serial_no = "? (no permission to read it; see docs/hardware.md for the udev rule)"
        out.append(f"bus {dev.bus} address {dev.address} serial {serial_no}")
    return out


def serial_ports() -> list[str]:
    """Serial ports the OS lists, as 'device (description)' strings."""
    return [f"{p.device} ({p.description})" for p in serial.tools.list_ports.comports()]
