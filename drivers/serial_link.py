"""Serial transport for line-oriented devices (the GRBL turntable): open by path or pyserial URL,
bounded line reads with timeouts, raw writes, detection of a lost port, and reopen.

A driver holds a :class:`SerialLink` (composition); the link knows nothing of GRBL.
"""

from __future__ import annotations

import contextlib
import errno
import os
import threading
import time

import serial

from drivers.errors import ConnectionLost, DeviceNotFound, DevicePermissionDenied, DeviceTimeout, ProtocolError

DEFAULT_BAUDRATE = 115200
MAX_LINE_BYTES = 256  # longer lines are discarded whole: memory stays bounded whatever arrives
_READ_SLICE_S = 0.05  # pyserial read timeout; read_line loops over slices until its own deadline


class SerialLink:
    """One serial port, 8N1, opened by path (``/dev/ttyACM0``) or pyserial URL (``socket://…``, ``rfc2217://…``)."""

    def __init__(self, url: str, *, baudrate: int = DEFAULT_BAUDRATE, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.url = url
        self.baudrate = baudrate
        self.max_line_bytes = max_line_bytes
        self._serial: serial.SerialBase | None = None
        self._buf = bytearray()
        self._discarding = False
        self._write_lock = threading.Lock()

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        """Open the port; raises DeviceNotFound or DevicePermissionDenied with what to do."""
        if self._serial is not None:
            return
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, bytesize=serial.EIGHTBITS,
                                         parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                         timeout=_READ_SLICE_S, write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            code = getattr(exc, "errno", None)
            if code in (errno.EACCES, errno.EPERM):
                raise DevicePermissionDenied(
                    f"no permission to open {self.url}: add your user to the 'dialout' group "
                    f"(sudo usermod -aG dialout $USER, then log in again); see docs/hardware.md") from exc
            raise DeviceNotFound(
                f"cannot open turntable port {self.url}: {exc}. Check the USB cable, that the Arduino shows "
                f"up as /dev/ttyACM* or /dev/ttyUSB* (ls /dev/serial/by-id), and the path you gave") from exc
        self._serial = port
        self._buf.clear()
        self._discarding = False

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):  # already gone with the device
                port.close()

    def reopen(self, timeout_s: float) -> None:
        """Close, then reopen until it works or ``timeout_s`` passes (a replugged board needs a moment)."""
        self.close()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.open()
                return
            except DeviceNotFound:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.1)

    def _port(self) -> serial.SerialBase:
        if self._serial is None:
            raise ConnectionLost(f"turntable port {self.url} is not open: call reconnect()")
        return self._serial

    def _lost(self, exc: BaseException) -> ConnectionLost:
        self.close()
        return ConnectionLost(f"turntable port {self.url} went away ({exc}); it was unplugged or lost power. "
                              f"Plug it back in and call reconnect()")

    def write(self, data: bytes) -> None:
        """Write raw bytes (command lines or single real-time bytes); safe from any thread."""
        port = self._port()
        with self._write_lock:
            try:
                port.write(data)
                port.flush()
            except serial.SerialTimeoutException as exc:
                raise DeviceTimeout(f"writing to {self.url} timed out: is the board's USB serial chip stuck? "
                                    f"Unplug and replug it") from exc
            except (serial.SerialException, OSError) as exc:
                raise self._lost(exc) from exc

    def discard_input(self) -> None:
        """Drop everything received and not yet read."""
        port = self._port()
        self._buf.clear()
        self._discarding = False
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from exc

    def read_line(self, timeout_s: float) -> bytes | None:
        """One line without its ``\\r\\n``, or None if none completes within ``timeout_s``.

        A line longer than ``max_line_bytes`` is dropped whole and reported as ProtocolError.
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            line = self._pop_line()
            if line is not None:
                return line
            port = self._port()
            try:
                waiting = port.in_waiting
                if waiting == 0 and time.monotonic() >= deadline:
                    return None  # a poll with nothing pending must not wait a read slice
                chunk = port.read(max(1, min(waiting, 4096)))
            except (serial.SerialException, OSError) as exc:
                raise self._lost(exc) from exc
            if chunk:
                self._take(chunk)
            elif time.monotonic() >= deadline:
                return None
            elif not os.path.exists(self.url) and "://" not in self.url:
                raise self._lost(FileNotFoundError(errno.ENOENT, "port disappeared", self.url))

    def _take(self, chunk: bytes) -> None:
        self._buf += chunk
        if not self._discarding and b"\n" not in chunk and len(self._buf) > self.max_line_bytes:
            self._buf.clear()
            self._discarding = True

    def _pop_line(self) -> bytes | None:
        while True:
            end = self._buf.find(b"\n")
            if end < 0:
                if self._discarding:
                    self._buf.clear()
                elif len(self._buf) > self.max_line_bytes:
                    self._buf.clear()
                    self._discarding = True
                return None
            line = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if self._discarding:
                self._discarding = False
                raise ProtocolError(f"discarded a line longer than {self.max_line_bytes} bytes from {self.url}")
            if len(line) > self.max_line_bytes:
                raise ProtocolError(f"discarded a line of {len(line)} bytes from {self.url}")
            return line[:-1] if line.endswith(b"\r") else line
