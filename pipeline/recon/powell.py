"""Powell's conjugate-direction minimiser of the landmark energy (Eq. 1–3), compiled.

Powell (1964) with Brent's (1973) line minimisation and the direction-replacement rule as in
Numerical Recipes (§10.1–10.2, 10.5): a sweep minimises along each of the n directions in turn, then
along the sweep's net displacement, which replaces the direction of the largest decrease unless
Powell's test says the set would lose its conjugacy. The objective is fixed at compile time (numba
cannot cache a kernel that takes another as an argument), so a whole minimisation runs in compiled
code: scipy's Powell calling the same compiled energy took 11.6 ms a call, this 0.95 ms, with about as
many evaluations (1,130 and 1,190): the rest was scipy's Python wrapper (subject 2's landmark sets,
tests/benchmarks/bench_powell.py).

Parameters x (6,): rotation vector (rad) about the landmarks' centroid, then translation (mm).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.recon.compiled import Kernels

kernels = Kernels(__name__, __file__)

F64 = NDArray[np.float64]
Args = tuple[F64, F64, F64, F64, F64]  # rel, centre, dst, W, prior: see landmark_energy

_GOLD = 1.618033988749895  # a bracket grows by the golden ratio
_CGOLD = 0.3819660112501051  # 2 − golden ratio: Brent's golden-section fraction
_GROW_LIMIT = 110.0  # a parabolic extrapolation reaches at most this many bracket widths beyond c
_BRACKET_ITER = 1000
_BRENT_ITER = 500
_ZEPS = 1e-11  # absolute floor of a line minimum's tolerance (step units): a minimum at α ≈ 0
_TINY = 1e-21  # keeps the parabolic extrapolation's denominator off zero


@kernels.export("float64[:, ::1](float64[::1])")
def rotvec_matrix(w: F64) -> F64:
    """Rotation matrix of a rotation vector (rad), Rodrigues' formula."""
    th = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


@kernels.export("float64"
                "(float64[::1], float64[:, ::1], float64[::1], float64[:, ::1], float64[:, :, ::1], float64[::1])")
def landmark_energy(x: F64, rel: F64, centre: F64, dst: F64, W: F64, prior: F64) -> float:
    """Eq. 1 in its Mahalanobis form plus the prior (mm², with W in mm⁻² and prior in rad⁻²/mm⁻²):
    Σ rᵢᵀ Wᵢ rᵢ + Σ priorⱼ xⱼ², rᵢ = R(x[:3]) relᵢ + centre + x[3:] − dstᵢ; rel (N, 3) the source
    landmarks minus centre (3,), dst (N, 3) mm, W (N, 3, 3), prior (6,)."""
    R = rotvec_matrix(x[:3])
    e = 0.0
    r = np.empty(3)
    for i in range(rel.shape[0]):
        for a in range(3):
            r[a] = R[a, 0] * rel[i, 0] + R[a, 1] * rel[i, 1] + R[a, 2] * rel[i, 2] + centre[a] + x[3 + a] - dst[i, a]
        for a in range(3):
            e += r[a] * (W[i, a, 0] * r[0] + W[i, a, 1] * r[1] + W[i, a, 2] * r[2])
    for j in range(6):
        e += prior[j] * x[j] * x[j]
    return e


@kernels.helper()
def _along(x: F64, d: F64, alpha: float, buf: F64, args: Args, count: NDArray[np.int64],
           maxfev: int) -> float:
    """Energy at x + α d, counted in count[0]; +inf once maxfev evaluations are spent (never taken
    as a better point, so the searches end on the best one so far). buf: scratch of x's size."""
    if count[0] >= maxfev:
        return np.inf
    for j in range(x.shape[0]):
        buf[j] = x[j] + alpha * d[j]
    count[0] += 1
    return landmark_energy(buf, *args)


