"""Benchmark: time to synthesise one scan (200×200 range + 400×400 RGB) at default settings.

Usage: python tests/benchmarks/bench_simulator.py [--scans N] [--seed S]
Prints JSON: ms per scan (median, p95) and the median of each stage (camera pass, laser pass,
visibility, range effects, RGB effects), plus the subject's triangle count and build time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from simulator.sessions import write_simulated_session
from simulator.world import SimWorld


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=45)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    world = SimWorld(args.seed)
    build_s = time.perf_counter() - t0
    angles = (45.0, 0.0, -45.0)
    for a in angles:                      # warm-up: context, shader compile, upload
        world.set_table_angle(a)
        world.capture({})
    totals, stages = [], {}
    for i in range(args.scans):
        world.set_table_angle(angles[i % 3])
        t = time.perf_counter()
        cap = world.capture({})
        totals.append((time.perf_counter() - t) * 1e3)
        for k, v in cap.truth.timings_ms.items():
            stages.setdefault(k, []).append(v)
    world.close()
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        write_simulated_session(Path(d) / "s", seed=args.seed)
        session_s = time.perf_counter() - t
    assert world.head is not None
    print(json.dumps({
        "benchmark": "simulator scan (range 200x200 + RGB 400x400), default settings",
        "scans": args.scans,
        "ms_per_scan_median": round(float(np.median(totals)), 2),
        "ms_per_scan_p95": round(float(np.percentile(totals, 95)), 2),
        "stage_ms_median": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
        "triangles": int(len(world.head.faces)),
        "subject_build_s": round(build_s, 3),
        "three_view_session_write_s": round(session_s, 3),
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }, indent=2))


if __name__ == "__main__":
    main()
