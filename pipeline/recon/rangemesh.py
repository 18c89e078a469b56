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
    """

    max_incidence_deg: float = 80.0
    max_jump_mm: float = 8.0
    edge_ramp_px: float = 4.0


@dataclass
class RangeMesh:
    """One view's mesh on its organized grid (scanner frame, mm).

    points: (H, W, 3), NaN where missing; normals: (H, W, 3) unit, towards the scanner;
    confidence: (H, W) in [0, 1], 0 where missing; faces: (M, 3) indices into the flattened grid.
    """

    points: F64
    normals: F64
    confidence: F64
    faces: NDArray[np.int64]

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


def mesh_from_points(points: F64, config: RangeMeshConfig) -> RangeMesh:
    """Mesh, normals and confidence of a scanner-frame point grid (H, W, 3), NaN where missing."""
    faces = grid_faces(points, config.max_incidence_deg, config.max_jump_mm)
    h, w = points.shape[:2]
    used = np.zeros(h * w, dtype=bool)
    used[faces.ravel()] = True
    used = used.reshape(h, w)
    # samples in no triangle stay in ``points`` (stage 2 judges them) but get zero confidence
    pts = np.where(np.isfinite(points[..., 2:3]), points, np.nan)
    normals = grid_normals(np.where(used[..., None], pts, np.nan))
    ray = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    cos_inc = np.clip(-np.sum(normals * ray, axis=-1), 0.0, 1.0)
    dist = ndimage.distance_transform_edt(used)
    conf = np.where(used, cos_inc * np.clip(dist / config.edge_ramp_px, 0.0, 1.0), 0.0)
    return RangeMesh(points=pts, normals=normals, confidence=np.nan_to_num(conf), faces=faces)


def range_to_mesh(range_mm: NDArray[np.floating], K: Intrinsics, config: RangeMeshConfig) -> RangeMesh:
    """Stage 1. range_mm: (H, W) depth along scanner +Z, NaN = missing; K: range intrinsics."""
    return mesh_from_points(range_to_points(range_mm, K), config)
