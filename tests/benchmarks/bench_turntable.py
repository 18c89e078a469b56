"""Turntable timing, printed as JSON: the 45° move at F3600 against the 0.92 s GRBL 1.1h reference,
the status poll rate the driver keeps, the raw '?' round trip, and the time from move command to
verified completion.

    python tests/benchmarks/bench_turntable.py                  # real-time pty GRBL emulator
    python tests/benchmarks/bench_turntable.py --port /dev/ttyACM0   # a real turntable (it will turn!)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from drivers import grbl
from drivers.turntable import Turntable, move_duration_s
from simulator.grbl_emulator import GrblEmulator

REFERENCE_45_DEG_S = 0.92


def measure(port: str, emu: GrblEmulator | None, moves: int) -> dict[str, object]:
    out: dict[str, object] = {}
    with Turntable.open(port) as t:
        s = t.settings
        out["settings"] = {"steps_per_deg": s.steps_per_deg, "max_rate_deg_per_min": s.max_rate_deg_per_min,
                           "accel_deg_per_s2": s.accel_deg_per_s2}
        out["ideal_45deg_F3600_s"] = move_duration_s(45.0, min(3600.0, s.max_rate_deg_per_min), s.accel_deg_per_s2)
        t.zero()
        done_s, emu_planned, emu_measured = [], [], []
        for i in range(moves):
            target = 45.0 if i % 2 == 0 else 0.0
            t0 = time.monotonic()
            t.move_to(target, feed_deg_per_min=3600)
            done_s.append(time.monotonic() - t0)
            if emu is not None:
                emu_planned.append(emu.moves[-1].planned_s)
                emu_measured.append(emu.moves[-1].measured_s)
        out["command_to_verified_done_s"] = {"median": statistics.median(done_s), "max": max(done_s),
                                             "samples": len(done_s)}
        if emu is not None:
            out["emulator_45deg_motion_s"] = {"planned": statistics.median(emu_planned),
                                              "measured_median": statistics.median(emu_measured),
                                              "reference": REFERENCE_45_DEG_S}
        polls = 15
        t0 = time.monotonic()
        for _ in range(polls):
            t.status()
        out["driver_status_poll_rate_hz"] = polls / (time.monotonic() - t0)
        out["driver_status_poll_limit_hz"] = 1.0 / t.poll_interval_s
        # Raw '?' round trip through the same link (no rate limit): what one report costs.
        link = t._link  # benchmark looks under the hood on purpose: the raw wire latency
        rtts = []
        for _ in range(20):
            time.sleep(0.2)  # keep GRBL's 5 Hz advice even here
            link.discard_input()
            t0 = time.monotonic()
            link.write(grbl.STATUS_QUERY)
            while True:
                line = link.read_line(1.0)
                if line is None or line.startswith(b"<"):
                    break
            rtts.append(time.monotonic() - t0)
        out["status_round_trip_ms"] = {"median": 1000 * statistics.median(rtts), "max": 1000 * max(rtts)}
        t.move_to(0.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--port", help="real turntable port or pyserial URL (default: real-time emulator)")
    ap.add_argument("--moves", type=int, default=4)
    args = ap.parse_args()
    if args.port:
        result = {"device": args.port, **measure(args.port, None, args.moves)}
    else:
        with GrblEmulator(time_scale=1.0) as emu:
            result = {"device": "pty GRBL 1.1h emulator, time_scale=1", **measure(emu.port, emu, args.moves)}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
