"""The message-level transport a SCPI instrument driver talks through.

A Link moves whole IEEE 488.2 messages: one program message out, one response message in.
Implementations: drivers.usbtmc_link.UsbtmcLink (USBTMC over pyusb) and
drivers.tcp_link.TcpLink (raw socket, port 5025). Every method takes a timeout in seconds
and raises only drivers.errors types.
"""

from __future__ import annotations

from typing import Protocol


class Link(Protocol):
    @property
    def description(self) -> str:
        """Where the link goes, for messages (``usb://1209:FACE/SN``, ``tcp://host:5025``)."""
        ...

    def write(self, message: bytes, timeout_s: float) -> None:
        """Send one complete program message (newline-terminated)."""
        ...

    def read(self, timeout_s: float, max_bytes: int) -> memoryview:
        """Receive one complete response message, its final newline stripped.

        A response that is a definite-length block (``#<n><len>...``) is read to its
        declared end even if it contains newlines. The view is valid until the next call.
        Raises ProtocolError if the message would exceed ``max_bytes``.
        """
        ...

    def clear(self, timeout_s: float) -> None:
        """Device clear: discard any partial message in both directions so the next
        query starts clean (USBTMC INITIATE_CLEAR; TCP reconnect)."""
        ...

    def close(self) -> None:
        ...
