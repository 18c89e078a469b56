"""Raw-socket SCPI link (the LXI "port 5025" convention): newline-terminated messages.

A block reply (``#<n><len><data>\\n``) is read to its declared length with recv_into a
buffer made once, so a frame costs no per-byte work. A raw socket has no device-clear
message, so clear() reconnects: the device starts every connection with an empty parser.
"""

from __future__ import annotations

import socket
import time

from drivers import scpi
from drivers.errors import ConnectionLost, DeviceNotFound, DeviceTimeout, ProtocolError

DEFAULT_PORT = 5025
_BUFFER_SIZE = scpi.MAX_BLOCK_SIZE + 64


class TcpLink:
    """One TCP connection to a SCPI device. Implements drivers.link.Link."""

    def __init__(self, host: str, port: int, sock: socket.socket) -> None:
        self._host, self._port = host, port
        self._sock: socket.socket | None = sock
        self._buf = bytearray(_BUFFER_SIZE)
        self._view = memoryview(self._buf)
        self._have = 0  # bytes held in _buf
        self._consumed = 0  # bytes of the last returned message (+ terminator) to drop

    @classmethod
    def open(cls, host: str, port: int = DEFAULT_PORT, *, timeout_s: float = 2.0) -> TcpLink:
        return cls(host, port, _connect(host, port, timeout_s))

    @property
    def description(self) -> str:
        return f"tcp://{self._host}:{self._port}"

    def write(self, message: bytes, timeout_s: float) -> None:
        sock = self._socket()
        sock.settimeout(timeout_s)
        try:
            sock.sendall(message)
        except TimeoutError as exc:
            self._reset_quietly()
            raise DeviceTimeout(f"{self.description}: the device did not accept a command within "
                                f"{timeout_s:.3g} s; reconnected") from exc
        except OSError as exc:
            self._drop()
            raise ConnectionLost(f"{self.description}: connection lost while sending ({exc}); "
                                 "check the network and reopen the scanner") from exc

    def read(self, timeout_s: float, max_bytes: int) -> memoryview:
        deadline = time.monotonic() + timeout_s
        if max_bytes + 1 > len(self._buf):
            self._buf.extend(bytes(max_bytes + 1 - len(self._buf)))
            self._view = memoryview(self._buf)
        self._discard_consumed()
        scanned = 0
        while True:
            end = self._message_end(max_bytes, scanned)
            if end is not None:
                self._consumed = end + 1
                return self._view[:end]
            scanned = self._have
            # Read exactly the rest of a block whose length is known, else what is available.
            want = self._block_need() - self._have if self._buf[0:1] == b"#" else 0
            self._recv(deadline, timeout_s, want if want > 0 else len(self._buf) - self._have)

    def clear(self, timeout_s: float) -> None:
        """Reconnect: drops any half-read reply and the device's half-parsed input."""
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._have = self._consumed = 0
        self._sock = _connect(self._host, self._port, timeout_s)

    def close(self) -> None:
        self._drop()

    # ---- internals --------------------------------------------------------------------

    def _socket(self) -> socket.socket:
        if self._sock is None:
            raise ConnectionLost(f"{self.description}: the connection is closed; reopen the scanner")
        return self._sock

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None

    def _reset_quietly(self) -> None:
        try:
            self.clear(1.0)
        except (ConnectionLost, DeviceNotFound, DeviceTimeout):
            self._drop()

    def _discard_consumed(self) -> None:
        if self._consumed:
            rest = self._have - self._consumed
            if rest:
                self._buf[:rest] = self._buf[self._consumed:self._have]
            self._have, self._consumed = rest, 0

    def _block_need(self) -> int:
        head = scpi.parse_block_header(self._view[:self._have], len(self._buf) - 16)
        return 0 if head is None else head.end + 1

    def _message_end(self, max_bytes: int, scanned: int) -> int | None:
        """Index of the terminating newline of the message in the buffer, or None."""
        if self._have == 0:
            return None
        if self._buf[0] == 0x23:  # '#': a definite-length block, newlines allowed inside
            try:
                head = scpi.parse_block_header(self._view[:self._have], max_bytes)
            except ProtocolError as exc:
                self._reset_quietly()
                raise ProtocolError(f"{self.description}: {exc}") from exc
            if head is None or self._have <= head.end:
                return None
            if self._buf[head.end] != 0x0A:
                self._reset_quietly()
                raise ProtocolError(f"{self.description}: block not followed by a newline "
                                    f"(got {bytes(self._buf[head.end:head.end + 1])!r})")
            return head.end
        nl = self._buf.find(b"\n", scanned, self._have)
        if nl >= 0:
            return nl
        if self._have > max_bytes:
            self._reset_quietly()
            raise ProtocolError(f"{self.description}: reply longer than {max_bytes} bytes without a newline")
        return None

    def _recv(self, deadline: float, timeout_s: float, want: int) -> None:
        sock = self._socket()
        remaining = deadline - time.monotonic()
        if remaining <= 0 or want <= 0:
            self._reset_quietly()
            raise DeviceTimeout(f"{self.description}: no complete reply within {timeout_s:.3g} s; reconnected")
        sock.settimeout(remaining)
        try:
            n = sock.recv_into(self._view[self._have:self._have + want])
        except TimeoutError as exc:
            self._reset_quietly()
            raise DeviceTimeout(f"{self.description}: no complete reply within {timeout_s:.3g} s; "
                                "reconnected") from exc
        except OSError as exc:
            self._drop()
            raise ConnectionLost(f"{self.description}: connection lost while reading ({exc}); "
                                 "check the network and reopen the scanner") from exc
        if n == 0:
            self._drop()
            raise ConnectionLost(f"{self.description}: the device closed the connection in the middle "
                                 "of a reply; check it, then reopen the scanner")
        self._have += n


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError as exc:
        raise DeviceNotFound(f"no scanner listening on tcp://{host}:{port} (connection refused); "
                             "check the address and that the device or `station simulate` runs") from exc
    except TimeoutError as exc:
        raise DeviceTimeout(f"tcp://{host}:{port}: connection not established within {timeout_s:.3g} s; "
                            "check the address and network") from exc
    except OSError as exc:
        raise DeviceNotFound(f"cannot reach tcp://{host}:{port}: {exc}; check the address") from exc
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock
