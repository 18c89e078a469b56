"""Stage 1: organized range image → triangle mesh with normals and confidences (scanner frame, mm)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import Intrinsics, range_to_points

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RangeMeshConfig:
    """max_incidence_deg: triangles seen more obliquely than this are dropped (they bridge depth jumps).
    max_jump_mm: no triangle edge may span more depth than this.
    edge_ramp_px: confidence rises linearly from 0 at a missing sample to 1 at this distance (range px).
    normal_smooth_px: normals come from depth smoothed by a Gaussian of this σ (range px), so depth
    noise does not tilt them (registration weights residuals by them).
    """

    max_incidence_deg: float = 80.0
    max_jump_mm: float = 8.0
    edge_ramp_px: float = 4.0
    normal_smooth_px: float = 0.0


@dataclass
class RangeMesh:
    """One view's mesh on its organized grid (scanner frame, mm).

    points: (H, W, 3), NaN where missing; normals: (H, W, 3) unit, towards the scanner;
    confidence: (H, W) in [0, 1], 0 where missing; faces: (M, 3) indices into the flattened grid;
    noise_mm: (H, W) local depth-noise estimate σ (set by spike correction; NaN = unknown).
    """

    points: F64
    normals: F64
    confidence: F64
    faces: NDArray[np.int64]
    noise_mm: F64

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.points[..., 2])


def grid_normals(points: F64) -> F64:
    """Per-sample normals from central differences on the grid, oriented towards the scanner (−Z side)."""
    p = np.where(np.isfinite(points), points, np.nan)
    du = np.full_like(p, np.nan)
    dv = np.full_like(p, np.nan)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1, :] = p[2:, :] - p[:-2, :]
    # one-sided differences where a central one is missing (borders of holes)
    fwd_u = np.full_like(p, np.nan)
    fwd_u[:, :-1] = p[:, 1:] - p[:, :-1]
    bwd_u = np.full_like(p, np.nan)
    bwd_u[:, 1:] = p[:, 1:] - p[:, :-1]
    fwd_v = np.full_like(p, np.nan)
    fwd_v[:-1] = p[1:] - p[:-1]
    bwd_v = np.full_like(p, np.nan)
    bwd_v[1:] = p[1:] - p[:-1]
    for alt in (fwd_u, bwd_u):
        du = np.where(np.isfinite(du), du, alt)
    for alt in (fwd_v, bwd_v):
        dv = np.where(np.isfinite(dv), dv, alt)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    # the ray to a point is +p; a normal facing the scanner has n·p < 0
    flip = np.sum(n * p, axis=-1) > 0
    n[flip] *= -1
    return n


def smooth_points(points: F64, sigma_px: float) -> F64:
    """Points moved along their rays to a normalised-convolution Gaussian smoothing of depth."""
    if sigma_px <= 0:
        return points
    z = points[..., 2]
    valid = np.isfinite(z)
    num = ndimage.gaussian_filter(np.where(valid, z, 0.0), sigma_px, mode="constant", truncate=2.5)
    den = ndimage.gaussian_filter(valid.astype(np.float64), sigma_px, mode="constant", truncate=2.5)
    with np.errstate(invalid="ignore", divide="ignore"):
        zs = np.where(valid, num / den, np.nan)
        return points * (zs / z)[..., None]


def grid_faces(points: F64, max_incidence_deg: float, max_jump_mm: float) -> NDArray[np.int64]:
    """Two triangles per grid quad, CCW seen from the scanner, dropping those over depth jumps."""
    h, w = points.shape[:2]
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    # image +X right, +Y down, viewed from −Z: (a, c, b) is counter-clockwise seen from the scanner
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    p = points.reshape(-1, 3)
    z = p[:, 2]
    zt = z[tris]
    ok = np.all(np.isfinite(zt), axis=1)
    tris, zt = tris[ok], zt[ok]
    ok = (zt.max(axis=1) - zt.min(axis=1)) <= max_jump_mm
    tris = tris[ok]
    pa, pb, pc = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    n = np.cross(pb - pa, pc - pa)
    centre = (pa + pb + pc) / 3.0
    cosang = np.abs(np.sum(n * centre, axis=1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(centre, axis=1))
    return tris[cosang >= np.cos(np.radians(max_incidence_deg))].astype(np.int64)


def mesh_from_points(points: F64, config: RangeMeshConfig, noise_mm: F64 | None = None) -> RangeMesh:
    """Mesh, normals and confidence of a scanner-frame point grid (H, W, 3), NaN where missing."""
    faces = grid_faces(points, config.max_incidence_deg, config.max_jump_mm)
    h, w = points.shape[:2]
    used = np.zeros(h * w, dtype=bool)
    used[faces.ravel()] = True
    used = used.reshape(h, w)
    # samples in no triangle stay in ``points`` (stage 2 judges them) but get zero confidence
    pts = np.where(np.isfinite(points[..., 2:3]), points, np.nan)
    normals = grid_normals(np.where(used[..., None], smooth_points(pts, config.normal_smooth_px), np.nan))
    ray = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    cos_inc = np.clip(-np.sum(normals * ray, axis=-1), 0.0, 1.0)
    dist = ndimage.distance_transform_edt(used)
    conf = np.where(used, cos_inc * np.clip(dist / config.edge_ramp_px, 0.0, 1.0), 0.0)
    noise = np.full(points.shape[:2], np.nan) if noise_mm is None else noise_mm
    return RangeMesh(points=pts, normals=normals, confidence=np.nan_to_num(conf), faces=faces, noise_mm=noise)


def inverse_variance(noise_mm: F64, floor_mm: float = 0.05) -> F64:
    """Weights 1/(σ² + floor²), normalised to 1 at σ = 0.1 mm; 1 where σ is unknown."""
    w = (0.01 + floor_mm**2) / (np.nan_to_num(noise_mm, nan=0.1) ** 2 + floor_mm**2)
    return np.asarray(w, dtype=np.float64)


def range_to_mesh(range_mm: NDArray[np.floating], K: Intrinsics, config: RangeMeshConfig) -> RangeMesh:
    """Stage 1. range_mm: (H, W) depth along scanner +Z, NaN = missing; K: range intrinsics."""
    return mesh_from_points(range_to_points(range_mm, K), config)
