"""Calibration fits on synthetic geometry whose truth is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry import Intrinsics, pixel_rays, rot_y
from station.calibration_fit import (
    FitError,
    check_planar_target,
    fit_circle_3d,
    fit_sphere,
    fit_turntable_axis,
    sphere_points,
)

K = Intrinsics.for_field_of_view(24.0)


def sphere_range(center: np.ndarray, radius: float, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Ray-cast depth image of a sphere (mm, NaN = miss), optional Gaussian depth noise."""
    v, u = np.mgrid[0:200, 0:200].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    A = (d * d).sum(-1)
    B = -2 * (d @ center)
    C = center @ center - radius ** 2
    disc = B * B - 4 * A * C
    z = np.where(disc > 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.nan)
    z += np.random.default_rng(seed).normal(0, noise, z.shape) if noise else 0.0
    return z.astype(np.float32)


def test_sphere_fit_recovers_centre_and_radius_from_a_cap() -> None:
    c = np.array([20.0, -35.0, 980.0])
    z = sphere_range(c, 50.0, noise=0.1)
    pts = sphere_points(z, K)
    free = fit_sphere(pts)
    assert free.radius_mm == pytest.approx(50.0, abs=0.5)
    assert np.linalg.norm(free.center_mm - c) < 0.6
    known = fit_sphere(pts, radius_mm=50.0)
    assert np.linalg.norm(known.center_mm - c) < 0.15
    assert known.rms_mm == pytest.approx(0.1, rel=0.3)


def test_sphere_fit_rejects_outliers() -> None:
    c = np.array([0.0, 0.0, 1000.0])
    z = sphere_range(c, 50.0, noise=0.05)
    z[100:103, 100:103] -= 15.0  # a spike cluster towards the scanner
    fit = fit_sphere(sphere_points(z, K), radius_mm=50.0)
    assert np.linalg.norm(fit.center_mm - c) < 0.1
    assert fit.n_points < int(np.isfinite(z).sum())


def _axis_truth() -> tuple[np.ndarray, np.ndarray]:
    d = np.array([0.03, -1.0, 0.02])
    return np.array([5.0, 40.0, 1010.0]), d / np.linalg.norm(d)


def _centres_on_axis(angles: np.ndarray, point: np.ndarray, direction: np.ndarray,
                     offset_mm: np.ndarray, noise: float, seed: int = 3) -> np.ndarray:
    """Sphere centres: a point fixed to the table, rotated by each angle about the axis (Rodrigues)."""
    rng = np.random.default_rng(seed)
    out = []
    for a in np.radians(angles):
        k = direction
        v = offset_mm
        v_rot = v * np.cos(a) + np.cross(k, v) * np.sin(a) + k * (k @ v) * (1 - np.cos(a))
        out.append(point + v_rot + rng.normal(0, noise, 3))
    return np.array(out)


def test_axis_fit_recovers_a_tilted_axis() -> None:
    point, direction = _axis_truth()
    angles = np.array([-60.0, -30.0, 0.0, 30.0, 60.0, 90.0])
    offset = np.array([0.0, 10.0, -120.0])
    centres = _centres_on_axis(angles, point, direction, offset, noise=0.05)
    fit = fit_turntable_axis(centres, angles)
    assert np.degrees(np.arccos(abs(fit.direction @ direction))) < 0.2
    assert fit.direction[1] < 0  # up is scanner −Y
    # The fitted point lies on the true axis (compare perpendicular distance).
    w = fit.point_mm - point
    assert np.linalg.norm(w - (w @ direction) * direction) < 0.2
    radius = np.sqrt(offset @ offset - (offset @ direction) ** 2)
    assert fit.circle_radius_mm == pytest.approx(radius, abs=0.2)
    assert fit.angle_rms_deg < 0.1 and fit.plane_rms_mm < 0.1


