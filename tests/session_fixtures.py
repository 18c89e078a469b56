"""Small real sessions for the session-format tests: a plane seen at three turntable angles."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.geometry import Intrinsics
from pipeline.session_format import Calibration, SessionWriter, ViewCapture, utc_now

SCALE_MM = 1.0 / 64.0


def nominal_calibration() -> Calibration:
    return Calibration(
        range_intrinsics=Intrinsics.for_field_of_view(22.0),
        axis_point_mm=(0.0, 0.0, 1000.0),
        axis_direction=(0.0, -1.0, 0.0),
        id="calib-test-1",
        source="nominal",
        created=utc_now(),
        residuals={"axis_rms_mm": 0.0},
    )


def plane_view(name: str, angle_deg: float, seed: int) -> ViewCapture:
    """A tilted plane 1000 mm away with a missing disc, plus a textured RGB image."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:200, 0:200]
    depth_mm = 1000.0 + 0.2 * (u - 100) + 0.05 * (v - 100)
    offset = 488.0
    counts = np.round((depth_mm - offset) / SCALE_MM).astype(np.uint16)
    counts[(u - 60) ** 2 + (v - 120) ** 2 < 100] = 0
    rgb = rng.integers(0, 256, (400, 400, 3), dtype=np.uint8)
    return ViewCapture(name=name, planned_angle_deg=angle_deg, measured_angle_deg=angle_deg + 0.002,
                       range_counts=counts, range_scale_mm=SCALE_MM, range_offset_mm=offset, rgb=rgb,
                       scan_settings={"laser_power_pct": 80.0, "focus_mm": 1000.0}, quality={"valid_fraction": 0.99},
                       frame_sequence=seed)


def make_session(root: Path, views: int = 3) -> Path:
    plan = (("right45", 45.0), ("front", 0.0), ("left45", -45.0))
    with SessionWriter.create(root, "subject-007", {"scanner": "FACESCAN,VIVID-SIM,0001,1.0",
                                                    "turntable": "Grbl 1.1h ['$' for help]"},
                              nominal_calibration(), "0.1.0", session_id="test-session", plan=plan) as w:
        for i, (name, angle) in enumerate(plan[:views]):
            vid = w.add_view(plane_view(name, angle, i))
            w.set_landmarks(vid, {"nose_tip": (200.0, 190.5), "chin": (201.0, 330.0)}, "operator")
    return root
