"""Landmark proposals on simulated frames, against the simulator's true landmark pixels.

Stated accuracy (RGB px of a 400×400 image, about 1 mm per px at the default 1 m set-up), over
two virtual subjects × the three default views, for every landmark visible in a view:

    nose tip ≤ 5, pupils ≤ 2, upper lip ≤ 5, lower lip / subnasale ≤ 9, nasion / glabella ≤ 7,
    mouth corners ≤ 18 (median ≤ 4), eye corners ≤ 16 (median ≤ 10), chin ≤ 22 (placed by
    anthropometry), crista philtri ≤ 6, mid-philtrum ≤ 6, sublabiale ≤ 6 (only where the
    labiomental fold is seen); orbitale ≤ 4, rhinion ≤ 8, supraglabella ≤ 6 (placed by the same
    anthropometric rules the simulator uses: this checks the placement through the range
    geometry, not the anatomy); metopion ≤ 6, and the points placed beside a found corner
    (lateral orbit ≤ 16, supra-M2 / occlusal line / sub-M2 ≤ 18) inherit that corner's error.
    tests/benchmarks/bench_landmark_proposer.py reports the full distribution.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.landmark_proposer import propose_landmarks
from simulator.world import SimWorld

MAX_PX = {"nose_tip": 5.0, "right_pupil": 2.0, "left_pupil": 2.0, "upper_lip_mid": 5.0, "lower_lip_mid": 9.0,
          "subnasale": 9.0, "nasion": 7.0, "glabella": 7.0, "right_mouth_corner": 18.0, "left_mouth_corner": 18.0,
          "right_eye_inner": 16.0, "right_eye_outer": 16.0, "left_eye_inner": 16.0, "left_eye_outer": 16.0,
          "chin": 22.0, "right_brow_inner": 26.0, "left_brow_inner": 26.0,
          "right_crista_philtri": 6.0, "left_crista_philtri": 6.0, "sublabiale": 6.0,
          "right_orbitale": 4.0, "left_orbitale": 4.0, "mid_philtrum": 6.0, "rhinion": 8.0, "supraglabella": 6.0,
          "metopion": 6.0, **{f"{side}_{name}": err for side in ("right", "left")
                              for name, err in (("lateral_orbit", 16.0), ("supra_m2", 18.0),
                                                ("occlusal_line", 18.0), ("sub_m2", 18.0))}}
ALWAYS = ("nose_tip", "subnasale", "upper_lip_mid", "lower_lip_mid", "mid_philtrum", "rhinion", "supraglabella")


@pytest.fixture(scope="module")
def views() -> list[tuple[float, dict, dict, dict]]:
    out = []
    for seed in (0, 1):
        w = SimWorld(seed=seed)
        cal = w.calibration()
        for angle in (45.0, 0.0, -45.0):
            w.set_table_angle(angle)
            cap = w.capture({})
            props = propose_landmarks(cap.range_mm, cap.rgb, cal.range_intrinsics, angle,
                                      cal.axis_point_mm, cal.axis_direction)
            out.append((angle, props, cap.truth.landmarks_px, cap.truth.landmark_visible))
        w.close()
    return out


@pytest.mark.slow
def test_proposals_are_within_the_stated_error(views: list) -> None:
    errors: dict[str, list[float]] = {}
    for angle, props, truth, visible in views:
        for name in ALWAYS:
            assert name in props, f"{name} not proposed at {angle:+.0f}°"
        if angle == 0.0:
            assert {"right_pupil", "left_pupil", "right_mouth_corner", "left_mouth_corner", "right_crista_philtri",
                    "left_crista_philtri", "right_orbitale", "left_orbitale", "sublabiale"} <= set(props)
        for name, p in props.items():
            assert visible.get(name), f"{name} proposed at {angle:+.0f}° but hidden there"
            assert 0.0 <= p.confidence <= 1.0
            tu, tv = truth[name]
            err = float(np.hypot(p.u - tu, p.v - tv))
            assert err <= MAX_PX[name], f"{name} at {angle:+.0f}°: {err:.1f} px from truth"
            errors.setdefault(name, []).append(err)
    mouth = errors["right_mouth_corner"] + errors["left_mouth_corner"]
    eyes = [e for n in ("right_eye_inner", "right_eye_outer", "left_eye_inner", "left_eye_outer")
            for e in errors.get(n, [])]
    assert np.median(mouth) <= 4.0 and np.median(eyes) <= 10.0


def test_no_face_gives_no_proposals() -> None:
    from pipeline.geometry import Intrinsics

    empty = np.full((200, 200), np.nan, dtype=np.float32)
    rgb = np.zeros((400, 400, 3), dtype=np.uint8)
    assert propose_landmarks(empty, rgb, Intrinsics.for_field_of_view(24.0), 0.0,
                             (0.0, 0.0, 1000.0), (0.0, -1.0, 0.0)) == {}
