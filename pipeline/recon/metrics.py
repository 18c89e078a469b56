"""Distances between points and triangle meshes (mm), used for stage figures and accuracy checks."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

F64 = NDArray[np.float64]


def closest_on_triangles(p: F64, a: F64, b: F64, c: F64) -> F64:
    """Closest points on triangles (a, b, c) to points p, row by row (all (N, 3)); Ericson's regions."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(invalid="ignore", divide="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]
        # edge regions
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out = np.where(e_bc[:, None], b + (c - b) * t_bc[:, None], out)
    out = np.where(e_ac[:, None], a + ac * t_ac[:, None], out)
    out = np.where(e_ab[:, None], a + ab * t_ab[:, None], out)
    # vertex regions
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    bad = ~np.all(np.isfinite(out), axis=1)
    out[bad] = a[bad]
    return out


class MeshDistance:
    """Point → surface distance to a triangle mesh via the k nearest triangle centroids (exact per candidate)."""

    def __init__(self, vertices: F64, faces: NDArray[np.integer], k: int = 12) -> None:
        self.v = np.asarray(vertices, dtype=np.float64)
        self.f = np.asarray(faces, dtype=np.int64)
        self.tree = cKDTree(self.v[self.f].mean(axis=1))
        self.k = min(k, len(self.f))

    def closest(self, points: F64) -> tuple[F64, F64, NDArray[np.int64]]:
        """Closest surface points (N, 3), distances (N,) mm and triangle indices (N,)."""
        p = np.asarray(points, dtype=np.float64)
        _, cand = self.tree.query(p, k=self.k)
        cand = cand.reshape(len(p), -1)
        best_d = np.full(len(p), np.inf)
        best_q = np.zeros_like(p)
        best_t = np.zeros(len(p), dtype=np.int64)
        for j in range(cand.shape[1]):
            t = cand[:, j]
            tri = self.f[t]
            q = closest_on_triangles(p, self.v[tri[:, 0]], self.v[tri[:, 1]], self.v[tri[:, 2]])
            d = np.linalg.norm(p - q, axis=1)
            better = d < best_d
            best_d[better], best_q[better], best_t[better] = d[better], q[better], t[better]
        return best_q, best_d, best_t

    def distance(self, points: F64) -> F64:
        return self.closest(points)[1]


def summary(d: F64) -> dict[str, float]:
    """RMS, p99 and max of distances (mm)."""
    if len(d) == 0:
        return {"rms_mm": float("nan"), "p99_mm": float("nan"), "max_mm": float("nan"), "n": 0}
    return {"rms_mm": float(np.sqrt(np.mean(d**2))), "p99_mm": float(np.percentile(d, 99)),
            "max_mm": float(d.max()), "n": int(len(d))}
