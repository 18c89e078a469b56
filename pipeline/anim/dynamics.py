"""Equation of motion M x'' + D x' + F_ela(x) = F_mus(x) (paper Eq. 4, 8) and its two solvers.

Spring law (paper Eq. 5–7 in strain form): for a spring of rest length d and length l,
ε = (l − d)/d, K = k0 (1 + |ε|)^(2a), tension f = K ε (mN), force on node i  −f (x_i − x_j)/l.
Its energy is W = k0 d ∫₀^ε (1+|s|)^(2a) s ds (closed form below). D = c_layer · M (per-layer,
mass-proportional). Bone tethers are zero-length linear springs; border nodes are kinematic.

Solvers (time step h, s):
- ``SymplecticEuler`` — the paper's semi-implicit method: v ← (v + h F/m)/(1 + h c), x ← x + h v.
  Conditionally stable: h must stay below ~2/ω_max (see :func:`stable_symplectic_dt`).
- ``ImplicitEuler`` — backward Euler written as the minimisation of the incremental potential
  E(z) = ½ (1+hc)/h² ‖z − y‖²_M + W(z) + W_tether(z) − F_mus·z,  y = x + h v/(1+hc),
  solved by L-BFGS whose initial inverse Hessian is a prefactored sparse matrix
  A = (1+hc) M/h² + Σ (k0/d) ∇l∇lᵀ-free Laplacian + tethers (Liu et al. 2017, "Quasi-Newton methods
  for real-time simulation of hyperelastic materials"), with backtracking line search on E: every
  iteration decreases the energy, so it cannot blow up at frame-sized steps.
After each step nodes inside the skull are projected out and their velocity is zeroed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from numpy.typing import NDArray

from pipeline.anim.face import Face
from pipeline.anim.muscles import MUSCLES
from pipeline.anim.skin import tet_volumes
from pipeline.anim.skull import JAW_MAX_DEG

F64 = NDArray[np.float64]

N_MUSCLES = len(MUSCLES)
NEAR_FLAT = 0.05             # elements flatter than this at a step's start may pass through flat
JAW_SPEED_DEG_S = 120.0      # fastest jaw rotation (full AU27 opening in 0.1 s)
CONTACT_MN_PER_MM = 200.0    # skull contact penalty per node (the projection afterwards is the guarantee)
DEGENERATE_FRACTION = 0.05   # tetrahedra below this fraction of the median rest volume are slivers
VOLUME_LUMP = 4.0            # lumped volume stiffness scale in A (fewer line-search trials than 0.2 or 1.5)


@dataclass
class StepInfo:
    kinetic_energy_uJ: float    # ½ Σ m v² in kg·mm²/s² = µJ
    max_speed_mm_s: float
    residual_mN: float          # max force imbalance on a free node (implicit: of the step's equation)
    iterations: int


class Springs:
    """Vectorised elastic energy and gradient of all springs plus the bone tethers."""

    def __init__(self, face: Face) -> None:
        s = face.skin
        self.n = face.n
        e = s.springs
        m = len(e)
        rows = np.r_[np.arange(m), np.arange(m)]
        self.G = sp.csr_matrix((np.r_[np.ones(m), -np.ones(m)], (rows, np.r_[e[:, 0], e[:, 1]])),
                               shape=(m, self.n))
        self.GT = self.G.T.tocsr()
        self.d = s.rest_len
        self.k0 = face.k0
        self.a2 = 2.0 * s.a
        self.tn = face.attach_node
        self.tk = face.attach_k
        self.tkn = face.attach_kn
        # Volume term (Lee, Terzopoulos & Waters 1995 keep tissue volume too): per tetrahedron
        # ½ κ V0 ln²(V/V0), a barrier that is infinite at zero volume, so no accepted step inverts.
        V0 = tet_volumes(s.rest, s.tets)
        keep = DEGENERATE_FRACTION * np.median(np.abs(V0)) < V0   # slivers and folds at rest: skipped
        t = s.tets[keep]
        self.tets = t
        self.rest = s.rest
        self.V0 = V0[keep]
        # each prism is split twice (mirror symmetry), so each tetrahedron carries half the term
        self.kv = 0.5 * face.volume_kpa[t.max(axis=1) // s.nv] * np.abs(self.V0) * face.tet_scale[keep]
        # tetrahedra that must never invert: tissue (not cut by the lip line) with no prescribed node
        self.tissue = (face.tet_scale[keep] == 1.0) & ~face.kinematic[t].any(1)
        nt = len(t)
        cols = t.T.ravel()
        self.Gt = sp.csr_matrix((np.ones(4 * nt), (cols, np.arange(4 * nt))), shape=(self.n, 4 * nt))

    def inverted_mask(self, x: F64) -> NDArray[np.bool_]:
        """Tissue tetrahedra (of the volume term) inverted or nearly flat at ``x``."""
        t = self.tets
        p0 = x[t[:, 0]]
        v = np.einsum("ij,ij->i", np.cross(x[t[:, 1]] - p0, x[t[:, 2]] - p0), x[t[:, 3]] - p0)
        return (v / self.V0 <= NEAR_FLAT) & self.tissue

    def energy_grad(self, x: F64, tether: tuple[F64, F64],
                    exempt: NDArray[np.bool_] | None = None) -> tuple[float, F64, F64]:
        """Elastic energy (µJ), gradient (n, 3) mN, and spring tensions (S,) mN at positions x."""
        dx = self.G @ x
        L = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        eps = (L - self.d) / self.d
        u1 = 1.0 + np.abs(eps)
        p = u1 ** self.a2
        tension = self.k0 * p * eps
        a2 = self.a2
        w = self.k0 * self.d * ((p * u1 * u1 - 1.0) / (a2 + 2.0) - (p * u1 - 1.0) / (a2 + 1.0))
        g = self.GT @ (dx * (tension / np.maximum(L, 1e-12))[:, None])
        target, nrm = tether
        r = x[self.tn] - target
        rn = np.einsum("ij,ij->i", r, nrm)
        g[self.tn] += self.tk[:, None] * r + ((self.tkn - self.tk) * rn)[:, None] * nrm
        t = self.tets
        p0 = x[t[:, 0]]
        e1, e2, e3 = x[t[:, 1]] - p0, x[t[:, 2]] - p0, x[t[:, 3]] - p0
        c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
        ratio = np.einsum("ij,ij->i", c12, e3) / (6.0 * self.V0)
        if exempt is not None and np.any((ratio <= 0.0) & self.tissue & ~exempt):
            return np.inf, g, tension                  # a newly inverted element: the line search backs off
        lr = ratio - 1.0
        dEdV = (self.kv * lr / self.V0)[:, None] / 6.0
        gv = np.concatenate([-(c23 + c31 + c12) * dEdV, c23 * dEdV, c31 * dEdV, c12 * dEdV])
        g = g + self.Gt @ gv
        e = float(w.sum() + 0.5 * (self.tk * np.einsum("ij,ij->i", r, r)).sum()
                  + 0.5 * ((self.tkn - self.tk) * rn * rn).sum() + 0.5 * (self.kv * lr * lr).sum())
        return e, g, tension

    def laplacian(self) -> sp.csr_matrix:
        """Σ (k0/d) (e_i − e_j)(e_i − e_j)ᵀ + tether diagonal: the rest stiffness, per coordinate."""
        w = self.k0 / self.d
        K = (self.G.T @ sp.diags(w) @ self.G).tocsr()
        K = K + sp.csr_matrix((self.tkn, (self.tn, self.tn)), shape=(self.n, self.n))
        # the volume term's rest stiffness, lumped on the tetrahedron edges: κ|V0| / L² per edge
        t = self.tets
        pairs = np.concatenate([t[:, [i, j]] for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))])
        kv = np.tile(self.kv, 6)
        L2 = ((self.rest[pairs[:, 0]] - self.rest[pairs[:, 1]]) ** 2).sum(1)
        wv = VOLUME_LUMP * kv / np.maximum(L2, 1e-6)
        i, j = pairs[:, 0], pairs[:, 1]
        Kv = sp.csr_matrix((np.r_[wv, wv, -wv, -wv], (np.r_[i, j, i, j], np.r_[i, j, j, i])), shape=(self.n, self.n))
        return (K + Kv).tocsr()


class _Solver:
    """State and controls shared by both solvers."""

    def __init__(self, face: Face, dt: float) -> None:
        self.face = face
        self.dt = float(dt)
        self.springs = Springs(face)
        s = face.skin
        self.m = s.mass
        self.c = s.damping
        self.x = s.rest.copy()
        self.v = np.zeros_like(self.x)
        self.act = np.zeros(N_MUSCLES)
        self.jaw_deg = 0.0
        self.jaw_now = 0.0
        self.free = ~face.kinematic
        self.time = 0.0

    def set_controls(self, activations: F64, jaw: float) -> None:
        """Muscle activations (23,) and jaw opening, each clipped to 0..1."""
        a = np.nan_to_num(np.asarray(activations, dtype=np.float64).reshape(N_MUSCLES), nan=0.0)
        self.act = np.clip(a, 0.0, 1.0)
        self.jaw_deg = float(np.clip(np.nan_to_num(jaw), 0.0, 1.0)) * JAW_MAX_DEG

    def _targets(self) -> tuple[F64, tuple[F64, F64]]:
        # the jaw turns at a finite speed towards its commanded opening (a jaw drop takes ~0.1 s)
        step = JAW_SPEED_DEG_S * self.dt
        self.jaw_now += float(np.clip(self.jaw_deg - self.jaw_now, -step, step))
        self.face.skull.jaw_deg = self.jaw_now
        kin = self.face.kinematic_targets(self.jaw_now)
        if self.jaw_now != 0.0:          # a partly carried border must not end up inside the jaw
            kin[~self.free] = self.face.skull.project_out(kin[~self.free])[0]
        return kin, self.face.attach_targets(self.jaw_now)

    def _finish(self, x_new: F64, iterations: int, tether: tuple[F64, F64],
                residual: float | None = None) -> StepInfo:
        kin = x_new[~self.free].copy()
        x_new, moved = self.face.skull.pull_back(self.x, x_new)
        x_new[~self.free] = kin                 # kinematic nodes follow the bone by definition
        moved &= self.free
        v = (x_new - self.x) / self.dt
        v[moved] = 0.0
        v[~self.free] = 0.0
        self.x, self.v = x_new, v
        self.time += self.dt
        if residual is None:
            _, g, _ = self.springs.energy_grad(x_new, tether)
            f_mus = self.face.muscles.forces(x_new, self.act, self.face.n)
            r = np.linalg.norm((g - f_mus)[self.free & ~moved], axis=1)
            residual = float(r.max()) if len(r) else 0.0
        speed = np.linalg.norm(v, axis=1)
        return StepInfo(float(0.5 * (self.m * speed**2).sum()), float(speed.max()), residual, iterations)

    def kinetic_energy(self) -> float:
        return float(0.5 * (self.m * (self.v**2).sum(1)).sum())


class SymplecticEuler(_Solver):
    """The paper's semi-implicit Euler (reference). ``dt`` must be below the stability limit."""

    def step(self) -> StepInfo:
        h = self.dt
        kin, tether = self._targets()
        _, g, _ = self.springs.energy_grad(self.x, tether)
        f = self.face.muscles.forces(self.x, self.act, self.face.n) - g
        v = (self.v + h * f / self.m[:, None]) / (1.0 + h * self.c)[:, None]
        x = self.x + h * v
        x[~self.free] = kin[~self.free]
        return self._finish(x, 1, tether)


