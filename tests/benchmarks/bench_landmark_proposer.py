"""Landmark proposer accuracy on simulated views: pixel error against the simulator's truth.

Prints JSON: per landmark, how often it was proposed when visible, and the median / 90th
percentile / max error in RGB pixels (400×400 images, ~1 mm per pixel at the default set-up);
and which canonical landmarks (pipeline.landmarks) the proposer never gives, left to the operator.
Run: python tests/benchmarks/bench_landmark_proposer.py [N_SEEDS]
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from pipeline.landmark_proposer import propose_landmarks
from pipeline.landmarks import LANDMARKS
from simulator.world import SimWorld


def main() -> None:
    n_seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    errors: dict[str, list[float]] = {}
    visible: dict[str, int] = {}
    false_pos: dict[str, int] = {}
    t_total, n_views = 0.0, 0
    for seed in range(n_seeds):
        w = SimWorld(seed=seed)
        cal = w.calibration()
        for angle in (45.0, 0.0, -45.0):
            w.set_table_angle(angle)
            cap = w.capture({})
            t0 = time.perf_counter()
            props = propose_landmarks(cap.range_mm, cap.rgb, cal.range_intrinsics, angle,
                                      cal.axis_point_mm, cal.axis_direction)
            t_total += time.perf_counter() - t0
            n_views += 1
            truth, vis = cap.truth.landmarks_px, cap.truth.landmark_visible
            for name, ok in vis.items():
                if ok:
                    visible[name] = visible.get(name, 0) + 1
            for name, p in props.items():
                if vis.get(name):
                    tu, tv = truth[name]
                    errors.setdefault(name, []).append(float(np.hypot(p.u - tu, p.v - tv)))
                else:
                    false_pos[name] = false_pos.get(name, 0) + 1
        w.close()
    report = {
        "seeds": n_seeds, "views": n_views, "ms_per_view": round(1000 * t_total / n_views, 1),
        "landmarks": {
            name: {"proposed_when_visible": f"{len(errors.get(name, []))}/{visible[name]}",
                   "median_px": round(float(np.median(errors[name])), 2) if name in errors else None,
                   "p90_px": round(float(np.percentile(errors[name], 90)), 2) if name in errors else None,
                   "max_px": round(float(np.max(errors[name])), 2) if name in errors else None,
                   "proposed_when_hidden": false_pos.get(name, 0)}
            for name in sorted(visible)},
        "proposed_names": len(errors),
        "left_to_operator": [n for n in LANDMARKS if n not in errors],
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
