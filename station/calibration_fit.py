"""Calibration fits: sphere centres, the turntable axis, and the planar-target projection check.

Pure functions on arrays. Points are scanner-frame mm (docs/frames.md); angles are degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, optimize

from pipeline.geometry import Intrinsics, pixel_rays, range_to_points

F64 = NDArray[np.float64]


class FitError(ValueError):
    """A fit had too little or degenerate data; the message says what to do."""


@dataclass(frozen=True)
class SphereFit:
    center_mm: F64          # (3,) scanner frame
    radius_mm: float
    rms_mm: float           # rms of |p − c| − r over the inliers
    n_points: int


@dataclass(frozen=True)
class AxisFit:
    """Turntable axis in the scanner frame, from sphere centres seen at several table angles."""

    point_mm: F64           # (3,) centre of the fitted circle (a point on the axis)
    direction: F64          # (3,) unit, pointing up (scanner −Y side)
    circle_radius_mm: float
    plane_rms_mm: float     # rms distance of the centres from the circle's plane
    radial_rms_mm: float    # rms of in-plane distance to the circle
    angle_rms_deg: float    # rms of (measured − commanded) rotation angle, after removing a common offset
    angle_offset_deg: float


@dataclass(frozen=True)
class TargetCheck:
    """Projection check against the planar checkerboard target."""

    corners_found: int
    reprojection_rms_px: float      # RGB pixels, board pose fitted with the calibrated intrinsics
    plane_rms_mm: float             # range samples on the board vs their fitted plane
    square_size_mm: float           # mean measured square size (corners back-projected onto the range plane)
    square_size_error_mm: float     # measured − nominal
    range_rgb_offset_mm: float      # distance of the PnP board origin from the range plane


# ----------------------------------------------------------------------------- sphere

def fit_sphere_algebraic(points: F64) -> tuple[F64, float]:
    """Linear least-squares sphere: |p|² = 2 c·p + (r² − |c|²). Returns (centre, radius) in mm."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 4:
        raise FitError(f"a sphere fit needs at least 4 points, got {p.shape[0]}")
    A = np.column_stack([2.0 * p, np.ones(len(p))])
    b = (p * p).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        raise FitError("the points do not lie on a sphere (degenerate fit); check that the sphere is in view")
    return c, float(np.sqrt(r2))


def fit_sphere(points: F64, radius_mm: float | None = None, outlier_sigma: float = 3.0) -> SphereFit:
    """Sphere fit: algebraic start, geometric refinement (Levenberg–Marquardt), one outlier pass.

    With ``radius_mm`` given (a calibration sphere of known size) only the centre is fitted,
    which is far better conditioned when the scanner sees only a cap of the sphere.
    """
    p = np.asarray(points, dtype=np.float64)
    c0, r0 = fit_sphere_algebraic(p)
    keep = np.ones(len(p), dtype=bool)
    c, r = c0, (radius_mm if radius_mm is not None else r0)
    for _ in range(2):
        q = p[keep]
        if radius_mm is None:
            def res_cr(x: F64, q: F64 = q) -> F64:
                return np.linalg.norm(q - x[:3], axis=1) - x[3]
            sol = optimize.least_squares(res_cr, np.r_[c, r], method="lm")
            c, r = sol.x[:3], float(sol.x[3])
        else:
            def res_c(x: F64, q: F64 = q) -> F64:
                return np.linalg.norm(q - x, axis=1) - radius_mm
            # Start behind the visible cap: the algebraic centre of a noisy cap can sit far off.
            sol = optimize.least_squares(res_c, _center_behind(q, c, radius_mm), method="lm")
            c = sol.x
        d = np.abs(np.linalg.norm(p - c, axis=1) - r)
        sigma = 1.4826 * float(np.median(d[keep])) + 1e-9
        new_keep = d <= outlier_sigma * max(sigma, 1e-3)
        if new_keep.sum() < 4 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    resid = np.linalg.norm(p[keep] - c, axis=1) - r
    return SphereFit(np.asarray(c, dtype=np.float64), float(r), float(np.sqrt(np.mean(resid ** 2))), int(keep.sum()))