@kernels.helper()
def _line_minimum(x: F64, d: F64, f0: float, tol: float, maxfev: int, buf: F64, args: Args,
                  count: NDArray[np.int64]) -> tuple[float, float]:
    """Minimum over α of f(x + α d), f0 = f(x): a bracket downhill from α = 0, 1 (golden growth with
    parabolic extrapolation), then Brent's method to |Δα| ≤ tol·|α| + 1e-11. Returns (α, f).

    No bracket (a flat direction; NaN): the best α tried. The bracket's iteration limit (the energy
    unbounded below along d) is counted in count[1]."""
    a, fa = 0.0, f0
    b = 1.0
    fb = _along(x, d, b, buf, args, count, maxfev)
    if fb > fa:  # go downhill from a to b
        a, b, fa, fb = b, a, fb, fa
    c = b + _GOLD * (b - a)
    fc = _along(x, d, c, buf, args, count, maxfev)
    it = 0
    while fc < fb:
        if it >= _BRACKET_ITER:
            count[1] += 1
            break
        it += 1
        # the vertex of the parabola through a, b, c
        r = (b - a) * (fb - fc)
        q = (b - c) * (fb - fa)
        den = 2.0 * np.copysign(max(abs(q - r), _TINY), q - r)
        u = b - ((b - c) * q - (b - a) * r) / den
        ulim = b + _GROW_LIMIT * (c - b)
        if (b - u) * (u - c) > 0.0:  # between b and c
            fu = _along(x, d, u, buf, args, count, maxfev)
            if fu < fc:  # bracketed by b, u, c
                a, b, fa, fb = b, u, fb, fu
                break
            if fu > fb:  # bracketed by a, b, u
                c, fc = u, fu
                break
            u = c + _GOLD * (c - b)
            fu = _along(x, d, u, buf, args, count, maxfev)
        elif (c - u) * (u - ulim) > 0.0:  # between c and the limit
            fu = _along(x, d, u, buf, args, count, maxfev)
            if fu < fc:
                b, c, fb, fc = c, u, fc, fu
                u = c + _GOLD * (c - b)
                fu = _along(x, d, u, buf, args, count, maxfev)
        elif (u - ulim) * (ulim - c) >= 0.0:  # beyond the limit: clipped to it
            u = ulim
            fu = _along(x, d, u, buf, args, count, maxfev)
        else:
            u = c + _GOLD * (c - b)
            fu = _along(x, d, u, buf, args, count, maxfev)
        a, b, c = b, c, u
        fa, fb, fc = fb, fc, fu
    bracketed = ((fb < fc and fb <= fa) or (fb < fa and fb <= fc)) and (a < b < c or c < b < a) \
        and np.isfinite(a) and np.isfinite(c)
    if not bracketed:
        # NaN compares false, so a NaN energy is never taken; a tie keeps the earlier point (α = 0 first)
        best, fbest = 0.0, f0
        for s, fs in ((a, fa), (b, fb), (c, fc)):
            if fs < fbest:
                best, fbest = s, fs
        return best, fbest

    # Brent: golden sections, parabolic steps through the three best points when they behave
    lo, hi = min(a, c), max(a, c)
    xm = w = v = b
    fx = fw = fv = fb
    e = 0.0  # the step before last
    step = 0.0
    for _ in range(_BRENT_ITER):
        mid = 0.5 * (lo + hi)
        tol1 = tol * abs(xm) + _ZEPS
        tol2 = 2.0 * tol1
        if abs(xm - mid) <= tol2 - 0.5 * (hi - lo) or count[0] >= maxfev:
            break
        golden = True
        if abs(e) > tol1:
            r = (xm - w) * (fx - fv)
            q = (xm - v) * (fx - fw)
            p = (xm - v) * q - (xm - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            e_old = e
            e = step
            # accepted if inside the bracket and less than half the step before last
            if abs(p) < abs(0.5 * q * e_old) and q * (lo - xm) < p < q * (hi - xm):
                step = p / q
                u = xm + step
                if u - lo < tol2 or hi - u < tol2:
                    step = np.copysign(tol1, mid - xm)
                golden = False
        if golden:
            e = lo - xm if xm >= mid else hi - xm
            step = _CGOLD * e
        u = xm + step if abs(step) >= tol1 else xm + np.copysign(tol1, step)
        fu = _along(x, d, u, buf, args, count, maxfev)
        if fu <= fx:
            if u >= xm:
                lo = xm
            else:
                hi = xm
            v, fv, w, fw, xm, fx = w, fw, xm, fx, u, fu
        else:
            if u < xm:
                lo = u
            else:
                hi = u
            if fu <= fw or w == xm:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v in (xm, w):
                v, fv = u, fu
    return xm, fx


@kernels.export("Tuple((float64[::1], float64, int64, boolean))"
                "(float64[::1], float64[:, ::1], float64[::1], float64[:, ::1], float64[:, :, ::1], float64[::1],"
                " float64, float64, int64)")
def powell_landmark_energy(x0: F64, rel: F64, centre: F64, dst: F64, W: F64, prior: F64,
                           xtol: float, ftol: float, maxfev: int) -> tuple[F64, float, int, bool]:
    """Minimise ``landmark_energy(x, rel, centre, dst, W, prior)`` from x0 (6,) by Powell's method,
    starting from the coordinate directions.

    xtol: relative precision of each line minimum (scipy's Powell hands its Brent 100 × its own
    xtol); ftol: stop when a sweep lowers the energy by less than this fraction of it; maxfev:
    energy evaluations allowed. Returns (x, energy mm², evaluations, converged): converged is
    False if maxfev ran out, the energy is not finite at x0, or it was unbounded below."""
    n = x0.shape[0]
    args = (rel, centre, dst, W, prior)
    count = np.zeros(2, dtype=np.int64)  # evaluations, line searches that found no bracket in time
    buf = np.empty(n)
    x = x0.copy()
    fx = landmark_energy(x, rel, centre, dst, W, prior)
    count[0] = 1
    if not np.isfinite(fx):
        return x, fx, int(count[0]), False
    dirs = np.eye(n)
    x_start = x.copy()
    d = np.empty(n)
    converged = False
    while count[0] < maxfev:
        f_start = fx
        big_i, big_drop = 0, 0.0
        for i in range(n):
            f_before = fx
            alpha, fx = _line_minimum(x, dirs[i], fx, xtol, maxfev, buf, args, count)
            for j in range(n):
                x[j] += alpha * dirs[i, j]
            if f_before - fx > big_drop:
                big_i, big_drop = i, f_before - fx
        if 2.0 * (f_start - fx) <= ftol * (abs(f_start) + abs(fx)) + 1e-20:
            converged = True
            break
        for j in range(n):
            d[j] = x[j] - x_start[j]
            x_start[j] = x[j]
        f_ext = _along(x, d, 1.0, buf, args, count, maxfev)  # as far again along the sweep's displacement
        if f_ext < f_start:
            t = 2.0 * (f_start - 2.0 * fx + f_ext) * (f_start - fx - big_drop) ** 2 \
                - big_drop * (f_start - f_ext) ** 2
            if t < 0.0:
                alpha, fx = _line_minimum(x, d, fx, xtol, maxfev, buf, args, count)
                moved = False
                for j in range(n):
                    x[j] += alpha * d[j]
                    d[j] *= alpha
                    moved = moved or d[j] != 0.0
                if moved:  # the displacement replaces the direction of largest decrease
                    dirs[big_i, :] = dirs[n - 1, :]
                    dirs[n - 1, :] = d
    ok = converged and count[0] < maxfev and count[1] == 0 and np.isfinite(fx)
    return x, fx, int(count[0]), ok
