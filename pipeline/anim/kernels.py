"""Compiled inner loops of the face dynamics (numba, cached on disk): the fused spring + volume energy
and gradient, the prefactored triangular solves and the ellipsoid-skull inside test and contact.

Each kernel is one pass over its elements with scalar arithmetic and a direct scatter; the numpy
versions they replace needed about twenty temporaries of the element count and a bincount per axis.
Units follow pipeline.anim.dynamics: mm, kg, s, mN, µJ. All kernels are single-threaded (the
benchmark bar is one core) and compiled with ``cache=True`` so only the first run on a machine pays
the compile time.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
I32 = NDArray[np.int32]
BOOL = NDArray[np.bool_]


@njit(cache=True, nogil=True, inline="always")
def _tet(x: F64, a: int, b: int, c: int, q: int) -> tuple[float, float, float, float, float, float, float,
                                                            float, float, float]:
    """6V of the tetrahedron (a, b, c, q) and the gradients of 6V with respect to b, c and q:
    c23 = v × w, c31 = w × u, c12 = u × v with u, v, w the edges from a (the one for a is minus their sum)."""
    ax, ay, az = x[a, 0], x[a, 1], x[a, 2]
    ux, uy, uz = x[b, 0] - ax, x[b, 1] - ay, x[b, 2] - az
    vx, vy, vz = x[c, 0] - ax, x[c, 1] - ay, x[c, 2] - az
    wx, wy, wz = x[q, 0] - ax, x[q, 1] - ay, x[q, 2] - az
    c12x, c12y, c12z = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    c23x, c23y, c23z = vy * wz - vz * wy, vz * wx - vx * wz, vx * wy - vy * wx
    c31x, c31y, c31z = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    return c12x * wx + c12y * wy + c12z * wz, c23x, c23y, c23z, c31x, c31y, c31z, c12x, c12y, c12z


@njit(cache=True, nogil=True, inline="always")
def _scatter(g: F64, a: int, b: int, c: int, q: int, s_: float, c23x: float, c23y: float, c23z: float,
             c31x: float, c31y: float, c31z: float, c12x: float, c12y: float, c12z: float) -> None:
    """Add s_ · ∂(6V)/∂x of the tetrahedron (a, b, c, q) to the gradient ``g``."""
    g[b, 0] += s_ * c23x
    g[b, 1] += s_ * c23y
    g[b, 2] += s_ * c23z
    g[c, 0] += s_ * c31x
    g[c, 1] += s_ * c31y
    g[c, 2] += s_ * c31z
    g[q, 0] += s_ * c12x
    g[q, 1] += s_ * c12y
    g[q, 2] += s_ * c12z
    g[a, 0] -= s_ * (c23x + c31x + c12x)
    g[a, 1] -= s_ * (c23y + c31y + c12y)
    g[a, 2] -= s_ * (c23z + c31z + c12z)


@njit(cache=True, nogil=True)
def elastic_energy_grad(x: F64, e0: I64, e1: I64, d: F64, k0: F64, a2: float,
                        tets: I64, V0: F64, kv: F64, corners: I64, C0: F64, kb: F64, rb: float,
                        active: BOOL, floor: F64, do_check: bool, g: F64, tension: F64, ratio: F64,
                        hdiag: F64) -> float:
    """Spring (Eq. 5–7, strain form), volume and inversion-barrier energy (µJ) of node positions
    ``x`` (n, 3). Writes the gradient into ``g`` (n, 3) mN and the spring tensions into ``tension``
    (S,) mN, r = V/C0 of the active corners into ``ratio`` (K,) and the barrier's Gauss-Newton
    stiffness per node, Σ kb φ''(r) |∂r/∂x_i|² (mN/mm), into ``hdiag`` (n,).

    The barrier acts on the ``active`` corner tetrahedra (rest volumes C0): it is
    kb (r − rb)² ln(rb/r) for 0 < r < rb and 0 above (C² at rb, infinite at r = 0). The corners come
    first: with ``do_check`` an active corner with r ≤ max(floor, 0) returns inf at once (``g``
    incomplete), so a rejected line-search trial costs about a tenth of an evaluation."""
    g[:] = 0.0
    hdiag[:] = 0.0
    w = 0.0
    for k in range(corners.shape[0]):
        if not active[k]:
            continue
        a, b, c, q = corners[k, 0], corners[k, 1], corners[k, 2], corners[k, 3]
        six_v, c23x, c23y, c23z, c31x, c31y, c31z, c12x, c12y, c12z = _tet(x, a, b, c, q)
        six_c0 = 6.0 * C0[k]
        r = six_v / six_c0
        ratio[k] = r
        if do_check and (r <= 0.0 or r <= floor[k]):
            return np.inf
        if r >= rb or r <= 0.0:
            continue
        dr = r - rb
        lg = np.log(r / rb)
        w -= kb[k] * dr * dr * lg
        s_ = -kb[k] * (2.0 * dr * lg + dr * dr / r) / six_c0      # dE/d(6V)
        h_ = kb[k] * (-2.0 * lg - 4.0 * dr / r + dr * dr / (r * r)) / (six_c0 * six_c0)   # d²E/d(6V)²
        ax_, ay_, az_ = c23x + c31x + c12x, c23y + c31y + c12y, c23z + c31z + c12z
        hdiag[b] += h_ * (c23x * c23x + c23y * c23y + c23z * c23z)
        hdiag[c] += h_ * (c31x * c31x + c31y * c31y + c31z * c31z)
        hdiag[q] += h_ * (c12x * c12x + c12y * c12y + c12z * c12z)
        hdiag[a] += h_ * (ax_ * ax_ + ay_ * ay_ + az_ * az_)
        _scatter(g, a, b, c, q, s_, c23x, c23y, c23z, c31x, c31y, c31z, c12x, c12y, c12z)
    for s in range(e0.shape[0]):
        i = e0[s]
        j = e1[s]
        dx = x[i, 0] - x[j, 0]
        dy = x[i, 1] - x[j, 1]
        dz = x[i, 2] - x[j, 2]
        L = np.sqrt(dx * dx + dy * dy + dz * dz)
        ds = d[s]
        eps = (L - ds) / ds
        u1 = 1.0 + abs(eps)
        p = u1 * u1 * u1 if a2 == 3.0 else np.exp(a2 * np.log(u1))   # a = 1.5 is the default law
        t = k0[s] * p * eps
        tension[s] = t
        w += k0[s] * ds * ((p * u1 * u1 - 1.0) / (a2 + 2.0) - (p * u1 - 1.0) / (a2 + 1.0))
        f = t / max(L, 1e-12)
        g[i, 0] += f * dx
        g[i, 1] += f * dy
        g[i, 2] += f * dz
        g[j, 0] -= f * dx
        g[j, 1] -= f * dy
        g[j, 2] -= f * dz
    for k in range(tets.shape[0]):
        a, b, c, q = tets[k, 0], tets[k, 1], tets[k, 2], tets[k, 3]
        six_v, c23x, c23y, c23z, c31x, c31y, c31z, c12x, c12y, c12z = _tet(x, a, b, c, q)
        six_v0 = 6.0 * V0[k]
        r = six_v / six_v0
        lr = r - 1.0                    # ½ κ|V0| (V/V0 − 1)²
        w += 0.5 * kv[k] * lr * lr
        s_ = kv[k] * lr / six_v0
        _scatter(g, a, b, c, q, s_, c23x, c23y, c23z, c31x, c31y, c31z, c12x, c12y, c12z)
    return w


@njit(cache=True, nogil=True)
def ldl_solve(q: F64, rows: I32, perm: I32, Lp: I32, Li: I32, Lx: F64, inv_d: F64, out: F64) -> None:
    """Solve A z = q on the factored rows for all three columns at once, A[rows][:, rows] = Pᵀ L D Lᵀ P
    with L unit lower triangular (strict part in CSC ``Lp, Li, Lx``), 1/D in ``inv_d`` and ``perm``
    the elimination order (``perm[k]`` = local row eliminated k-th). Other rows of ``out`` are zero."""
    n = perm.shape[0]
    y = np.empty((n, 3))
    for k in range(n):
        r = rows[perm[k]]
        y[k, 0] = q[r, 0]
        y[k, 1] = q[r, 1]
        y[k, 2] = q[r, 2]
    for j in range(n):                     # L y' = y (column-oriented scatter)
        y0, y1, y2 = y[j, 0], y[j, 1], y[j, 2]
        for p in range(Lp[j], Lp[j + 1]):
            i = Li[p]
            v = Lx[p]
            y[i, 0] -= v * y0
            y[i, 1] -= v * y1
            y[i, 2] -= v * y2
    for j in range(n - 1, -1, -1):         # Lᵀ z = D⁻¹ y' (row-oriented gather on the same columns)
        s0 = y[j, 0] * inv_d[j]
        s1 = y[j, 1] * inv_d[j]
        s2 = y[j, 2] * inv_d[j]
        for p in range(Lp[j], Lp[j + 1]):
            i = Li[p]
            v = Lx[p]
            s0 -= v * y[i, 0]
            s1 -= v * y[i, 1]
            s2 -= v * y[i, 2]
        y[j, 0], y[j, 1], y[j, 2] = s0, s1, s2
    out[:] = 0.0
    for k in range(n):
        r = rows[perm[k]]
        out[r, 0] = y[k, 0]
        out[r, 1] = y[k, 1]
        out[r, 2] = y[k, 2]


@njit(cache=True, nogil=True)
def _canonical(p: F64, i: int, R: F64, s: F64, t: F64, Rj: F64, cpt: F64) -> tuple[float, float, float,
                                                                                     float, float, float]:
    """Canonical coordinates q = ((p − t) R)/s of point i, and qj (jaw rotation undone)."""
    px, py, pz = p[i, 0] - t[0], p[i, 1] - t[1], p[i, 2] - t[2]
    qx = (px * R[0, 0] + py * R[1, 0] + pz * R[2, 0]) / s[0]
    qy = (px * R[0, 1] + py * R[1, 1] + pz * R[2, 1]) / s[1]
    qz = (px * R[0, 2] + py * R[1, 2] + pz * R[2, 2]) / s[2]
    rx, ry, rz = qx - cpt[0], qy - cpt[1], qz - cpt[2]
    jx = rx * Rj[0, 0] + ry * Rj[1, 0] + rz * Rj[2, 0] + cpt[0]
    jy = rx * Rj[0, 1] + ry * Rj[1, 1] + rz * Rj[2, 1] + cpt[1]
    jz = rx * Rj[0, 2] + ry * Rj[1, 2] + rz * Rj[2, 2] + cpt[2]
    return qx, qy, qz, jx, jy, jz


@njit(cache=True, nogil=True, inline="always")
def _in_ellipsoid(e: int, qx: float, qy: float, qz: float, jx: float, jy: float, jz: float, centres: F64,
                  axes: F64, jaw: BOOL) -> tuple[float, float, float]:
    """A point's coordinates normalised by ellipsoid ``e`` ((q − c)/a), taken in the jaw's frame for a
    jaw ellipsoid and in the skull's otherwise."""
    if jaw[e]:
        return (jx - centres[e, 0]) / axes[e, 0], (jy - centres[e, 1]) / axes[e, 1], (jz - centres[e, 2]) / axes[e, 2]
    return (qx - centres[e, 0]) / axes[e, 0], (qy - centres[e, 1]) / axes[e, 1], (qz - centres[e, 2]) / axes[e, 2]