def _center_behind(points: F64, c_alg: F64, radius_mm: float) -> F64:
    """A start centre one radius behind the cap's centroid, along the viewing ray (scanner at origin)."""
    m = points.mean(axis=0)
    ray = m / np.linalg.norm(m)
    guess = m + ray * radius_mm * 0.8
    return guess if np.linalg.norm(c_alg - guess) > radius_mm else c_alg


def sphere_points(range_mm: NDArray[np.floating], K: Intrinsics, depth_band_mm: float = 150.0) -> F64:
    """Scanner-frame points (N, 3) of the nearest connected object in a range image (the sphere)."""
    valid = np.isfinite(range_mm)
    if valid.sum() < 20:
        raise FitError("the range image is empty; is the calibration sphere on the turntable and in view?")
    near_z = float(np.percentile(range_mm[valid], 1.0))
    near = valid & (np.where(valid, range_mm, np.inf) <= near_z + depth_band_mm)
    labels, n = ndimage.label(near, structure=np.ones((3, 3), dtype=bool))
    sizes = ndimage.sum_labels(near, labels, index=np.arange(1, n + 1))
    comp = labels == (int(np.argmax(sizes)) + 1)
    # Drop the outermost ring: grazing samples at the silhouette are the least accurate.
    inner = ndimage.binary_erosion(comp, iterations=2)
    use = inner if inner.sum() >= 20 else comp
    pts = range_to_points(np.asarray(range_mm, dtype=np.float64), K)[use]
    return pts


# ----------------------------------------------------------------------------- axis

def fit_circle_3d(centres: F64) -> tuple[F64, F64, float, float, float]:
    """Best-fit 3-D circle through points (N ≥ 3, mm).

    Plane by SVD, then an algebraic 2-D circle in the plane refined geometrically.
    Returns (centre, unit normal, radius, plane rms, radial rms). The normal's sign is arbitrary.
    """
    c = np.asarray(centres, dtype=np.float64)
    if len(c) < 3:
        raise FitError(f"the turntable axis needs sphere centres at 3 or more angles, got {len(c)}")
    m = c.mean(axis=0)
    _, s, vt = np.linalg.svd(c - m)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        raise FitError("the sphere centres lie on a line; use angles spread over at least 60°")
    e1, e2, n = vt[0], vt[1], vt[2]
    xy = np.column_stack([(c - m) @ e1, (c - m) @ e2])
    plane_rms = float(np.sqrt(np.mean(((c - m) @ n) ** 2)))
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(A, (xy * xy).sum(axis=1), rcond=None)
    c2 = sol[:2]
    r = float(np.sqrt(sol[2] + c2 @ c2))
    if len(xy) > 3:
        def res(x: F64) -> F64:
            return np.linalg.norm(xy - x[:2], axis=1) - x[2]
        out = optimize.least_squares(res, np.r_[c2, r], method="lm")
        c2, r = out.x[:2], float(out.x[2])
    radial = np.linalg.norm(xy - c2, axis=1) - r
    centre = m + c2[0] * e1 + c2[1] * e2
    return centre, n, r, plane_rms, float(np.sqrt(np.mean(radial ** 2)))


