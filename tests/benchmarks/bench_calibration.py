"""Turntable-axis calibration accuracy on the simulated rig with a perturbed (seeded) set-up.

For each seed the simulator's true axis is moved off the nominal one (calibration_error=1:
point σ 2 mm, tilt σ 0.3°, focal length σ 0.3 %); `station calibrate`'s measurement then runs
through the real drivers and emulators. Prints JSON: per seed and worst case, the fitted axis
against the truth and the residuals. Run: python tests/benchmarks/bench_calibration.py [N_SEEDS]
"""

from __future__ import annotations

import io
import json
import sys
import time

import numpy as np

from pipeline.geometry import Intrinsics
from station.cmd_calibrate import DEFAULT_ANGLES, CalibrationLimits, measure
from station.config import StationConfig
from station.progress import OperatorUI
from station.sim_rig import start_rig


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    rows = []
    for seed in range(n):
        t0 = time.perf_counter()
        with start_rig(seed=seed, target="sphere", time_scale=50.0, calibration_error=1.0) as rig:
            scanner, table = rig.open_scanner(), rig.open_turntable()
            try:
                scanner.configure(**StationConfig().scan_settings)
                table.zero()
                run = measure(scanner, table, OperatorUI(False, out=io.StringIO()),
                              Intrinsics.for_field_of_view(24.0), angles=DEFAULT_ANGLES, sphere_radius_mm=60.0,
                              board=(9, 7), square_mm=25.0, place_target=rig.place_target,
                              limits=CalibrationLimits(), source="bench")
            finally:
                scanner.close()
                table.close()
            err = rig.axis_errors(run.calibration)
            offset = float(np.linalg.norm(rig.world.axis_point_mm - rig.world.nominal_axis_point_mm))
        rows.append({"seed": seed, "nominal_axis_offset_mm": round(offset, 3),
                     **{k: round(v, 4) for k, v in err.items()},
                     **{k: round(v, 4) for k, v in run.calibration.residuals.items()},
                     "passed": not run.failures, "seconds": round(time.perf_counter() - t0, 2)})
    worst = {k: max(abs(r[k]) for r in rows) for k in ("axis_point_error_mm", "axis_direction_error_deg",
                                                         "axis_radial_rms_mm", "sphere_fit_rms_mm")}
    print(json.dumps({"seeds": n, "worst": worst, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
