"""Host checks the station's doctor needs from the driver layer: libusb, USB matches, serial ports."""

from __future__ import annotations

from dataclasses import dataclass

import libusb_package
import serial.tools.list_ports
import usb.backend.libusb1
import usb.core
import usb.util

# The scanner's pid.codes-style identity (docs/scanner-protocol.md).
SCANNER_VID = 0x1209
SCANNER_PID = 0xFACE


@dataclass(frozen=True)
class UsbBackendInfo:
    """Which libusb pyusb will use; ``library`` is the path or None when none loads."""

    library: str | None
    backend: str


def usb_backend_info() -> UsbBackendInfo:
    """Probe libusb-package's bundled libusb-1.0, as the scanner driver uses it by default."""
    path = libusb_package.get_library_path()
    backend = usb.backend.libusb1.get_backend(find_library=libusb_package.find_library)
    if backend is None:
        return UsbBackendInfo(None, "none")
    return UsbBackendInfo(str(path) if path else "system libusb-1.0", f"{type(backend).__module__}")


def matching_usb_devices() -> list[str]:
    """USB devices with the scanner's VID:PID, as 'bus B address A serial S' strings."""
    backend = usb.backend.libusb1.get_backend(find_library=libusb_package.find_library)
    if backend is None:
        return []
    found = usb.core.find(find_all=True, idVendor=SCANNER_VID, idProduct=SCANNER_PID, backend=backend)
    out = []
    for dev in found or []:
        try:
            serial_no = usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else "?"
        except (usb.core.USBError, ValueError, NotImplementedError):
            serial_no = "? (no permission to read; see docs/hardware.md for the udev rule)"
        out.append(f"bus {dev.bus} address {dev.address} serial {serial_no}")
    return out


def serial_ports() -> list[str]:
    """Serial ports the OS lists, as 'device (description)' strings."""
    return [f"{p.device} ({p.description})" for p in serial.tools.list_ports.comports()]
