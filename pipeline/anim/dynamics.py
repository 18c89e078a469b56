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
  iteration decreases the energy, so it cannot blow up at frame-sized steps. A step starts from the
  current positions with the previous step's last evaluation reused (one evaluation and one solve
  per iteration when the first trial is accepted). With one iteration per frame the curvature pairs
  are kept from frame to frame, so the frames together converge like one long L-BFGS run.
The inner loops (spring + volume energy and gradient, the LDLᵀ solves, the skull tests) are compiled
in :mod:`pipeline.anim.kernels`; an inversion test precedes every line-search evaluation.

Element inversion (one definition, :func:`inverted_elements`, used by the solver and by every count):
a prismatic element (one per surface triangle and slab) is inverted when one of its six corner
tetrahedra (a corner node and its three edge neighbours, i.e. the wedge's corner Jacobians) has a
non-positive volume. Corner tetrahedra are as thick as the tissue at that corner, so unlike the
tetrahedra of a prism's split they are never slivers of a merely skewed prism (depths 1.2 / 7.7 /
1.25 mm left one split tetrahedron of a philtrum prism under the volume term's sliver cut, and with
it unguarded). Every tissue element is guarded: the fold repair lifts every corner above the
quality floor at rest (:func:`guarded_elements`).
After each step nodes inside the skull are pulled back along their path and their velocity is zeroed;
they become contact nodes, and the next step's search directions have no into-bone component there
(an active set: without it the solver pushed the same nodes in every frame, a limit cycle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from numpy.typing import NDArray

from pipeline.anim import kernels
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import Face
from pipeline.anim.muscles import MUSCLES
from pipeline.anim.skin import CORNER_QUALITY, corner_quality, corner_tets, tet_volumes
from pipeline.anim.skull import JAW_MAX_DEG

F64 = NDArray[np.float64]
_Cache = tuple[F64, float, F64, NDArray[np.bool_]]   # positions, elastic energy, gradient, exempt corners

N_MUSCLES = len(MUSCLES)
JAW_SPEED_DEG_S = 120.0      # fastest jaw rotation (full AU27 opening in 0.1 s)
CONTACT_MN_PER_MM = 200.0    # skull contact penalty per node (the projection afterwards is the guarantee)
CONTACT_RADIUS = 1.5         # nodes within this normalised bone radius are contact candidates
DEGENERATE_FRACTION = 0.05   # volume-term tetrahedra below this fraction of the median rest volume are slivers
BARRIER_RATIO = 0.1          # the inversion barrier acts on corners compressed below this fraction of rest
CORNER_STEP_FLOOR = 0.5      # one iteration may shrink a guarded corner's volume to no less than this fraction
CARRY_ROUNDS = 64            # projection passes that make room for a prescribed move that would invert
PULL_ROUNDS = 4              # make-room / pull-back alternations after a step
JAW_BACK_OFFS = 3            # halvings of a frame's jaw move when no room can be made for it
CARRY_STEP_MM = 0.3          # longest node move of one projection pass
CARRY_RATIO = 0.3            # ... back to this fraction of rest volume (above the barrier's BARRIER_RATIO)
VOLUME_LUMP = 4.0            # lumped volume stiffness scale in A (fewer line-search trials than 0.2 or 1.5)


def guarded_elements(face: Face) -> NDArray[np.bool_]:
    """The prismatic elements (2, M) the solver guards: those valid at rest, where every corner's
    relative quality (:func:`pipeline.anim.skin.corner_quality`, its scaled
    Jacobian 6V/(|u||v||w|) over that of the right prism on the same epidermal triangle) is above
    CORNER_QUALITY. The fold repair lifts every corner above it and build_skin refuses a mesh where
    it cannot, except on a fold of the scanned surface itself (:func:`pipeline.anim.skin.surface_folds`,
    which build_face opens first, skin.unfold_surface). The border elements touching a prescribed
    node are included, and the lip line is cut topologically, so nothing valid is left out."""
    quality = corner_quality(face.skin.rest, face.skin.surface_faces)
    out: NDArray[np.bool_] = np.asarray((quality > CORNER_QUALITY).all(1))
    return out


def inverted_elements(face: Face, x: F64) -> NDArray[np.bool_]:
    """(2, M) elements valid at rest with a corner tetrahedron of non-positive volume at positions x
    (n, 3) mm. These are the tissue inversions."""
    s = face.skin
    m = len(s.surface_faces)
    valid = guarded_elements(face)
    out: NDArray[np.bool_] = valid & (tet_volumes(x, corner_tets(s.surface_faces, s.nv).reshape(-1, 4))
                                      .reshape(2, 6, m) <= 0).any(1)
    return out


@dataclass
class StepInfo:
    kinetic_energy_uJ: float    # ½ Σ m v² in kg·mm²/s² = µJ
    max_speed_mm_s: float
    residual_mN: float          # max static force imbalance F_ela − F_mus (+ contact) on a free node, mN
    iterations: int
    step_residual_mN: float = 0.0   # implicit: max imbalance of the step's own equation (inertia included)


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
        self.d = s.rest_len
        self.k0 = s.k0
        self.a2 = 2.0 * s.a
        self.tn = face.attach_node
        self.tk = face.attach_k
        self.tkn = face.attach_kn
        # Volume term (Lee, Terzopoulos & Waters 1995 keep tissue volume too): per tetrahedron of both
        # prism splits ½ κ|V0| (V/V0 − 1)². Its slivers carry no term (their 1/V0 stiffness would make
        # the frame step stiff); inversion is guarded separately, on the corner tetrahedra.
        V0 = tet_volumes(s.rest, s.tets)
        keep = DEGENERATE_FRACTION * np.median(np.abs(V0)) < V0   # slivers and folds at rest: skipped
        t = s.tets[keep]
        self.rest = s.rest
        self.V0 = V0[keep]
        # each prism is split twice (mirror symmetry), so each tetrahedron carries half the term
        self.kv = 0.5 * face.volume_kpa[t.max(axis=1) // s.nv] * np.abs(self.V0)
        # corner tetrahedra of the guarded tissue elements: no accepted trial makes one non-positive
        corners = corner_tets(s.surface_faces, s.nv)
        guard = np.broadcast_to(guarded_elements(face)[:, None, :], corners.shape[:3])
        self.corners = np.ascontiguousarray(corners[guard], dtype=np.int64)
        # per-iteration shrink floor: none on the border elements, which the prescribed move squeezes
        # (the floor there held the tissue next to the border back, 0.3 mm less AU15 in 40 frames)
        border = np.broadcast_to(face.prescribed_elements()[:, None, :], corners.shape[:3])[guard]
        self.floor_scale = np.where(border, 0.0, CORNER_STEP_FLOOR)
        self.C0 = tet_volumes(s.rest, self.corners)
        # barrier weight κ C0 (κ of the corner's slab), the volume term's scale
        self.kb = face.volume_kpa[self.corners.max(1) // s.nv] * self.C0
        self.all_corners = np.ones(len(self.C0), dtype=bool)
        self.last_ratio = np.ones(len(self.C0))   # V/V0 per guarded corner at the last evaluation
        self.last_hdiag = np.zeros(self.n)         # barrier stiffness per node at the last finite one
        self.e0 = np.ascontiguousarray(e[:, 0], dtype=np.int64)
        self.e1 = np.ascontiguousarray(e[:, 1], dtype=np.int64)
        self.tets = np.ascontiguousarray(t, dtype=np.int64)
        self.last_tension = np.zeros(m)     # spring tensions (mN) at the last evaluation

    def energy_grad(self, x: F64, tether: tuple[F64, F64]) -> tuple[float, F64, F64]:
        """Elastic energy (µJ), gradient (n, 3) mN, and spring tensions (S,) mN at positions x,
        bone tethers included."""
        e, g = self.elastic(x)
        e_t, g_t = self.tether(x, tether)
        return e + e_t, g + g_t, self.last_tension

    def tether(self, x: F64, tether: tuple[F64, F64]) -> tuple[float, F64]:
        """Bone-tether energy (µJ) and gradient (n, 3) mN for tether targets and normals (A, 3)."""
        target, nrm = tether
        r = x[self.tn] - target
        rn = np.einsum("ij,ij->i", r, nrm)
        g = np.zeros_like(x)
        g[self.tn] = self.tk[:, None] * r + ((self.tkn - self.tk) * rn)[:, None] * nrm
        e = float(0.5 * (self.tk * np.einsum("ij,ij->i", r, r)).sum() + 0.5 * ((self.tkn - self.tk) * rn * rn).sum())
        return e, g

    def elastic(self, x: F64, exempt: NDArray[np.bool_] | None = None,
                floor: F64 | None = None) -> tuple[float, F64]:
        """Spring, volume and inversion-barrier energy (µJ) and gradient (n, 3) mN at x. With ``exempt``
        (per guarded corner) it is ``inf`` when a guarded corner not in ``exempt`` has V/V0 ≤ 0 or
        ≤ its ``floor``, and the exempt corners carry no barrier (they may recover); without it
        inverted corners just carry none. Sets ``last_tension`` and ``last_ratio`` (V/V0 per corner,
        exempt ones not set).

        One compiled pass over corners, springs and tetrahedra (:func:`pipeline.anim.kernels.elastic_energy_grad`);
        fresh output arrays each call, because the solver keeps the last ones of an accepted state."""
        g = np.empty_like(x)
        self.last_tension = np.empty(len(self.d))
        self.last_ratio = np.zeros(len(self.C0))
        h = np.empty(len(x))
        active = self.all_corners if exempt is None else ~exempt
        e = kernels.elastic_energy_grad(np.ascontiguousarray(x), self.e0, self.e1, self.d, self.k0,
                                        self.a2, self.tets, self.V0, self.kv, self.corners, self.C0, self.kb,
                                        BARRIER_RATIO, active, self.C0 if floor is None else floor,
                                        exempt is not None, g, self.last_tension, self.last_ratio, h)
        if not np.isfinite(e):
            return np.inf, np.zeros_like(x)   # a guarded element would invert: the line search backs off
        self.last_hdiag = h
        return float(e), g

    def corner_ratios(self, x: F64) -> F64:
        """V/V0 of the guarded corner tetrahedra at x."""
        out = np.empty(len(self.C0))
        kernels.volume_ratios(np.ascontiguousarray(x), self.corners, self.C0, out)
        return out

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


class Prefactored:
    """A⁻¹ on the rows ``rows`` of a symmetric positive definite A (n × n), for (n, 3) right-hand sides.

    Factored once by SuperLU with the minimum-degree ordering of A + Aᵀ and diagonal pivots, which for
    a symmetric positive definite matrix gives P A Pᵀ = L U with U = D Lᵀ; only L and D are kept (half
    the memory the solve streams) and the two triangular solves run in
    :func:`pipeline.anim.kernels.ldl_solve`, all three columns in one pass."""

    def __init__(self, A: sp.spmatrix, rows: NDArray[np.int64]) -> None:
        sub = sp.csc_matrix(A)[rows][:, rows].tocsc()
        lu = sla.splu(sub, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        if not np.array_equal(lu.perm_r, lu.perm_c) or np.any(lu.U.diagonal() <= 0):
            raise AnimationError("the solver matrix is not positive definite; check the tissue parameters")
        Ls = sp.tril(lu.L.tocsc(), -1).tocsc()
        Ls.sort_indices()
        self.nnz = int(Ls.nnz) + len(rows)
        self.rows = np.asarray(rows, dtype=np.int32)
        order = np.empty(len(rows), dtype=np.int32)
        order[lu.perm_c] = np.arange(len(rows), dtype=np.int32)   # perm_c[i]: position of local row i
        self.factors = (order, Ls.indptr.astype(np.int32), Ls.indices.astype(np.int32),
                        np.ascontiguousarray(Ls.data), 1.0 / lu.U.diagonal())

    def solve(self, q: F64) -> F64:
        """A⁻¹ q on the factored rows, zero elsewhere; q is (n, 3)."""
        out = np.empty_like(q)
        kernels.ldl_solve(np.ascontiguousarray(q), self.rows, *self.factors, out)
        return out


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
        self.jaw_start = 0.0        # jaw opening at the start of the current step
        self.free = ~face.kinematic
        self.time = 0.0
        # nodes near the bone (normalised radius < CONTACT_RADIUS at the last step's end): the only
        # ones the contact term and the pull-back have to look at
        self.near = np.ones(face.n, dtype=bool)
        self.contact_nodes = np.zeros(0, dtype=np.int64)
        self.contact_normals = np.zeros((0, 3))

    def set_controls(self, activations: F64, jaw: float) -> None:
        """Muscle activations (23,) and jaw opening, each clipped to 0..1."""
        a = np.nan_to_num(np.asarray(activations, dtype=np.float64).reshape(N_MUSCLES), nan=0.0)
        self.act = np.clip(a, 0.0, 1.0)
        self.jaw_deg = float(np.clip(np.nan_to_num(jaw), 0.0, 1.0)) * JAW_MAX_DEG

    def _targets(self, back_off: bool = False) -> tuple[F64, tuple[F64, F64]]:
        # the jaw turns at a finite speed towards its commanded opening (a jaw drop takes ~0.1 s);
        # ``back_off`` halves this frame's jaw move (the rest follows in the next frames)
        if back_off:
            self.jaw_now = 0.5 * (self.jaw_start + self.jaw_now)
        else:
            self.jaw_start = self.jaw_now
            step = JAW_SPEED_DEG_S * self.dt
            self.jaw_now += float(np.clip(self.jaw_deg - self.jaw_now, -step, step))
        self.face.skull.jaw_deg = self.jaw_now
        kin = self.face.kinematic_targets(self.jaw_now)
        if self.jaw_now != 0.0:          # a partly carried border must not end up inside the jaw
            kin[~self.free] = self.face.skull.project_out(kin[~self.free])[0]
        return kin, self.face.attach_targets(self.jaw_now)

    def _contact(self, z: F64) -> tuple[float, F64]:
        """Skull contact penalty (µJ) and gradient (n, 3) mN, evaluated on the nodes near bone."""
        g = np.zeros_like(z)
        e, g[self.near] = self.face.skull.contact(z[self.near], CONTACT_MN_PER_MM)
        return e, g

    def _pull_back(self, x_new: F64) -> tuple[F64, NDArray[np.bool_]]:
        """Nodes that entered the skull moved back along their path (all nodes checked), and the
        near-bone set refreshed for the next step."""
        val = self.face.skull.inside_value(x_new)
        self.near = val < CONTACT_RADIUS**2
        moved = np.zeros(len(x_new), dtype=bool)
        inside = val < 1.0
        if inside.any():
            x_new = x_new.copy()
            x_new[inside], moved[inside] = self.face.skull.pull_back(self.x[inside], x_new[inside])
        return x_new, moved

    def _set_contact(self, x: F64, moved: NDArray[np.bool_]) -> None:
        """Nodes the pull-back had to move are in contact: keep them and their outward bone normal
        (finite-difference gradient of the inside value) so the next step cannot push them in."""
        idx = np.nonzero(moved)[0]
        p = x[idx]
        eps = 1e-3
        grad = np.stack([(self.face.skull.inside_value(p + eps * np.eye(3)[k])
                          - self.face.skull.inside_value(p - eps * np.eye(3)[k])) / (2 * eps) for k in range(3)], 1)
        self.contact_nodes = idx
        self.contact_normals = grad / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)[:, None]

    def _unilateral(self, d: F64) -> F64:
        """``d`` with the inward (into-bone) component removed at the contact nodes."""
        c, nrm = self.contact_nodes, self.contact_normals
        if len(c):
            dn = np.einsum("ij,ij->i", d[c], nrm)
            d = d.copy()
            d[c] -= np.minimum(dn, 0.0)[:, None] * nrm
        return d

    def _finish(self, x_new: F64, iterations: int, tether: tuple[F64, F64],
                static_grad: F64 | None = None, step_residual: float = 0.0) -> StepInfo:
        kin = x_new[~self.free].copy()
        x_new, moved = self._pull_back(x_new)
        x_new[~self.free] = kin                 # kinematic nodes follow the bone by definition
        moved &= self.free
        for _ in range(PULL_ROUNDS if moved.any() else 0):   # a pulled-back node may invert a corner
            ratio = self.springs.corner_ratios(x_new)
            if not (ratio <= 0.0).any():
                break
            x_new = self._make_room(x_new, ratio, self.free)[0]
            x_new, again = self._pull_back(x_new)
            x_new[~self.free] = kin
            moved |= again & self.free
        self._set_contact(x_new, moved)
        v = (x_new - self.x) / self.dt
        v[moved] = 0.0
        v[~self.free] = 0.0
        self.x, self.v = x_new, v
        self.time += self.dt
        if static_grad is None:
            _, g, _ = self.springs.energy_grad(x_new, tether)
            static_grad = g + self._contact(x_new)[1] - self.face.muscles.forces(x_new, self.act, self.face.n)
        # at contact nodes the bone carries the force that presses into it (a reaction, not an imbalance)
        c, nrm = self.contact_nodes, self.contact_normals
        if len(c):
            static_grad = static_grad.copy()
            gn = np.einsum("ij,ij->i", static_grad[c], nrm)
            static_grad[c] -= np.maximum(gn, 0.0)[:, None] * nrm
        r = np.linalg.norm(static_grad[self.free & ~moved], axis=1)
        self.static_residual = np.where((self.free & ~moved)[:, None], static_grad, 0.0)
        speed = np.linalg.norm(v, axis=1)
        return StepInfo(float(0.5 * (self.m * speed**2).sum()), float(speed.max()),
                        float(r.max()) if len(r) else 0.0, iterations, step_residual)

    def _make_room(self, z: F64, ratio: F64, movable: NDArray[np.bool_]) -> tuple[F64, F64]:
        """Positions z (corner ratios ``ratio``) after a prescribed move (the jaw's, or the skull
        pull-back) with no guarded corner inverted: the ``movable`` nodes of each inverted corner
        move along the gradient of its volume until it is back at CARRY_RATIO of rest (projected
        like a volume constraint, the moves averaged per node, repeated so the patch can settle).
        The jaw weight's blend squeezes border elements whose nodes it carries by different amounts;
        only their free nodes can make room. Returns z and its corner ratios; a corner still
        inverted stays exempt in the next step and may recover."""
        c = self.springs.corners
        C0 = self.springs.C0
        free = movable.astype(np.float64)
        z = z.copy()
        for _ in range(CARRY_ROUNDS):
            bad = ratio <= 0.0
            if not bad.any():
                break
            t = c[bad]
            p = z[t]                                               # (B, 4, 3)
            u, v, w = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
            g = np.stack([np.zeros_like(u), np.cross(v, w), np.cross(w, u), np.cross(u, v)], 1) / 6.0
            g[:, 0] = -g[:, 1:].sum(1)
            g *= free[t][:, :, None]                               # kinematic nodes stay where the bone puts them
            need = CARRY_RATIO * C0[bad] - ratio[bad] * C0[bad]
            lam = need / np.maximum((g * g).sum((1, 2)), 1e-18)
            acc = np.zeros_like(z)
            cnt = np.zeros(len(z))
            np.add.at(acc, t.ravel(), (lam[:, None, None] * g).reshape(-1, 3))
            np.add.at(cnt, t.ravel(), free[t].ravel())
            sel = cnt > 0
            dz = acc[sel] / cnt[sel, None]
            # short moves: a long one along a near-flat corner's gradient inverts its neighbours
            z[sel] += dz * np.minimum(1.0, CARRY_STEP_MM / np.maximum(np.linalg.norm(dz, axis=1), 1e-12))[:, None]
            ratio = self.springs.corner_ratios(z)
        return z, ratio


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
    """Backward Euler by prefactored L-BFGS on the incremental potential (stable at h = 1/60 s).

    Each step starts from the current positions, whose elastic energy and gradient are kept from the
    previous step's last evaluation, so the usual step costs ONE energy evaluation and one
    prefactored solve (the first quasi-Newton iterate is then the linearly implicit Euler step)."""

    def __init__(self, face: Face, dt: float = 1.0 / 60.0, max_iterations: int = 1,
                 tolerance_mN: float = 1e-3, history: int = 4, step_tolerance_mm: float = 0.0) -> None:
        super().__init__(face, dt)
        h = self.dt
        self.minert = (1.0 + h * self.c) * self.m / h**2          # (n,) kg/s²
        A = self.springs.laplacian() + sp.diags(self.minert)
        self.a_diag = A.diagonal()
        self.fi = np.nonzero(self.free)[0]
        self.h0 = Prefactored(A, self.fi)
        self.max_iterations = max_iterations
        self.tolerance = tolerance_mN
        self.step_tolerance = step_tolerance_mm
        self.history = history
        # L-BFGS curvature pairs (s, y); with one iteration per frame they are kept from step to step
        # (the elastic Hessian changes little between frames, the inertia term not at all)
        self._pairs: tuple[list[F64], list[F64]] = ([], [])
        self.static_residual = np.zeros_like(self.x)
        # elastic energy and gradient at self.x with the exempt corners they were evaluated with
        # (valid while self.x is unchanged)
        self._cache: _Cache | None = None
        self._last: _Cache = (self.x, np.nan, self.x, ~self.springs.all_corners)

    def _apply_h0(self, q: F64) -> F64:
        """S A⁻¹ S q with S = diag(1/√(1 + h_b/A_ii)): the prefactored inverse with the stiffness of the
        active inversion barriers (h_b, per node at the last evaluation) put back on its diagonal,
        symmetric positive definite, so barrier nodes are not sent into the wall by A⁻¹ alone. Only
        with several iterations per frame: playback keeps its curvature pairs across frames, and a
        matrix changing under them kept the test face moving after the muscles relaxed."""
        h = self.springs.last_hdiag
        if self.max_iterations == 1 or not h.any():
            return self.h0.solve(q)
        sc = (1.0 / np.sqrt(1.0 + h / self.a_diag))[:, None]
        return sc * self.h0.solve(sc * q)

    def static_correction_mm(self) -> float:
        """Largest node move the remaining static force imbalance asks for, ‖A⁻¹ r‖∞ (mm), with A the
        prefactored rest stiffness (+ inertia, 0.03 % of it at 1/60 s): the distance still to go."""
        return float(np.linalg.norm(self._apply_h0(self.static_residual), axis=1).max())

    def _elastic(self, z: F64, tether: tuple[F64, F64], exempt: NDArray[np.bool_], floor: F64) -> tuple[float, F64]:
        sp_ = self.springs
        c = self._cache
        if c is not None and c[0] is z and np.array_equal(c[3], exempt):
            self._last = c
            e, g = c[1], c[2]
        else:
            e, g = sp_.elastic(z, exempt, floor)
            if not np.isfinite(e):
                return e, g
            self._last = (z, e, g, exempt)
        e_t, g_t = sp_.tether(z, tether)
        return e + e_t, g + g_t

    def _energy(self, z: F64, y: F64, tether: tuple[F64, F64], f_mus: F64,
                exempt: NDArray[np.bool_], floor: F64) -> tuple[float, F64, F64]:
        """Incremental potential (µJ), its gradient and the static part of the gradient (mN); inf
        where a guarded corner not in ``exempt`` is inverted or below its ``floor`` (V/V0)."""
        e, g = self._elastic(z, tether, exempt, floor)
        if not np.isfinite(e):
            return e, g, g
        ec, gc = self._contact(z)
        dz = z - y
        gs = g + gc - f_mus
        e += ec + 0.5 * float((self.minert * np.einsum("ij,ij->i", dz, dz)).sum()) - float((f_mus * z).sum())
        return e, gs + self.minert[:, None] * dz, gs

    def _direction(self, g: F64) -> tuple[F64, float]:
        """L-BFGS direction (two-loop recursion, prefactored A⁻¹ as the initial inverse Hessian) with
        the into-bone part removed at contact nodes, and its slope g·d; falls back to −A⁻¹g (and
        drops the pairs) when that is not a descent direction."""
        S, Y = self._pairs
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
        d = self._unilateral(-r)
        slope = float((g * d).sum())
        if slope >= 0 and S:
            S.clear()
            Y.clear()
            d = self._unilateral(-self._apply_h0(g))
            slope = float((g * d).sum())
        return d, slope

    def _line_search(self, z: F64, d: F64, e: float, slope: float, y: F64, tether: tuple[F64, F64],
                     f_mus: F64, exempt: NDArray[np.bool_], floor: F64) -> tuple[F64, float, F64, F64] | None:
        """Backtracking (Armijo) along d from z: the first trial that inverts no tissue element and
        lowers the incremental potential enough, as (z, E, ∇E, static gradient); None if none does."""
        if slope >= 0:
            return None
        t = 1.0
        for _ in range(16):
            z_new = z + t * d
            e_new, g_new, gs_new = self._energy(z_new, y, tether, f_mus, exempt, floor)
            if np.isfinite(e_new) and e_new <= e + 1e-4 * t * slope:
                return z_new, e_new, g_new, gs_new
            t *= 0.5
        return None

    def _start(self, kin: F64) -> tuple[F64, F64]:
        """The step's start: the current positions with the kinematic nodes at ``kin`` and room made
        for them (:meth:`_make_room`), and its guarded corners' V/V0."""
        if np.array_equal(self.x[~self.free], kin[~self.free]):
            z = self.x                                   # the cached evaluation applies
        else:
            z = self.x.copy()
            z[~self.free] = kin[~self.free]
        ratio = self.springs.corner_ratios(z)
        if (ratio <= 0.0).any():
            z, ratio = self._make_room(z, ratio, self.free)
        return z, ratio

    def step(self) -> StepInfo:
        h = self.dt
        kin, tether = self._targets()
        z, ratio = self._start(kin)
        for _ in range(JAW_BACK_OFFS):     # the free nodes could not make room for the jaw's move
            if not (ratio <= 0.0).any() or self.jaw_now == self.jaw_start:
                break
            kin, tether = self._targets(back_off=True)
            z, ratio = self._start(kin)
        f_mus = self.face.muscles.forces(self.x, self.act, self.face.n)
        y = self.x + h * self.v / (1.0 + h * self.c)[:, None]
        # Corners still inverted when the step starts may recover; no iteration may invert another
        # one, nor shrink one below CORNER_STEP_FLOOR of its volume: no corner jumps next to the
        # barrier's wall, where its gradient would stall the line search.
        exempt = ratio <= 0.0
        floor = self.springs.floor_scale * ratio
        e, g, gs = self._energy(z, y, tether, f_mus, exempt, floor)
        if self.max_iterations > 1:
            # several iterations: the inertial prediction y is the better start when it is admissible,
            # and each step builds its own curvature pairs (kept pairs made the 8-iteration runs
            # oscillate on the mirrored random-activation test face)
            self._pairs = ([], [])
            z_pred = y.copy()
            z_pred[~self.free] = kin[~self.free]
            e_p, g_p, gs_p = self._energy(z_pred, y, tether, f_mus, exempt, floor)
            if np.isfinite(e_p):
                z, e, g, gs = z_pred, e_p, g_p, gs_p
                floor = self.springs.floor_scale * self.springs.last_ratio
        g[~self.free] = 0.0
        S, Y = self._pairs
        it = 0
        for it in range(1, self.max_iterations + 1):
            if np.abs(g).max() < self.tolerance:
                it -= 1
                break
            d, slope = self._direction(g)
            if it > 1 and float((d * d).sum(1).max()) < self.step_tolerance**2:
                it -= 1                                        # what is left to move is negligible
                break
            found = self._line_search(z, d, e, slope, y, tether, f_mus, exempt, floor)
            if found is None and S:                            # stale curvature pairs: plain A⁻¹ step
                S.clear()
                Y.clear()
                d, slope = self._direction(g)
                found = self._line_search(z, d, e, slope, y, tether, f_mus, exempt, floor)
            if found is None:
                it -= 1
                break                                           # no decrease possible: converged
            z_new, e_new, g_new, gs_new = found
            g_new[~self.free] = 0.0
            s_step, y_step = z_new - z, g_new - g
            if float((s_step * y_step).sum()) > 1e-12:
                S.append(s_step)
                Y.append(y_step)
                if len(S) > self.history:
                    S.pop(0)
                    Y.pop(0)
            z, e, g, gs = z_new, e_new, g_new, gs_new
            floor = self.springs.floor_scale * self.springs.last_ratio   # the accepted trial was evaluated last
        cache = self._last
        info = self._finish(z, it, tether, gs, float(np.linalg.norm(g, axis=1).max()))
        # the last evaluation describes the new state unless the bone moved a node
        self._cache = cache if cache[0] is z and self.x is z else None
        return info


def stable_symplectic_dt(face: Face, safety: float = 0.9) -> float:
    """Largest semi-implicit Euler step (s) by the Gershgorin bound on ω_max² of M⁻¹K at rest."""
    K = Springs(face).laplacian()
    row = np.asarray(abs(K).sum(axis=1)).ravel()
    free = ~face.kinematic
    omega2 = float((row[free] / face.skin.mass[free]).max())
    return safety * 2.0 / np.sqrt(omega2)
