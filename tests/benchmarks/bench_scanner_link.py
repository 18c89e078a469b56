"""Time from trigger to both frames validated (header, CRC32, sequence), over the pyusb-backend
emulator and over the TCP emulator, with the emulated scan time set to 0.

    python tests/benchmarks/bench_scanner_link.py [--scans 50]

Prints JSON: per transport the median and p95 of Scanner.scan() in ms, and the bar
(20 ms pyusb backend, 5 ms TCP). TCP is measured with the emulator in this process (sharing
the GIL with the driver) and in a separate process (as `station simulate` runs it).
The scene is cached, so the device's capture is a lookup plus the firmware-side encoding
(quantise + CRC), which stays in the figure.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.scanner import Scanner  # noqa: E402
from simulator.scanner_device import ScannerDevice  # noqa: E402
from tests.scanner_scenes import SphereWallScene, emulated_scanner  # noqa: E402

BARS_MS = {"usb": 20.0, "tcp": 5.0}


def measure(sc: Scanner, scans: int) -> list[float]:
    sc.scan()  # render the scene once and warm the path
    times = []
    for _ in range(scans):
        t0 = time.perf_counter()
        result = sc.scan()
        times.append((time.perf_counter() - t0) * 1000)
        assert result.range.valid.any()
    return times


def p95(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(0.95 * (len(ordered) - 1))))]


_SERVER = """
import sys
sys.path.insert(0, {root!r})
import threading
from simulator.scanner_device import ScannerDevice
from simulator.tcp_server import serve_tcp
from tests.scanner_scenes import SphereWallScene
server = serve_tcp(ScannerDevice(SphereWallScene(), scan_time_s=0.0))
print(server.uri, flush=True)
sys.stdin.read()
server.shutdown()
"""


def measure_separate_process(scans: int) -> list[float]:
    """The TCP emulator in its own process, as `station simulate` runs it (no shared GIL)."""
    root = str(Path(__file__).resolve().parents[2])
    proc = subprocess.Popen([sys.executable, "-c", _SERVER.format(root=root)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        uri = proc.stdout.readline().strip()
        with Scanner.open(uri, timeout_s=5.0) as sc:
            return measure(sc, scans)
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(timeout=10)


def summary(times: list[float], bar: float) -> dict[str, object]:
    median = statistics.median(times)
    return {"median_ms": round(median, 3), "p95_ms": round(p95(times), 3), "min_ms": round(min(times), 3),
            "bar_ms": bar, "meets_bar": median < bar}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scans", type=int, default=50)
    args = parser.parse_args()
    report: dict[str, object] = {"benchmark": "scanner_link", "scans": args.scans,
                                 "frame_bytes": 200 * 200 * 2 + 400 * 400 * 3 + 2 * 128}
    for transport in ("usb", "tcp"):
        with emulated_scanner(transport, ScannerDevice(SphereWallScene(), scan_time_s=0.0), timeout_s=5.0) as sc:
            report["pyusb_backend" if transport == "usb" else "tcp_in_process"] = summary(
                measure(sc, args.scans), BARS_MS[transport])
    report["tcp_separate_process"] = summary(measure_separate_process(args.scans), BARS_MS["tcp"])
    ok = all(bool(v["meets_bar"]) for v in report.values() if isinstance(v, dict))
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