def fit_turntable_axis(centres: F64, angles_deg: F64) -> AxisFit:
    """Axis from sphere centres (N, 3, scanner mm) seen at turntable angles (N,) in degrees.

    The direction is oriented so that a positive table angle is a right-handed rotation about
    it (docs/frames.md: counter-clockwise seen from above, axis pointing up); when the
    measured rotation sense contradicts "up" (scanner −Y) the fit is rejected.
    """
    c = np.asarray(centres, dtype=np.float64)
    a = np.asarray(angles_deg, dtype=np.float64)
    centre, n, r, plane_rms, radial_rms = fit_circle_3d(c)
    if n[1] > 0:  # point up: scanner +Y is down
        n = -n
    # Measured rotation angle of each centre about n, relative to the first.
    e1 = c[0] - centre
    e1 -= (e1 @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    phi = np.degrees(np.arctan2((c - centre) @ e2, (c - centre) @ e1))
    d_meas = np.degrees(np.unwrap(np.radians(phi)))
    d_cmd = a - a[0]
    if np.dot(d_meas, d_cmd) < 0:
        raise FitError("the sphere turned against the commanded direction: the turntable's X axis is "
                       "inverted; flip the motor direction ($3 direction mask) and recalibrate")
    diff = d_meas - d_cmd
    offset = float(np.mean(diff))
    angle_rms = float(np.sqrt(np.mean((diff - offset) ** 2)))
    return AxisFit(centre, n, r, plane_rms, radial_rms, angle_rms, offset)


# ----------------------------------------------------------------------------- planar target

def board_object_points(pattern: tuple[int, int], square_mm: float) -> F64:
    """Inner-corner coordinates (cols × rows, mm) on the board plane z = 0, OpenCV corner order."""
    cols, rows = pattern
    g = np.zeros((rows * cols, 3))
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    return g


def find_board_corners(rgb: NDArray[np.uint8], pattern: tuple[int, int]) -> F64 | None:
    """Sub-pixel inner corners (N, 2) in rgb_px, or None when the board is not found."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCornersSB(grey, pattern, flags=cv2.CALIB_CB_ACCURACY)
    if not found:
        found, corners = cv2.findChessboardCorners(grey, pattern)
        if not found:
            return None
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01)
        corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit)
    return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def fit_plane(points: F64) -> tuple[F64, F64, float]:
    """Plane through points (N, 3): (centroid, unit normal towards the scanner, rms distance mm)."""
    p = np.asarray(points, dtype=np.float64)
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    n = vt[2]
    if n @ m > 0:
        n = -n
    return m, n, float(np.sqrt(np.mean(((p - m) @ n) ** 2)))


def check_planar_target(range_mm: NDArray[np.floating], rgb: NDArray[np.uint8], K: Intrinsics,
                        pattern: tuple[int, int], square_mm: float) -> TargetCheck:
    """Check the projection against the checkerboard: corners in RGB, plane in range.

    - reprojection: board pose by PnP with the calibrated RGB intrinsics, rms in RGB px;
    - flatness: rms of range samples inside the corner hull from their fitted plane;
    - scale: corner rays intersected with the range plane, mean adjacent-corner spacing
      against the nominal square size;
    - registration: distance of the PnP board origin from the range plane.
    """
    corners = find_board_corners(rgb, pattern)
    if corners is None:
        raise FitError(f"the {pattern[0]}×{pattern[1]} checkerboard was not found in the colour image; "
                       "check that the target faces the scanner and is evenly lit")
    Krgb = K.rgb()
    cam = np.array([[Krgb.fx, 0, Krgb.cx], [0, Krgb.fy, Krgb.cy], [0, 0, 1]], dtype=np.float64)
    dist = np.array([Krgb.k1, Krgb.k2, 0.0, 0.0])
    obj = board_object_points(pattern, square_mm)
    ok, rvec, tvec = cv2.solvePnP(obj, corners, cam, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise FitError("the checkerboard pose could not be solved from its corners")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, cam, dist)
    reproj = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))

    # Range samples inside the board's corner hull (mapped from rgb_px to range_px).
    hull = cv2.convexHull(((corners - 0.5) / 2.0).astype(np.float32))
    mask = np.zeros(range_mm.shape, dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
    inside = (mask > 0) & np.isfinite(range_mm)
    if inside.sum() < 20:
        raise FitError("the range image has too few samples on the checkerboard; check laser power")
    pts = range_to_points(np.asarray(range_mm, dtype=np.float64), K)[inside]
    m, n, plane_rms = fit_plane(pts)

    # Back-project corners onto the range plane: p = t·ray with n·(p − m) = 0.
    rays = pixel_rays(corners, Krgb)
    t = (m @ n) / (rays @ n)
    P = rays * t[:, None]
    cols, rows = pattern
    grid = P.reshape(rows, cols, 3)
    steps = np.concatenate([np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
                            np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel()])
    square = float(np.mean(steps))
    origin = tvec.reshape(3)
    offset = float(abs((origin - m) @ n))
    return TargetCheck(len(corners), reproj, plane_rms, square, square - square_mm, offset)

