"""``station calibrate`` on the simulated rig: the fitted axis against the simulator's truth, the stored
file, and a capture session that records it."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import Intrinsics
from pipeline.session_format import Calibration, read_session
from station.cli import main
from station.cmd_calibrate import DEFAULT_ANGLES, CalibrationLimits, measure
from station.cmd_capture import run_capture
from station.config import StationConfig, load_config
from station.progress import OperatorUI
from station.sim_rig import start_rig

pytestmark = pytest.mark.usefixtures("sim_head_cache")


@pytest.mark.slow
def test_calibration_recovers_a_perturbed_set_up() -> None:
    """The true axis is off the nominal one by a seeded few mm and tenths of a degree."""
    with start_rig(seed=4, target="sphere", time_scale=50.0, calibration_error=1.5) as rig:
        scanner, table = rig.open_scanner(), rig.open_turntable()
        try:
            scanner.configure(**StationConfig().scan_settings)
            table.zero()
            run = measure(scanner, table, OperatorUI(False, out=io.StringIO()), Intrinsics.for_field_of_view(24.0),
                          angles=DEFAULT_ANGLES, sphere_radius_mm=60.0, board=(9, 7), square_mm=25.0,
                          place_target=rig.place_target, limits=CalibrationLimits(), source="test")
        finally:
            scanner.close()
            table.close()
        err = rig.axis_errors(run.calibration)
        nominal = np.linalg.norm(rig.world.axis_point_mm - rig.world.nominal_axis_point_mm)
        nominal_focal_pct = 100.0 * (Intrinsics.for_field_of_view(24.0).fx / rig.world.intrinsics.fx - 1.0)
    assert nominal > 1.0  # the perturbation is real
    assert err["axis_point_error_mm"] < 0.3 and err["axis_direction_error_deg"] < 0.1
    assert run.axis.radial_rms_mm < 0.1 and run.axis.angle_rms_deg < 0.05
    assert run.target is not None and run.target.corners_found == 63
    # The nominal focal length is off by the simulated error: the board's square size shows it,
    # and the refined focal length removes most of it.
    assert abs(run.target.square_size_error_mm / 25.0 * 100 + nominal_focal_pct) < 0.2
    assert abs(err["focal_length_error_pct"]) < 0.15


@pytest.mark.slow
def test_calibrate_command_writes_a_versioned_file_that_sessions_record(tmp_path: Path) -> None:
    out = tmp_path / "calib.json"
    code = main(["calibrate", "--simulate", "--non-interactive", "--time-scale", "50", "--out", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["version"] == 1 and doc["id"].startswith("calib-") and doc["created"].endswith("Z")
    assert doc["passed"] is True and doc["failures"] == []
    assert {"sphere_fit_rms_mm", "axis_radial_rms_mm", "axis_angle_rms_deg", "target_reprojection_rms_px",
            "target_square_size_error_mm"} <= set(doc["residuals"])
    assert doc["measurements"]["simulator_truth"]["axis_point_error_mm"] < 0.3
    cal = Calibration.from_dict(doc)

    cfg_file = tmp_path / "station.json"
    cfg_file.write_text(json.dumps({"calibration_file": "calib.json", "settle_s": 0.0,
                                    "views": [{"name": "front", "angle_deg": 0}]}))
    res = run_capture(load_config(cfg_file), tmp_path / "s", simulate=True, sim_options={"time_scale": 50.0},
                      ui=OperatorUI(False, out=io.StringIO()))
    assert res.complete
    s = read_session(tmp_path / "s")
    assert s.calibration.id == cal.id and s.calibration.source == "station calibrate (simulated)"
    assert s.calibration.residuals == cal.residuals
