"""Embedding of a fine render mesh in a coarse simulation surface (pure functions, model frame, mm).

Each embedded point p is bound to one simulation triangle (a, b, c) by barycentric coordinates
(u, v) and a signed offset s along the interpolated vertex normal m(u, v) = (1-u-v) n_a + u n_b + v n_c
(unit vertex normals, not renormalised), found by solving p = q(u, v) + s m(u, v) with Newton's method
starting from the closest point. Solving along the normal field (rather than taking the closest point
and its offset) makes the map continuous across triangle edges, so the fine mesh stays smooth where
it crosses coarse edges. Whatever Newton leaves unsolved (non-convergence on tight folds) is kept as a
residual vector in the triangle's own frame, so at zero displacement the embedding reproduces every
point exactly. The deformed point is q'(u, v) + s m'(u, v) + R' r.

A cut mesh (the lip slit, pipeline.anim.lipcut) has two coincident borders; a point is bound only to
triangles of its own side of the cut (``point_side`` / ``face_side``), so the upper lip's points follow
the upper lip and the lower lip's the lower one.

Exactness: points on the surface (s = 0) follow any affine motion of the simulation mesh exactly
(barycentric coordinates are affine invariant); points off the surface follow rigid motions exactly,
and under non-rigid motion their offset is carried along the deformed normal with its length kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.geometry import vertex_normals
from pipeline.recon.metrics import closest_on_triangles

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

NEWTON_ITERATIONS = 12
CANDIDATES = 8          # nearest triangle centroids tried per point
INSIDE_TOL = 1e-6       # barycentric coordinate slack when choosing the triangle that contains the solution


@dataclass(frozen=True)
class Embedding:
    """Binding of N points to a triangle mesh. tri (N,) triangle index; bary (N, 3); offset (N,) mm
    along the interpolated normal; residual (N, 3) mm in the triangle frame (≈ 0 where Newton converged)."""

    tri: I64
    bary: F64
    offset: F64
    residual: F64


def _triangle_frames(a: F64, b: F64, c: F64) -> F64:
    """Orthonormal frames (N, 3, 3), rows = edge ab direction, in-plane perpendicular, face normal."""
    e1 = b - a
    n = np.cross(e1, c - a)
    e1 = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-12)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.stack([e1, np.cross(n, e1), n], axis=1)


def _solve_normal_field(p: F64, a: F64, b: F64, c: F64, na: F64, nb: F64, nc: F64,
                        uv0: F64) -> tuple[F64, F64, F64]:
    """Newton on p = a + u(b-a) + v(c-a) + s m(u, v). Returns (u, v) (N, 2), s (N,), residual (N, 3)."""
    e1, e2, dn1, dn2 = b - a, c - a, nb - na, nc - na
    u, v = uv0[:, 0].copy(), uv0[:, 1].copy()
    m = na + u[:, None] * dn1 + v[:, None] * dn2
    s = np.einsum("ij,ij->i", p - a - u[:, None] * e1 - v[:, None] * e2, m)
    for _ in range(NEWTON_ITERATIONS):
        m = na + u[:, None] * dn1 + v[:, None] * dn2
        r = p - a - u[:, None] * e1 - v[:, None] * e2 - s[:, None] * m
        J = np.stack([e1 + s[:, None] * dn1, e2 + s[:, None] * dn2, m], axis=2)     # d(p - r)/d(u, v, s)
        ok = np.abs(np.linalg.det(J)) > 1e-12
        step = np.zeros_like(r)
        step[ok] = np.linalg.solve(J[ok], r[ok][:, :, None])[:, :, 0]
        step[:, :2] = np.clip(step[:, :2], -0.5, 0.5)      # damp wild (u, v) jumps on folded normals
        u, v, s = u + step[:, 0], v + step[:, 1], s + step[:, 2]
    m = na + u[:, None] * dn1 + v[:, None] * dn2
    r = p - a - u[:, None] * e1 - v[:, None] * e2 - s[:, None] * m
    return np.stack([u, v], 1), s, r


def _candidates(centroids: F64, p: F64, k: int, point_side: NDArray[np.int8] | None,
                face_side: NDArray[np.int8] | None) -> I64:
    """(N, k) nearest triangles by centroid, each point's among those not on the other side of a cut."""
    if point_side is None or face_side is None:
        _, cand = cKDTree(centroids).query(p, k=k)
        return np.asarray(cand, dtype=np.int64).reshape(len(p), k)
    out = np.empty((len(p), k), dtype=np.int64)
    for side in np.unique(point_side):
        sel = point_side == side
        allowed = np.nonzero(face_side * side >= 0)[0]
        _, c = cKDTree(centroids[allowed]).query(p[sel], k=k)
        out[sel] = allowed[np.asarray(c, dtype=np.int64).reshape(-1, k)]
    return out