@njit(cache=True, nogil=True)
def inside_value(p: F64, R: F64, s: F64, t: F64, Rj: F64, cpt: F64,
                 centres: F64, axes: F64, jaw: BOOL) -> F64:
    """min over ellipsoids of |(q − c)/a|² per point (N,): < 1 inside the skull."""
    n = p.shape[0]
    out = np.empty(n)
    for i in range(n):
        qx, qy, qz, jx, jy, jz = _canonical(p, i, R, s, t, Rj, cpt)
        best = np.inf
        for e in range(centres.shape[0]):
            a0, a1, a2 = _in_ellipsoid(e, qx, qy, qz, jx, jy, jz, centres, axes, jaw)
            v = a0 * a0 + a1 * a1 + a2 * a2
            if v < best:
                best = v
        out[i] = best
    return out


@njit(cache=True, nogil=True)
def contact(p: F64, k: float, band: float, R: F64, s: F64, t: F64, Rj: F64, cpt: F64,
            centres: F64, axes: F64, jaw: BOOL, ell: F64, g: F64) -> float:
    """Skull penalty ½ k ((1 + band − r) ℓ)² summed over points (N, 3) and ellipsoids with
    r < 1 + band; adds its gradient (mN) to ``g`` (N, 3) and returns the energy (µJ)."""
    e_sum = 0.0
    for i in range(p.shape[0]):
        qx, qy, qz, jx, jy, jz = _canonical(p, i, R, s, t, Rj, cpt)
        for e in range(centres.shape[0]):
            a0, a1, a2 = _in_ellipsoid(e, qx, qy, qz, jx, jy, jz, centres, axes, jaw)
            r = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if r >= 1.0 + band:
                continue
            pen = (1.0 + band - r) * ell[e]
            e_sum += 0.5 * k * pen * pen
            f = -k * pen * ell[e] / max(r, 1e-9)
            gx, gy, gz = f * a0 / axes[e, 0], f * a1 / axes[e, 1], f * a2 / axes[e, 2]
            if jaw[e]:      # qj = (q − C) Rj + C, so dE/dq = dE/dqj · Rjᵀ
                gx, gy, gz = (gx * Rj[0, 0] + gy * Rj[0, 1] + gz * Rj[0, 2],
                              gx * Rj[1, 0] + gy * Rj[1, 1] + gz * Rj[1, 2],
                              gx * Rj[2, 0] + gy * Rj[2, 1] + gz * Rj[2, 2])
            gx, gy, gz = gx / s[0], gy / s[1], gz / s[2]
            g[i, 0] += gx * R[0, 0] + gy * R[0, 1] + gz * R[0, 2]
            g[i, 1] += gx * R[1, 0] + gy * R[1, 1] + gz * R[1, 2]
            g[i, 2] += gx * R[2, 0] + gy * R[2, 1] + gz * R[2, 2]
    return e_sum


@njit(cache=True, nogil=True)
def volume_ratios(x: F64, tets: I64, V0: F64, out: F64) -> None:
    """V/V0 of every tetrahedron at ``x`` into ``out`` (T,)."""
    for k in range(tets.shape[0]):
        out[k] = _tet(x, tets[k, 0], tets[k, 1], tets[k, 2], tets[k, 3])[0] / (6.0 * V0[k])