class ImplicitEuler(_Solver):
    """Backward Euler by prefactored L-BFGS on the incremental potential (stable at h = 1/60 s)."""

    def __init__(self, face: Face, dt: float = 1.0 / 60.0, max_iterations: int = 3,
                 tolerance_mN: float = 1e-3, history: int = 4) -> None:
        super().__init__(face, dt)
        h = self.dt
        self.minert = (1.0 + h * self.c) * self.m / h**2          # (n,) kg/s²
        A = self.springs.laplacian() + sp.diags(self.minert)
        fi = np.nonzero(self.free)[0]
        self.fi = fi
        self.lu = sla.splu(A[fi][:, fi].tocsc(), permc_spec="MMD_AT_PLUS_A")
        self._exempt: NDArray[np.bool_] | None = None
        self.max_iterations = max_iterations
        self.tolerance = tolerance_mN
        self.history = history

    def _energy(self, z: F64, y: F64, tether: tuple[F64, F64], f_mus: F64) -> tuple[float, F64]:
        e, g, _ = self.springs.energy_grad(z, tether, self._exempt)
        ec, gc = self.face.skull.contact(z, CONTACT_MN_PER_MM)
        e += ec
        g = g + gc
        dz = z - y
        e += 0.5 * float((self.minert * np.einsum("ij,ij->i", dz, dz)).sum()) - float((f_mus * z).sum())
        g = g + self.minert[:, None] * dz - f_mus
        return e, g

    def _apply_h0(self, q: F64) -> F64:
        out = np.zeros_like(q)
        out[self.fi] = self.lu.solve(q[self.fi])
        return out

    def step(self) -> StepInfo:
        h = self.dt
        kin, tether = self._targets()
        f_mus = self.face.muscles.forces(self.x, self.act, self.face.n)
        y = self.x + h * self.v / (1.0 + h * self.c)[:, None]
        z = self.x.copy()
        z[~self.free] = kin[~self.free]
        # elements already inverted when the step starts (only a prescribed jaw move can do that) may
        # recover; no iteration may invert another one
        self._exempt = self.springs.inverted_mask(z)
        z_pred = y.copy()
        z_pred[~self.free] = kin[~self.free]
        e, g = self._energy(z_pred, y, tether, f_mus)
        if np.isfinite(e):
            z = z_pred
        if not np.isfinite(e):                 # the inertial guess inverts an element: start from x
            z = self.x.copy()
            z[~self.free] = kin[~self.free]
            e, g = self._energy(z, y, tether, f_mus)
        g[~self.free] = 0.0
        S: list[F64] = []
        Y: list[F64] = []
        it = 0
        for it in range(1, self.max_iterations + 1):
            if np.abs(g).max() < self.tolerance:
                it -= 1
                break
            # L-BFGS two-loop recursion with the prefactored A⁻¹ as initial inverse Hessian
            q = g.copy()
            alphas = []
            for s_, y_ in zip(reversed(S), reversed(Y), strict=True):
                rho = 1.0 / float((y_ * s_).sum())
                al = rho * float((s_ * q).sum())
                alphas.append((rho, al))
                q -= al * y_
            r = self._apply_h0(q)
            for (s_, y_), (rho, al) in zip(zip(S, Y, strict=True), reversed(alphas), strict=True):
                be = rho * float((y_ * r).sum())
                r += (al - be) * s_
            d = -r
            slope = float((g * d).sum())
            if slope >= 0:                                     # not a descent direction: restart
                S.clear()
                Y.clear()
                d = -self._apply_h0(g)
                slope = float((g * d).sum())
            t = 1.0
            for _ in range(16):
                z_new = z + t * d
                e_new, g_new = self._energy(z_new, y, tether, f_mus)
                if np.isfinite(e_new) and e_new <= e + 1e-4 * t * slope:
                    break
                t *= 0.5
            else:
                break                                           # no decrease possible: converged
            g_new[~self.free] = 0.0
            s_step, y_step = z_new - z, g_new - g
            if float((s_step * y_step).sum()) > 1e-12:
                S.append(s_step)
                Y.append(y_step)
                if len(S) > self.history:
                    S.pop(0)
                    Y.pop(0)
            z, e, g = z_new, e_new, g_new
        # residual: largest force imbalance of the step's own equation (inertia included), mN
        return self._finish(z, it, tether, float(np.linalg.norm(g, axis=1).max()))


def stable_symplectic_dt(face: Face, safety: float = 0.9) -> float:
    """Largest semi-implicit Euler step (s) by the Gershgorin bound on ω_max² of M⁻¹K at rest."""
    K = Springs(face).laplacian()
    row = np.asarray(abs(K).sum(axis=1)).ravel()
    free = ~face.kinematic
    omega2 = float((row[free] / face.skin.mass[free]).max())
    return safety * 2.0 / np.sqrt(omega2)