def bind(points: F64, vertices: F64, faces: I64, *, candidates: int = CANDIDATES,
         point_side: NDArray[np.int8] | None = None, face_side: NDArray[np.int8] | None = None) -> Embedding:
    """Bind points (N, 3) mm to the triangle mesh (vertices (V, 3) mm, faces (M, 3)).

    For each point the nearest ``candidates`` triangles (by centroid) are tried; the one whose
    normal-field solution lies inside it with the smallest |offset| wins, else the one whose solution
    is least outside (an extrapolation just past the edge). With ``point_side`` (N,) and ``face_side``
    (M,) (+1 / -1 the two sides of a cut, 0 either) a point is bound only to triangles whose side is
    0 or its own."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    vn = vertex_normals(v, f)
    k = min(candidates, len(f))
    cand = _candidates(v[f].mean(axis=1), p, k, point_side, face_side)
    best_score = np.full(len(p), np.inf)
    tri = np.zeros(len(p), dtype=np.int64)
    uv = np.zeros((len(p), 2))
    off = np.zeros(len(p))
    res = np.zeros((len(p), 3))
    for j in range(k):
        t = cand[:, j]
        ia, ib, ic = f[t, 0], f[t, 1], f[t, 2]
        a, b, c = v[ia], v[ib], v[ic]
        q = closest_on_triangles(p, a, b, c)
        uv0 = _barycentric_uv(q, a, b, c)
        uvj, sj, rj = _solve_normal_field(p, a, b, c, vn[ia], vn[ib], vn[ic], uv0)
        w = np.stack([1.0 - uvj.sum(1), uvj[:, 0], uvj[:, 1]], 1)
        outside = np.maximum(-w.min(1) - INSIDE_TOL, 0.0)
        bad = ~np.all(np.isfinite(rj), axis=1) | (np.linalg.norm(rj, axis=1) > 1e-6)
        # inside solutions rank by |s|; outside ones after all inside ones; failed solves last
        score = np.where(outside > 0, 1e6 + outside, np.abs(sj)) + np.where(bad, 1e12, 0.0)
        better = score < best_score
        best_score[better], tri[better], uv[better], off[better] = score[better], t[better], uvj[better], sj[better]
        res[better] = rj[better]
    # Unsolved points: fall back to the closest point, keep what remains as a residual.
    fail = best_score >= 1e12
    if fail.any():
        t = cand[fail, 0]
        a, b, c = v[f[t, 0]], v[f[t, 1]], v[f[t, 2]]
        q = closest_on_triangles(p[fail], a, b, c)
        tri[fail], uv[fail], off[fail] = t, _barycentric_uv(q, a, b, c), 0.0
        res[fail] = p[fail] - q
    bary = np.stack([1.0 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
    emb0 = Embedding(tri, bary, off, np.zeros((len(p), 3)))
    # Store the residual in the triangle frame, measured against the exact reconstruction at rest.
    r_world = p - deform(emb0, v, f)
    fr = _triangle_frames(v[f[tri, 0]], v[f[tri, 1]], v[f[tri, 2]])
    return Embedding(tri, bary, off, np.einsum("nij,nj->ni", fr, r_world))


def _barycentric_uv(q: F64, a: F64, b: F64, c: F64) -> F64:
    """(u, v) of points q in the planes of triangles (a, b, c), q = a + u(b-a) + v(c-a)."""
    e0, e1, r = b - a, c - a, q - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (r * e0).sum(1), (r * e1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-18, d00 * d11 - d01 * d01, 1.0)
    return np.stack([(d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den], 1)


def deform(emb: Embedding, vertices: F64, faces: I64) -> F64:
    """Positions (N, 3) mm of the embedded points on the (deformed) mesh ``vertices`` (V, 3), ``faces``
    (M, 3) being the mesh they were bound to."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    vn = vertex_normals(v, f)
    t = f[emb.tri]
    q = np.einsum("nk,nkj->nj", emb.bary, v[t])
    m = np.einsum("nk,nkj->nj", emb.bary, vn[t])
    out = q + emb.offset[:, None] * m
    if np.any(emb.residual):
        fr = _triangle_frames(v[t[:, 0]], v[t[:, 1]], v[t[:, 2]])
        out = out + np.einsum("nij,ni->nj", fr, emb.residual)
    result: F64 = out
    return result
