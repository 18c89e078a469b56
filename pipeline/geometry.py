"""Projection and frame transforms shared by every package (see docs/frames.md).

All lengths are millimetres, all angles at the interface degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

RANGE_SIZE = 200
RGB_SIZE = 400

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the range camera, in range pixels (200×200 image).

    k1, k2 are radial distortion coefficients on normalised coordinates.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0

    def rgb(self) -> Intrinsics:
        """Intrinsics of the registered 400×400 RGB image (same field of view)."""
        return Intrinsics(2 * self.fx, 2 * self.fy, 2 * self.cx + 0.5, 2 * self.cy + 0.5, self.k1, self.k2)

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2}

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> Intrinsics:
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   float(d.get("k1", 0.0)), float(d.get("k2", 0.0)))

    @classmethod
    def for_field_of_view(cls, fov_deg: float, size: int = RANGE_SIZE) -> Intrinsics:
        """Square-pixel intrinsics whose horizontal field of view is ``fov_deg``."""
        f = (size / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
        c = (size - 1) / 2.0
        return cls(float(f), float(f), c, c)


def _undistort(xd: F64, yd: F64, k1: float, k2: float) -> tuple[F64, F64]:
    """Invert r_d = r (1 + k1 r² + k2 r⁴) by fixed-point iteration (normalised coords)."""
    if k1 == 0.0 and k2 == 0.0:
        return xd, yd
    x, y = xd.copy(), yd.copy()
    for _ in range(8):
        r2 = x * x + y * y
        s = 1.0 + k1 * r2 + k2 * r2 * r2
        x, y = xd / s, yd / s
    return x, y


def range_to_points(depth_mm: NDArray[np.floating], K: Intrinsics) -> F64:
    """Back-project a range image to scanner-frame points.

    depth_mm: (H, W) depth along scanner +Z in mm, NaN where missing.
    Returns (H, W, 3) float64 points in the scanner frame, mm (NaN where missing).
    """
    h, w = depth_mm.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xn, yn = _undistort((u - K.cx) / K.fx, (v - K.cy) / K.fy, K.k1, K.k2)
    z = depth_mm.astype(np.float64)
    return np.stack([xn * z, yn * z, z], axis=-1)


def project_points(points_scanner: F64, K: Intrinsics) -> F64:
    """Project scanner-frame points (N, 3) mm to pixel coordinates (N, 2) as (u, v) of ``K``."""
    p = np.asarray(points_scanner, dtype=np.float64)
    z = p[:, 2]
    xn, yn = p[:, 0] / z, p[:, 1] / z
    r2 = xn * xn + yn * yn
    s = 1.0 + K.k1 * r2 + K.k2 * r2 * r2
    return np.stack([K.fx * xn * s + K.cx, K.fy * yn * s + K.cy], axis=-1)


def pixel_rays(uv: F64, K: Intrinsics) -> F64:
    """Unit-z rays (x_n, y_n, 1) through pixel coordinates (N, 2) of ``K``."""
    uv = np.asarray(uv, dtype=np.float64)
    xn, yn = _undistort((uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy, K.k1, K.k2)
    return np.stack([xn, yn, np.ones_like(xn)], axis=-1)


def vertex_normals(vertices: NDArray[np.floating], faces: NDArray[np.integer]) -> F64:
    """Area-weighted unit vertex normals (N, 3) of a triangle mesh (outward for CCW faces)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.repeat(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), 3, axis=0)
    idx = f.ravel()
    # bincount accumulates ~20× faster than np.add.at
    n = np.stack([np.bincount(idx, weights=fn[:, k], minlength=len(v)) for k in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out: F64 = n / np.where(length > 0, length, 1.0)
    return out


def rot_y(theta_deg: float) -> F64:
    """R_y(θ): right-handed rotation about +Y by θ degrees (3×3)."""
    t = np.radians(theta_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def homogeneous(R: F64, t: F64) -> F64:
    """4×4 transform from a 3×3 rotation and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: F64) -> F64:
    """Inverse of a rigid 4×4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return homogeneous(R.T, -R.T @ t)


def apply(T: F64, points: F64) -> F64:
    """Apply a 4×4 transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def T_scanner_from_table(axis_point_mm: F64, axis_direction: F64) -> F64:
    """Table frame from the calibrated axis, as defined in docs/frames.md."""
    d = np.asarray(axis_direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    p = np.asarray(axis_point_mm, dtype=np.float64)
    origin = p - np.dot(p, d) * d
    z = np.array([0.0, 0.0, -1.0])
    z = z - np.dot(z, d) * d
    n = np.linalg.norm(z)
    if n < 1e-6:
        raise ValueError("turntable axis is parallel to the optical axis; recalibrate the turntable")
    z /= n
    x = np.cross(d, z)
    return homogeneous(np.stack([x, d, z], axis=1), origin)


def T_scanner_from_model(theta_deg: float, axis_point_mm: F64, axis_direction: F64) -> F64:
    """Pose of the subject-fixed model frame in the scanner frame at turntable angle θ (deg)."""
    T_table_from_model = homogeneous(rot_y(theta_deg), np.zeros(3))
    return T_scanner_from_table(axis_point_mm, axis_direction) @ T_table_from_model