def test_axis_fit_detects_inverted_rotation_and_too_few_angles() -> None:
    point, direction = _axis_truth()
    angles = np.array([-45.0, 0.0, 45.0])
    centres = _centres_on_axis(angles, point, direction, np.array([0.0, 0.0, -100.0]), noise=0.0)
    with pytest.raises(FitError, match="inverted"):
        fit_turntable_axis(centres, -angles)
    with pytest.raises(FitError, match="3 or more"):
        fit_circle_3d(centres[:2])


def render_board(pattern: tuple[int, int], square: float, R: np.ndarray, t: np.ndarray) -> tuple:
    """Checkerboard (cols × rows inner corners) on plane z=0 of the board frame, pose p = R b + t.

    Returns (range_mm 200×200, rgb 400×400) rendered by exact ray–plane intersection,
    4×4 supersampled in RGB so corners are sub-pixel accurate.
    """
    n = R[:, 2]
    cols, rows = pattern

    def board_coords(uv: np.ndarray, Kx: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        rays = pixel_rays(uv, Kx)
        s = (t @ n) / (rays @ n)
        P = rays * s[:, None]
        b = (P - t) @ R  # board-frame coordinates
        return b, P[:, 2]

    # RGB: board squares start one square outside the corner grid.
    ss = 4
    vv, uu = np.mgrid[0:400 * ss, 0:400 * ss].astype(np.float64)
    uv = np.column_stack([(uu.ravel() + 0.5) / ss - 0.5, (vv.ravel() + 0.5) / ss - 0.5])
    b, _ = board_coords(uv, K.rgb())
    i = np.floor(b[:, 0] / square) + 1
    j = np.floor(b[:, 1] / square) + 1
    on = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
    val = np.where(on, np.where((i + j) % 2 == 0, 30.0, 225.0), 160.0)
    grey = val.reshape(400 * ss, 400 * ss).reshape(400, ss, 400, ss).mean(axis=(1, 3))
    rgb = np.repeat(np.round(grey).astype(np.uint8)[:, :, None], 3, axis=2)
    vr, ur = np.mgrid[0:200, 0:200].astype(np.float64)
    br, z = board_coords(np.column_stack([ur.ravel(), vr.ravel()]), K)
    inside = ((br[:, 0] > -1.5 * square) & (br[:, 0] < (cols + 0.5) * square)
              & (br[:, 1] > -1.5 * square) & (br[:, 1] < (rows + 0.5) * square))
    rng = np.where(inside, z, np.nan).reshape(200, 200).astype(np.float32)
    return rng, rgb


def test_planar_target_check_measures_a_true_board() -> None:
    pattern, square = (7, 5), 20.0
    R = rot_y(15.0)
    t = np.array([-60.0, -40.0, 950.0])
    rng, rgb = render_board(pattern, square, R, t)
    chk = check_planar_target(rng, rgb, K, pattern, square)
    assert chk.corners_found == 35
    assert chk.reprojection_rms_px < 0.2
    assert chk.plane_rms_mm < 1e-3
    assert abs(chk.square_size_error_mm) < 0.1
    # PnP depth of a 120 mm board at 950 mm is the least certain figure: 0.1 px is ~1 mm.
    assert chk.range_rgb_offset_mm < 3.0


def test_planar_target_check_sees_a_wrong_focal_length() -> None:
    pattern, square = (7, 5), 20.0
    rng, rgb = render_board(pattern, square, rot_y(10.0), np.array([-60.0, -40.0, 950.0]))
    wrong = Intrinsics(K.fx * 1.05, K.fy * 1.05, K.cx, K.cy)
    chk = check_planar_target(rng, rgb, wrong, pattern, square)
    # A 5 % focal error shows as a scale error between range-plane corners and the nominal square.
    assert abs(chk.square_size_error_mm) > 0.5
    assert chk.range_rgb_offset_mm > 20.0


def test_missing_board_is_a_clear_error() -> None:
    rgb = np.full((400, 400, 3), 128, dtype=np.uint8)
    rng = np.full((200, 200), 1000.0, dtype=np.float32)
    with pytest.raises(FitError, match="checkerboard was not found"):
        check_planar_target(rng, rgb, K, (7, 5), 20.0)
