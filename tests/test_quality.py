"""Quality gates on synthetic range images of known geometry (an ellipsoid 'head')."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from pipeline.geometry import Intrinsics
from simulator.world import SimWorld
from station.quality import (
    GateThresholds,
    depth_noise_mm,
    evaluate_view,
    face_region,
    largest_hole_mm2,
    subject_motion_mm,
)

K = Intrinsics.for_field_of_view(24.0)
TH = GateThresholds()


def ellipsoid_depth(center: tuple[float, float, float] = (0.0, 0.0, 1000.0),
                    axes: tuple[float, float, float] = (80.0, 110.0, 90.0)) -> np.ndarray:
    """Ray-cast depth (mm, NaN = miss) of an axis-aligned ellipsoid seen by K."""
    v, u = np.mgrid[0:200, 0:200].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    a = np.asarray(axes)
    c = np.asarray(center)
    dd = d / a
    cc = c / a
    A = (dd * dd).sum(-1)
    B = -2.0 * (dd * cc).sum(-1)
    C = (cc * cc).sum() - 1.0
    disc = B * B - 4 * A * C
    t = (-B - np.sqrt(np.maximum(disc, 0.0))) / (2 * A)
    z = np.where(disc > 0, t, np.nan)  # d has unit z, so t is the depth
    return z.astype(np.float32)


def grey_rgb(level: int = 128) -> np.ndarray:
    return np.full((400, 400, 3), level, dtype=np.uint8)


def test_clean_view_passes_every_gate() -> None:
    z = ellipsoid_depth()
    rep = evaluate_view(z, grey_rgb(), K, focus_mm=1000.0, th=TH, rescan_mm=z.copy())
    assert rep.passed, rep.reason()
    assert rep.gate("valid_fraction").value == pytest.approx(1.0)
    assert rep.gate("largest_hole").value == 0.0
    assert rep.gate("motion").value < 0.05
    assert 905.0 < rep.median_depth_mm < 940.0


def test_hole_area_is_measured_in_mm2() -> None:
    z = ellipsoid_depth()
    zc = float(z[100, 100])
    z[95:105, 90:102] = np.nan  # 10 × 12 px interior hole near the apex
    comp, region = face_region(z, K, TH)
    area = largest_hole_mm2(z, comp, region, K)
    expected = 120 * (zc / K.fx) * (zc / K.fy)
    assert area == pytest.approx(expected, rel=0.02)
    rep = evaluate_view(z, grey_rgb(), K, 1000.0, GateThresholds(max_hole_mm2=expected / 2))
    assert not rep.gate("largest_hole").passed
    assert "hole of" in rep.gate("largest_hole").reason
    assert rep.gate("valid_fraction").value == pytest.approx(1 - 120 / region.sum(), abs=1e-9)


def test_holes_open_to_the_border_are_not_interior() -> None:
    z = ellipsoid_depth()
    comp, _ = face_region(z, K, TH)
    rows = np.where(comp.any(axis=1))[0]
    z[rows[0]:rows[0] + 8, :] = np.nan  # cut the top off: a notch, not a hole
    comp, region = face_region(z, K, TH)
    assert largest_hole_mm2(z, comp, region, K) == 0.0


@pytest.mark.parametrize("sigma", [0.1, 0.3, 0.8])
def test_noise_estimate_recovers_sigma(sigma: float) -> None:
    rng = np.random.default_rng(1)
    z = ellipsoid_depth()
    zn = (z + rng.normal(0, sigma, z.shape)).astype(np.float32)
    comp, _ = face_region(zn, K, TH)
    est = depth_noise_mm(zn, comp)
    assert est == pytest.approx(sigma, rel=0.15)


@pytest.mark.parametrize("shift", [(0.0, 0.0, 4.0), (4.0, 0.0, 0.0), (0.0, -3.0, 2.0)])
def test_motion_between_scan_and_rescan(shift: tuple[float, float, float]) -> None:
    z0 = ellipsoid_depth()
    z1 = ellipsoid_depth(center=(shift[0], shift[1], 1000.0 + shift[2]))
    comp, _ = face_region(z0, K, TH)
    m = subject_motion_mm(z0, z1, comp, K)
    assert m == pytest.approx(float(np.linalg.norm(shift)), abs=0.6)
    rep = evaluate_view(z0, grey_rgb(), K, 1000.0, TH, rescan_mm=z1)
    assert not rep.gate("motion").passed
    assert rep.gate("motion").reason.startswith("the subject moved")


def test_motion_during_the_sweep_is_seen_in_one_band() -> None:
    """The stripe sweeps across columns: a subject who moves half-way shows it in the later columns only."""
    z0 = ellipsoid_depth()
    moved = ellipsoid_depth(center=(0.0, 0.0, 1003.0))
    z1 = z0.copy()
    z1[:, 100:] = moved[:, 100:]
    comp, _ = face_region(z0, K, TH)
    assert subject_motion_mm(z0, z1, comp, K) == pytest.approx(3.0, abs=0.4)


def test_standoff_and_focus() -> None:
    far = ellipsoid_depth(center=(0.0, 0.0, 1600.0))
    rep = evaluate_view(far, grey_rgb(), K, focus_mm=1000.0, th=TH)
    assert not rep.gate("standoff").passed and "closer" in rep.gate("standoff").reason
    assert not rep.gate("focus").passed
    rep2 = evaluate_view(far, grey_rgb(), K, focus_mm=1500.0,
                         th=GateThresholds(standoff_max_mm=1700.0))
    assert rep2.gate("standoff").passed and rep2.gate("focus").passed


def test_exposure_clipping() -> None:
    z = ellipsoid_depth()
    rgb = grey_rgb()
    rgb[150:250, 150:250] = 255  # a saturated patch in the middle of the face
    rep = evaluate_view(z, rgb, K, 1000.0, TH)
    g = rep.gate("exposure")
    assert not g.passed and "over-exposed" in g.reason
    assert g.value > 0.1


def test_no_face_fails_every_gate_with_one_reason() -> None:
    z = np.full((200, 200), np.nan, dtype=np.float32)
    rep = evaluate_view(z, grey_rgb(), K, 1000.0, TH)
    assert not rep.passed
    assert all("no face was seen" in g.reason for g in rep.gates)
    d = rep.to_dict()
    assert d["passed"] is False and d["gates"]["standoff"]["value"] is None


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld(seed=0)
    yield w
    w.close()


@pytest.mark.slow
@pytest.mark.parametrize(("settings", "failing", "words"), [
    ({}, set(), ""),
    ({"laser_power_pct": 15.0}, {"valid_fraction", "standoff"}, "laser power"),
    ({"focus_mm": 1400.0}, {"focus"}, "the focus is set to 1400 mm but the face is at"),
    ({"exposure_ms": 60.0}, {"exposure"}, "over-exposed"),
    ({"exposure_ms": 0.5}, {"exposure"}, "under-exposed"),
])
def test_gates_on_simulated_scans(world: SimWorld, settings: dict, failing: set, words: str) -> None:
    """The simulator's own optics: default settings pass; bad laser, focus or exposure fail the right gate."""
    world.set_table_angle(0.0)
    cap = world.capture(settings)
    again = world.capture(settings)
    rep = evaluate_view(cap.range_mm, cap.rgb, world.intrinsics, settings.get("focus_mm", 1000.0), TH, again.range_mm)
    assert failing <= {g.name for g in rep.failures()}
    assert rep.passed == (not failing)
    assert words in rep.reason()
