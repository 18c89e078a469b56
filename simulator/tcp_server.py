"""The emulated scanner on a raw TCP socket (SCPI port 5025 convention).

In-process: ``server = serve_tcp(device)``; ``server.address``, ``server.uri``, ``server.shutdown()``.
As a process: ``python -m simulator.tcp_server --port 5025 [--target head|sphere|...] [--scan-time S]``
prints ``scanner listening on tcp://H:P`` and serves until SIGINT/SIGTERM.
Each connection gets its own SCPI parser and output queue; settings, error queue and
frames are the device's, shared by all connections.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import socketserver
import sys
import threading
from types import TracebackType

from simulator.scanner_device import VIVID_SCAN_TIME_S, FrameSource, ScannerDevice, ScpiSession

_MAX_LINE = 64 * 1024
_BIG_REPLY = 4096  # a reply this long is a frame block (target of disconnect_mid_frame)


class _Handler(socketserver.BaseRequestHandler):
    server: _Server

    def handle(self) -> None:
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = self.server.device.new_session()
        pending = bytearray()
        with self.server.lock:
            self.server.clients.add(sock)
        try:
            self._serve(sock, session, pending)
        finally:
            with self.server.lock:
                self.server.clients.discard(sock)

    def _serve(self, sock: socket.socket, session: ScpiSession, pending: bytearray) -> None:
        while not self.server.stopping.is_set():
            try:
                data = sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            pending += data
            while (nl := pending.find(b"\n")) >= 0:
                message = bytes(pending[:nl])
                del pending[:nl + 1]
                session.execute(message)
                while (reply := session.take_response(60.0)) is not None:
                    if not self._send(sock, reply):
                        return
            if len(pending) > _MAX_LINE:
                self.server.device.push_error(-363, "command line too long")
                pending.clear()

    def _send(self, sock: socket.socket, reply: bytes) -> bool:
        faults = self.server.device.faults
        try:
            if len(reply) > _BIG_REPLY and faults.disconnect_mid_frame:
                faults.disconnect_mid_frame = False
                sock.sendall(reply[:len(reply) // 2])
                sock.shutdown(socket.SHUT_RDWR)
                return False
            sock.sendall(reply)
        except OSError:
            return False
        return True


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False

    def __init__(self, address: tuple[str, int], device: ScannerDevice) -> None:
        self.device = device
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        self.clients: set[socket.socket] = set()
        super().__init__(address, _Handler)


class ScannerTcpServer:
    """A running TCP emulator. ``address`` is (host, port); stop with shutdown()."""

    def __init__(self, device: ScannerDevice, host: str, port: int) -> None:
        self.device = device
        self._server = _Server((host, port), device)
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        daemon=True, name="scanner-tcp")
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    @property
    def uri(self) -> str:
        host, port = self.address
        return f"tcp://{host}:{port}"

    def shutdown(self) -> None:
        self._server.stopping.set()
        self._server.shutdown()
        with self._server.lock:
            for sock in self._server.clients:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
        self._server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> ScannerTcpServer:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.shutdown()


def serve_tcp(device: ScannerDevice, host: str = "127.0.0.1", port: int = 0) -> ScannerTcpServer:
    """Serve ``device`` on host:port (port 0 picks a free one) from a background thread."""
    return ScannerTcpServer(device, host, port)


def _world(target: str, seed: int) -> FrameSource:
    try:
        from simulator.world import SimWorld
    except ImportError as exc:  # the optics simulator is a separate module
        raise SystemExit(f"simulator.world is not available ({exc}); cannot make frames") from exc
    world: FrameSource = SimWorld(seed, target=None if target == "head" else target)
    return world


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulator.tcp_server",
                                     description="Emulated VIVID-class scanner on a raw SCPI socket.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=5025, help="TCP port (0 = any free port)")
    parser.add_argument("--serial", default="VV000001")
    parser.add_argument("--scan-time", type=float, default=VIVID_SCAN_TIME_S, help="seconds per scan")
    parser.add_argument("--target", choices=("head", "sphere", "checkerboard", "plane"), default="head",
                        help="what the simulated scanner looks at (simulator.world.SimWorld)")
    parser.add_argument("--seed", type=int, default=0, help="virtual subject seed")
    args = parser.parse_args(argv)
    device = ScannerDevice(_world(args.target, args.seed), serial=args.serial, scan_time_s=args.scan_time)
    try:
        server = serve_tcp(device, args.host, args.port)
    except OSError as exc:
        print(f"cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    print(f"scanner listening on {server.uri}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with contextlib.suppress(KeyboardInterrupt):
        stop.wait()
    server.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
