"""Distances between points and triangle meshes (mm), used for stage figures and accuracy checks."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.recon.compiled import Kernels

kernels = Kernels(__name__, __file__)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@kernels.helper(inline="always")
def _closest_point(px: float, py: float, pz: float, v: F64, ia: int, ib: int, ic: int) -> tuple[float, float, float]:
    """Closest point on triangle (v[ia], v[ib], v[ic]) to p, by Ericson's Voronoi regions."""
    ax, ay, az = v[ia, 0], v[ia, 1], v[ia, 2]
    abx, aby, abz = v[ib, 0] - ax, v[ib, 1] - ay, v[ib, 2] - az
    acx, acy, acz = v[ic, 0] - ax, v[ic, 1] - ay, v[ic, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1, d2 = abx * apx + aby * apy + abz * apz, acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - v[ib, 0], py - v[ib, 1], pz - v[ib, 2]
    d3, d4 = abx * bpx + aby * bpy + abz * bpz, acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return v[ib, 0], v[ib, 1], v[ib, 2]
    cpx, cpy, cpz = px - v[ic, 0], py - v[ic, 1], pz - v[ic, 2]
    d5, d6 = abx * cpx + aby * cpy + abz * cpz, acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return v[ic, 0], v[ic, 1], v[ic, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0 and d1 - d3 > 0.0:
        t = d1 / (d1 - d3)
        return ax + abx * t, ay + aby * t, az + abz * t
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0 and d2 - d6 > 0.0:
        t = d2 / (d2 - d6)
        return ax + acx * t, ay + acy * t, az + acz * t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0 and (d4 - d3) + (d5 - d6) > 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (v[ib, 0] + (v[ic, 0] - v[ib, 0]) * t, v[ib, 1] + (v[ic, 1] - v[ib, 1]) * t,
                v[ib, 2] + (v[ic, 2] - v[ib, 2]) * t)
    denom = va + vb + vc
    if not denom > 0.0:  # degenerate triangle
        return ax, ay, az
    s, t = vb / denom, vc / denom
    return ax + abx * s + acx * t, ay + aby * s + acy * t, az + abz * s + acz * t


@kernels.export("float64[:, ::1](float64[:, ::1], float64[:, ::1], int64[:, ::1])")
def _closest_rows(p: F64, v: F64, f: I64) -> F64:
    out = np.empty_like(p)
    for i in range(len(p)):
        out[i, 0], out[i, 1], out[i, 2] = _closest_point(p[i, 0], p[i, 1], p[i, 2], v, f[i, 0], f[i, 1], f[i, 2])
    return out


@kernels.export("Tuple((float64[:, ::1], float64[::1], int64[::1]))"
                "(float64[:, ::1], float64[:, ::1], int64[:, ::1], int64[::1], int64[::1])")
def closest_among(p: F64, v: F64, f: I64, ptr: I64, cand: I64) -> tuple[F64, F64, I64]:
    """For each point p[i], the closest point (mm), its distance and triangle among the candidate
    triangles cand[ptr[i]:ptr[i + 1]] of the mesh (v, f); distance inf and triangle -1 if none."""
    q = np.zeros_like(p)
    d = np.full(len(p), np.inf)
    best = np.full(len(p), -1, dtype=np.int64)
    for i in range(len(p)):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        dmin = np.inf
        for j in range(ptr[i], ptr[i + 1]):
            t = cand[j]
            qx, qy, qz = _closest_point(px, py, pz, v, f[t, 0], f[t, 1], f[t, 2])
            dd = (qx - px) ** 2 + (qy - py) ** 2 + (qz - pz) ** 2
            if dd < dmin:
                dmin = dd
                q[i, 0], q[i, 1], q[i, 2], best[i] = qx, qy, qz, t
        d[i] = np.sqrt(dmin)
    return q, d, best


def closest_on_triangles(p: F64, a: F64, b: F64, c: F64) -> F64:
    """Closest points on triangles (a, b, c) to points p, row by row (all (N, 3))."""
    n = len(p)
    v = np.concatenate([a, b, c]).astype(np.float64)
    f = np.arange(3 * n, dtype=np.int64).reshape(3, n).T.copy()
    return _closest_rows(np.ascontiguousarray(p, dtype=np.float64), v, f)


class MeshDistance:
    """Point → surface distance to a triangle mesh via the k nearest triangle centroids (exact per candidate)."""

    def __init__(self, vertices: F64, faces: NDArray[np.integer], k: int = 12) -> None:
        self.v = np.asarray(vertices, dtype=np.float64)
        self.f = np.asarray(faces, dtype=np.int64)
        self.centroids = (self.v[self.f[:, 0]] + self.v[self.f[:, 1]] + self.v[self.f[:, 2]]) / 3.0
        self.tree = cKDTree(self.centroids, balanced_tree=False)  # median splits: slower to build, no faster here
        self.k = min(k, len(self.f))

    def closest(self, points: F64) -> tuple[F64, F64, NDArray[np.int64]]:
        """Closest surface points (N, 3), distances (N,) mm and triangle indices (N,)."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        _, cand = self.tree.query(p, k=self.k, workers=-1)
        ptr = np.arange(0, self.k * len(p) + 1, self.k, dtype=np.int64)
        return closest_among(p, self.v, self.f, ptr, np.ascontiguousarray(cand, dtype=np.int64).ravel())

    def distance(self, points: F64) -> F64:
        return self.closest(points)[1]


def summary(d: F64) -> dict[str, float]:
    """RMS, p99 and max of distances (mm)."""
    if len(d) == 0:
        return {"rms_mm": float("nan"), "p99_mm": float("nan"), "max_mm": float("nan"), "n": 0}
    return {"rms_mm": float(np.sqrt(np.mean(d**2))), "p99_mm": float(np.percentile(d, 99)),
            "max_mm": float(d.max()), "n": int(len(d))}
