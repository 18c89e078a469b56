"""Stage 3: registration of the views into the model frame.

1. Landmarks (RGB pixels) → 3-D through the range image (docs/frames.md pixel mapping).
2. The paper's Eq. 1–3, E(R, t) = Σ‖M·uᵢ − u′ᵢ‖², minimised by Powell's conjugate directions,
   starting from the measured turntable angle and the calibrated axis; the closed-form Kabsch
   optimum is computed as a cross-check and the disagreement reported.
3. Point-to-plane ICP over the overlaps, all non-reference views solved together in one
   Gauss–Newton system (every pairwise overlap contributes), with robust outlier rejection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial.transform import Rotation

from pipeline.geometry import Intrinsics, apply, homogeneous, invert, pixel_rays, project_points
from pipeline.recon.compiled import Kernels
from pipeline.recon.errors import LandmarkError, RegistrationError
from pipeline.recon.powell import powell_landmark_energy, rotvec_matrix
from pipeline.recon.rangemesh import RangeMesh, inverse_variance

kernels = Kernels(__name__, __file__)

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RegistrationConfig:
    """reference: the view held fixed; min_landmarks: common landmarks needed per view;
    landmark_reject_mm: landmarks further than this from the best 3-landmark consensus fit are dropped;
    max_landmark_rms_mm: a landmark fit worse than this means registration did not converge;
    landmark_weights: "anisotropic" (Mahalanobis: each click uncertain by ``landmark_click_px`` RGB px
    along the surface, ``landmark_floor_mm`` in every direction), "sensitivity" or "confidence";
    landmark_loss, landmark_loss_c, landmark_irls: with "anisotropic" weights, Powell's minimum is
    reweighted ``landmark_irls`` times by the M-estimator ``landmark_loss`` ("tukey", "cauchy",
    "huber"; "none": off) of each landmark's Mahalanobis distance, constant c in σ units;
    prior: MAP with the turntable pose as a Gaussian prior, σ from ``head_motion_deg``/``_mm`` of the
    subject in each view and ``turntable_angle_deg`` (off: the landmarks alone, as the paper);
    icp_*: ICP iterations, stride over the grid, initial and minimum rejection distance,
    max normal disagreement, minimum overlap correspondences per pair, convergence tolerances;
    icp_weights "inverse_variance" (each residual by its variance from both samples' measured depth
    noise, ``icp_target_variance`` = the fitted surface's variance relative to one sample's) or
    "confidence" (the former: product of confidence-scaled inverse variances); icp_loss
    "tukey"/"cauchy"/"huber" with constant ``icp_loss_c`` × the MAD scale of the standardised
    residuals; icp_target "quadric" (the other view's local quadratics, ``icp_fit_radius_px``,
    ``icp_fit_irls`` reweightings), "grid_quadric" (its samples moved onto them, bilinear) or
    "samples" (its samples, bilinear); icp_edge_px: samples at most this far from a missing one are
    left out; icp_max_incidence_deg: correspondences seen more obliquely by either view are left out."""

    reference: str = "front"
    min_landmarks: int = 3
    collinear_ratio: float = 0.05
    max_landmark_rms_mm: float = 6.0
    landmark_reject_mm: float = 6.0
    min_landmark_confidence: float = 0.1
    landmark_weights: str = "anisotropic"  # Mahalanobis (click along the surface); "sensitivity"; "confidence"
    landmark_click_px: float = 1.0
    landmark_floor_mm: float = 0.1
    landmark_loss: str = "tukey"  # on the Mahalanobis distances; "none", "cauchy", "huber"
    landmark_loss_c: float = 4.685
    landmark_irls: int = 5
    prior: bool = True
    head_motion_deg: float = 1.5
    head_motion_mm: float = 2.0
    turntable_angle_deg: float = 0.05
    landmark_weight_power: float = 0.0  # with "confidence": weight = (confidence product) ** power
    landmark_hole_fit_px: int = 4
    landmark_hole_fit_rms_mm: float = 3.0
    icp: bool = True
    icp_iterations: int = 30
    icp_stride: int = 1
    icp_reject_mm: float = 5.0
    icp_reject_min_mm: float = 0.6
    icp_reject_k: float = 3.0
    icp_max_normal_deg: float = 40.0
    icp_min_overlap: int = 300
    icp_tol_deg: float = 5e-4
    icp_tol_mm: float = 5e-4
    icp_max_step_mm: float = 10.0
    icp_pairs: str = "all"  # "all" overlaps at once, or "reference": each view against the reference only
    icp_weights: str = "inverse_variance"
    icp_loss: str = "tukey"
    icp_loss_c: float = 4.685
    icp_target: str = "quadric"
    icp_target_variance: float = 0.2
    icp_edge_px: float = 0.0
    icp_fit_radius_px: int = 2
    icp_fit_irls: int = 2
    icp_max_incidence_deg: float = 85.0


@dataclass
class ViewPoseInit:
    name: str
    T_model_from_scanner: F64  # from the turntable angle and the calibrated axis


@dataclass
class Registration:
    """Per-view poses (4×4, model_from_scanner) and the figures of each step."""

    T_turntable: dict[str, F64]
    T_landmark: dict[str, F64]
    T_final: dict[str, F64]
    landmarks_model: dict[str, dict[str, F64]]  # per view: name -> model-frame point after registration
    report: dict[str, object] = field(default_factory=dict)
    T_landmark_alone: dict[str, F64] = field(default_factory=dict)  # landmarks without the turntable prior


def rgb_to_range_px(uv_rgb: F64) -> F64:
    """RGB pixel centres → range pixel coordinates (docs/frames.md)."""
    return (np.asarray(uv_rgb, dtype=np.float64) - 0.5) / 2.0


def sample_grid(points: F64, uv: F64) -> tuple[F64, NDArray[np.bool_]]:
    """Bilinear sample of an (H, W, C) grid at range pixel coords (N, 2); valid only if all 4 corners are."""
    h, w = points.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    fu = np.clip(u - u0, 0, 1)[:, None]
    fv = np.clip(v - v0, 0, 1)[:, None]
    p00, p01 = points[v0, u0], points[v0, u0 + 1]
    p10, p11 = points[v0 + 1, u0], points[v0 + 1, u0 + 1]
    out = (1 - fv) * ((1 - fu) * p00 + fu * p01) + fv * ((1 - fu) * p10 + fu * p11)
    ok = inside & np.all(np.isfinite(out), axis=1)
    return out, ok


def _depth_across_hole(points: F64, uv: F64, radius: int, max_rms_mm: float = np.inf) -> F64 | None:
    """Scanner-frame point at range pixel ``uv`` from a quadratic depth fit to the valid samples of
    the surrounding (2r+1)² window; None if they do not surround it, or if the fit misses them by more
    than ``max_rms_mm`` RMS (a window across a depth step: the hole is a silhouette's or a shadow's,
    and the fit a blend of the near and far surfaces)."""
    h, w = points.shape[:2]
    u0, v0 = int(round(uv[0])), int(round(uv[1]))
    vs, us = slice(max(v0 - radius, 0), min(v0 + radius + 1, h)), slice(max(u0 - radius, 0), min(u0 + radius + 1, w))
    vi, ui = np.mgrid[vs, us]
    z = points[vs, us, 2]
    ok = np.isfinite(z)
    if ok.sum() < 12:
        return None
    du, dv = ui[ok] - uv[0], vi[ok] - uv[1]
    # surrounded: valid samples on all four sides
    if not ((du < -1).any() and (du > 1).any() and (dv < -1).any() and (dv > 1).any()):
        return None
    A = np.stack([np.ones_like(du), du, dv, du * du, dv * dv, du * dv], axis=1)
    coef = np.linalg.lstsq(A, z[ok], rcond=None)[0]
    if not np.sqrt(np.mean((A @ coef - z[ok]) ** 2)) <= max_rms_mm:
        return None
    zc = float(coef[0])
    # the ray through uv: points are (x_n z, y_n z, z); x_n, y_n interpolate linearly in pixels
    pn = points[vs, us][ok] / z[ok][:, None]
    B = np.stack([np.ones_like(du), du, dv], axis=1)
    xn = np.linalg.lstsq(B, pn[:, 0], rcond=None)[0][0]
    yn = np.linalg.lstsq(B, pn[:, 1], rcond=None)[0][0]
    return np.array([xn * zc, yn * zc, zc])


def _focal_rgb(points: F64) -> F64 | None:
    """Focal lengths (fx, fy) in RGB px from the grid itself: normalised coordinates x/z step by
    1/fx per range column (docs/frames.md: the RGB image has twice the resolution)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = points[..., 0] / points[..., 2], points[..., 1] / points[..., 2]
        dx, dy = np.diff(xn, axis=1), np.diff(yn, axis=0)
    dx, dy = dx[np.isfinite(dx)], dy[np.isfinite(dy)]
    if not len(dx) or not len(dy):
        return None
    return np.array([2.0 / np.median(dx), 2.0 / np.median(dy)])


def click_jacobian(p: F64, n: F64, f_rgb: F64) -> F64:
    """(3, 2) move (mm per RGB px) of the surface point p (scanner frame) when its click moves by one
    pixel along u and v: the shifted pixel's ray meets the tangent plane (normal n) at p. Along a
    slope seen obliquely the point runs far; across the normal it does not move at all."""
    n = n / max(float(np.linalg.norm(n)), 1e-12)
    d = p / p[2]  # the ray (x_n, y_n, 1)
    nd = float(n @ d)
    nd = np.copysign(max(abs(nd), 0.05), nd)  # grazing: cap the stretch at 20×
    t = p[2]
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    return np.stack([t * (ex - d * n[0] / nd) / f_rgb[0], t * (ey - d * n[1] / nd) / f_rgb[1]], axis=1)


def landmarks_3d(view: str, mesh: RangeMesh, landmarks_rgb: dict[str, tuple[float, float]],
                 skipped: list[str] | None = None, min_confidence: float = 0.0,
                 confidence: dict[str, float] | None = None, hole_fit_px: int = 0,
                 sensitivity: dict[str, float] | None = None,
                 jacobian: dict[str, F64] | None = None, hole_fit_rms_mm: float = np.inf) -> dict[str, F64]:
    """Scanner-frame 3-D landmarks (mm) of one view, bilinear on the range grid.

    A landmark outside the image raises LandmarkError naming the view and landmark. One over missing
    range data (a dark eyebrow, a pupil) or where the sample confidence is below ``min_confidence``
    (grazing incidence or next to a hole, where a one-pixel click error moves the point by
    millimetres) is left out and its name appended to ``skipped``. ``sensitivity`` gets the RMS move
    (mm) of the point per RGB pixel of click error, ``jacobian`` the (3, 2) move per RGB pixel along u
    and v (scanner frame; the two tangents of the surface under the click). Hole fits get neither.
    """
    h, w = mesh.points.shape[:2]
    out: dict[str, F64] = {}
    names = list(landmarks_rgb)
    if not names:
        return out
    uv_rgb = np.array([landmarks_rgb[k] for k in names], dtype=np.float64).reshape(-1, 2)
    for name, (u, v) in zip(names, uv_rgb, strict=True):
        if not (np.isfinite(u) and np.isfinite(v)) or u < -0.5 or v < -0.5 or u > 2 * w - 0.5 or v > 2 * h - 0.5:
            raise LandmarkError(f"view {view}: landmark {name} at RGB pixel ({u:.1f}, {v:.1f}) is outside the "
                                f"{2 * w}×{2 * h} image; re-place it in `station session`")
    f_rgb = _focal_rgb(mesh.points) if jacobian is not None else None
    n = len(names)
    uv = rgb_to_range_px(uv_rgb)
    # every landmark at once: its point, then ±0.5 range px (±1 RGB px) along u and v
    steps = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]])
    p_all, ok_all = sample_grid(mesh.points, np.concatenate([uv, (uv[:, None] + steps).reshape(-1, 2)]))
    q_all, okq_all = p_all[n:].reshape(n, 4, 3), ok_all[n:].reshape(n, 4)
    c_all = sample_grid(mesh.confidence[..., None], uv)[0][:, 0]
    n_all, okn_all = sample_grid(mesh.normals, uv) if jacobian is not None else (None, None)
    for i, name in enumerate(names):
        p, ok, c = p_all[i], bool(ok_all[i]), float(c_all[i])
        if not ok and hole_fit_px > 0:
            # over a small hole (dark brow, pupil): the depth of a quadratic fitted to the samples around
            q = _depth_across_hole(mesh.points, uv[i], hole_fit_px, hole_fit_rms_mm)
            if q is not None:
                p, ok, c = q, True, float(min_confidence)
        if not ok or c < min_confidence:
            if skipped is not None:
                skipped.append(name)
            continue
        out[name] = p
        if confidence is not None:
            confidence[name] = c
        if sensitivity is not None:
            # how far the point moves per RGB pixel of click error (±1 px); large on slopes seen obliquely
            dq = np.linalg.norm(q_all[i][okq_all[i]] - p, axis=1)
            sensitivity[name] = float(np.sqrt(np.mean(dq**2))) if okq_all[i].sum() >= 2 else np.inf
        if jacobian is not None and n_all is not None and okn_all is not None and okn_all[i] and f_rgb is not None:
            jacobian[name] = click_jacobian(p, n_all[i], f_rgb)
    return out


def rotvec_T(x: F64, centre: F64) -> F64:
    """Rigid transform from 6 parameters: rotation vector (rad) about ``centre`` and translation (mm)."""
    R = rotvec_matrix(np.asarray(x[:3], dtype=np.float64))
    return homogeneous(R, centre - R @ centre + x[3:6])


def kabsch(src: F64, dst: F64, w: F64 | None = None) -> F64:
    """Closed-form (weighted) least-squares rigid transform (4×4) taking src (N, 3) onto dst (N, 3)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=np.float64)
    cs, cd = (w[:, None] * src).sum(0) / w.sum(), (w[:, None] * dst).sum(0) / w.sum()
    H = (w[:, None] * (src - cs)).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return homogeneous(R, cd - R @ cs)


def rotation_angle_deg(R: F64) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def landmark_energy_args(src: F64, dst: F64, w: F64 | None = None, prior: F64 | None = None
                         ) -> tuple[F64, tuple[F64, F64, F64, F64, F64]]:
    """The landmarks' centroid and the trailing arguments of ``landmark_energy(x, *args)`` (see
    :func:`powell_landmarks`): src about the centroid, the centroid, dst, the (N, 3, 3) weights and
    the prior; x then holds the rotation vector about the centroid (rad) and the translation (mm)."""
    centre = src.mean(0)
    wt = np.ones(len(src)) if w is None else np.asarray(w, dtype=np.float64)
    # (N,) scalar weights, or (N, 3, 3) inverse covariances (Mahalanobis form of Eq. 1)
    W = wt[:, None, None] * np.eye(3) if wt.ndim == 1 else wt
    pr = np.zeros(6) if prior is None else np.asarray(prior, dtype=np.float64)
    # apply(rotvec_T(x, centre), src) − dst = R (src − centre) + centre + t − dst
    return centre, (np.ascontiguousarray(src - centre), centre, np.ascontiguousarray(dst, dtype=np.float64),
                    np.ascontiguousarray(W, dtype=np.float64), pr)


def powell_landmarks(src: F64, dst: F64, w: F64 | None = None,
                     prior: F64 | None = None) -> tuple[F64, dict[str, float]]:
    """Minimise Eq. 1, E = Σ wᵢ‖M·uᵢ − u′ᵢ‖², over M (Eq. 2–3) with Powell's conjugate directions
    (wᵢ = 1 is the paper's form). ``w`` (N,) scalar weights, or (N, 3, 3) matrices Wᵢ for
    E = Σ rᵢᵀ Wᵢ rᵢ with rᵢ = M·uᵢ − u′ᵢ (Wᵢ = inverse covariance of rᵢ). ``prior`` (6,): inverse
    variances of M's rotation vector (rad⁻², about the landmarks' centroid) and translation (mm⁻²),
    adding Σ priorⱼ xⱼ² (a Gaussian prior centred on M = I, i.e. on the turntable pose)."""
    centre, args = landmark_energy_args(src, dst, w, prior)
    # compiled (pipeline.recon.powell): xtol is the line minima's own precision, 1e-6 / 1e-8 being
    # what scipy's Powell used with its xtol 1e-8 / 1e-10 (it hands its Brent 100 × xtol)
    x1, _, n1, ok1 = powell_landmark_energy(np.zeros(6), *args, 1e-6, 1e-12, 20000)
    # the line minima stop at their tolerance; a second start from that answer, directions reset, polishes it
    x2, f2, n2, ok2 = powell_landmark_energy(x1, *args, 1e-8, 1e-14, 20000)
    T = rotvec_T(x2, centre)
    return T, {"energy_mm2": float(f2), "evaluations": int(n1 + n2), "converged": bool(ok1 and ok2)}


def turntable_prior(config: RegistrationConfig) -> F64:
    """Inverse variances (6,) of the correction from the turntable pose of a view to its true pose,
    relative to the reference view: both views' head motion (``head_motion_deg``/``_mm`` σ each)
    plus the turntable's angle error; zeros (no prior) when ``prior`` is off."""
    if not config.prior:
        return np.zeros(6)
    var_rot = 2.0 * np.radians(config.head_motion_deg) ** 2 + np.radians(config.turntable_angle_deg) ** 2
    var_tr = 2.0 * config.head_motion_mm ** 2
    return np.array([1.0 / var_rot] * 3 + [1.0 / var_tr] * 3)


@kernels.helper()
def _plane_frame(p0: F64, p1: F64, p2: F64, E: F64) -> None:
    """E (3, 3) ← right-handed orthonormal frame (columns: along p1 − p0, in-plane across it,
    normal) of the plane through three points."""
    a0, a1, a2 = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    b0, b1, b2 = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
    la = max(np.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-300)
    n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    ln = max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-300)
    E[0, 0], E[1, 0], E[2, 0] = a0 / la, a1 / la, a2 / la
    E[0, 2], E[1, 2], E[2, 2] = n0 / ln, n1 / ln, n2 / ln
    E[0, 1] = E[1, 2] * E[2, 0] - E[2, 2] * E[1, 0]
    E[1, 1] = E[2, 2] * E[0, 0] - E[0, 2] * E[2, 0]
    E[2, 1] = E[0, 2] * E[1, 0] - E[1, 2] * E[0, 0]


@kernels.export("Tuple((int64, boolean[::1]))(float64[:, ::1], float64[:, ::1], float64)")
def _consensus_kernel(src: F64, dst: F64, tol_mm: float) -> tuple[int, NDArray[np.bool_]]:
    """Best 3-landmark rigid fit of src → dst (N, 3) mm over all triplets i < j < k (lexicographic):
    its inlier count (−1 if every triplet is near-collinear) and inlier mask. Three points span a
    plane, so the Kabsch rotation (the SVD's, no reflection) is the one taking src's plane onto dst's
    followed by the 2-D Procrustes rotation in it; of the two ways to map the plane's normal, the
    one with the larger 2-D correlation (σ₁ + σ₂ against σ₁ − σ₂) is Kabsch's."""
    n = src.shape[0]
    best_count, best_sse = -1, 0.0
    best = np.zeros(n, dtype=np.bool_)
    e = np.empty(n)
    xs, xd = np.empty((3, 3)), np.empty((3, 3))  # centred triplets, one point a row
    Es, Fd, R = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    ps, pd = np.empty((3, 2)), np.empty((3, 2))  # in-plane coordinates
    cs, cd, t = np.empty(3), np.empty(3), np.empty(3)
    for i in range(n - 2):
        for j in range(i + 1, n - 1):
            for k in range(j + 1, n):
                for a in range(3):
                    cs[a] = (src[i, a] + src[j, a] + src[k, a]) / 3.0
                    cd[a] = (dst[i, a] + dst[j, a] + dst[k, a]) / 3.0
                    xs[0, a], xs[1, a], xs[2, a] = src[i, a] - cs[a], src[j, a] - cs[a], src[k, a] - cs[a]
                    xd[0, a], xd[1, a], xd[2, a] = dst[i, a] - cd[a], dst[j, a] - cd[a], dst[k, a] - cd[a]
                # near-collinear dst triplet (σ₂ ≤ 0.1 σ₁ of the centred points) fixes no rotation about
                # its line; σ₁² + σ₂² = tr G, σ₁²σ₂² = e₂(G) (sum of G's principal 2×2 minors), G = xdᵀxd
                g00 = xd[0, 0] ** 2 + xd[1, 0] ** 2 + xd[2, 0] ** 2
                g11 = xd[0, 1] ** 2 + xd[1, 1] ** 2 + xd[2, 1] ** 2
                g22 = xd[0, 2] ** 2 + xd[1, 2] ** 2 + xd[2, 2] ** 2
                g01 = xd[0, 0] * xd[0, 1] + xd[1, 0] * xd[1, 1] + xd[2, 0] * xd[2, 1]
                g02 = xd[0, 0] * xd[0, 2] + xd[1, 0] * xd[1, 2] + xd[2, 0] * xd[2, 2]
                g12 = xd[0, 1] * xd[0, 2] + xd[1, 1] * xd[1, 2] + xd[2, 1] * xd[2, 2]
                tr = g00 + g11 + g22
                e2 = g00 * g11 - g01 * g01 + g00 * g22 - g02 * g02 + g11 * g22 - g12 * g12
                s1 = 0.5 * (tr + np.sqrt(max(tr * tr - 4.0 * e2, 0.0)))  # σ₁²
                if not (s1 > 1e-18 and e2 / s1 > 0.01 * s1):
                    continue
                _plane_frame(src[i], src[j], src[k], Es)
                _plane_frame(dst[i], dst[j], dst[k], Fd)
                for m in range(3):
                    for c in range(2):
                        ps[m, c] = xs[m, 0] * Es[0, c] + xs[m, 1] * Es[1, c] + xs[m, 2] * Es[2, c]
                        pd[m, c] = xd[m, 0] * Fd[0, c] + xd[m, 1] * Fd[1, c] + xd[m, 2] * Fd[2, c]
                C, S, Cf, Sf = 0.0, 0.0, 0.0, 0.0
                for m in range(3):
                    C += ps[m, 0] * pd[m, 0] + ps[m, 1] * pd[m, 1]
                    S += ps[m, 0] * pd[m, 1] - ps[m, 1] * pd[m, 0]
                    Cf += ps[m, 0] * pd[m, 0] - ps[m, 1] * pd[m, 1]
                    Sf += ps[m, 0] * pd[m, 1] + ps[m, 1] * pd[m, 0]
                if Cf * Cf + Sf * Sf > C * C + S * S:  # normal onto −normal: src frame (e1, −e2, −n)
                    for a in range(3):
                        Es[a, 1], Es[a, 2] = -Es[a, 1], -Es[a, 2]
                    C, S = Cf, Sf
                r = max(np.sqrt(C * C + S * S), 1e-300)
                co, si = C / r, S / r
                # R = Fd · [[co, −si, 0], [si, co, 0], [0, 0, 1]] · Esᵀ
                for a in range(3):
                    f0 = Fd[a, 0] * co + Fd[a, 1] * si
                    f1 = -Fd[a, 0] * si + Fd[a, 1] * co
                    for b in range(3):
                        R[a, b] = f0 * Es[b, 0] + f1 * Es[b, 1] + Fd[a, 2] * Es[b, 2]
                    t[a] = cd[a] - (R[a, 0] * cs[0] + R[a, 1] * cs[1] + R[a, 2] * cs[2])
                count, sse = 0, 0.0
                for m in range(n):
                    d2 = 0.0
                    for a in range(3):
                        ra = R[a, 0] * src[m, 0] + R[a, 1] * src[m, 1] + R[a, 2] * src[m, 2] + t[a] - dst[m, a]
                        d2 += ra * ra
                    e[m] = np.sqrt(d2)
                    if e[m] < tol_mm:
                        count += 1
                        sse += d2
                    else:
                        sse += tol_mm * tol_mm
                if count > best_count or (count == best_count and sse < best_sse):
                    best_count, best_sse = count, sse
                    for m in range(n):
                        best[m] = e[m] < tol_mm
    return best_count, best


def consensus_inliers(src: F64, dst: F64, tol_mm: float, min_count: int) -> NDArray[np.bool_]:
    """Landmarks consistent (within tol_mm) with the best rigid fit of any three of them (all triplets).

    Best: most inliers, then the least truncated squared error Σ min(eᵢ, tol_mm)²; the first such
    triplet in lexicographic order. Near-collinear triplets (in dst) are not tried. Compiled: 40
    landmarks are 9,880 triplets, each a closed-form Kabsch fit and an inlier count."""
    n = len(src)
    if n <= min_count:
        return np.ones(n, dtype=bool)
    count, best = _consensus_kernel(np.ascontiguousarray(src, dtype=np.float64),
                                    np.ascontiguousarray(dst, dtype=np.float64), float(tol_mm))
    return best if count >= 0 and best.sum() >= min_count else np.ones(n, dtype=bool)


def _spread(pts: F64) -> float:
    """Second over first singular value of the centred points (N, 3): 0 for points on a line."""
    s = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 1e-9 else 0.0


def _check_spread(view: str, names: list[str], pts: F64, ratio: float) -> None:
    if _spread(pts) < ratio:
        raise LandmarkError(f"view {view}: landmarks {', '.join(names)} are (nearly) collinear, so the rotation "
                            "about their line is undetermined; add a landmark off that line")


def solve_landmarks(src: F64, dst: F64, confidence: F64, config: RegistrationConfig,
                    inliers: NDArray[np.bool_] | None = None,
                    prior_on: bool = True) -> tuple[F64, dict[str, float], F64, F64, F64, F64]:
    """Eq. 1–3 on corresponding model-frame landmarks src → dst (N, 3) mm: the landmarks outside the
    best 3-landmark consensus are dropped (unless ``inliers`` is given), then Powell's minimum;
    with ``prior_on`` and ``config.prior`` the turntable prior joins the energy (MAP), else the
    landmarks alone decide. With Mahalanobis weights ((N, 3, 3) inverse covariances) the minimum
    is reweighted ``landmark_irls`` times by ``landmark_loss`` of each landmark's Mahalanobis
    distance (a standardised residual: the covariances are in mm², the residuals in mm).

    Returns (M 4×4, Powell info, the kept src, dst and their weights, and each kept landmark's
    robust factor in [0, 1] on its weight: ones without reweighting)."""
    # a landmark on a steep slope seen obliquely lands far off: keep the largest consensus set
    keep = consensus_inliers(src, dst, config.landmark_reject_mm, config.min_landmarks) if inliers is None \
        else inliers
    # weight: how reliably each landmark's 3-D point follows from its click in both views;
    # one pixel of click error moves a point further on a slope seen obliquely
    # ("anisotropic": (N, 3, 3) inverse covariances; "sensitivity": inverse variances)
    direct = config.landmark_weights in ("anisotropic", "sensitivity")
    w = confidence[keep] if direct else confidence[keep] ** config.landmark_weight_power
    W = w[:, None, None] * np.eye(3) if w.ndim == 1 else w
    s, d = src[keep], dst[keep]
    prior = turntable_prior(config) if prior_on else np.zeros(6)
    M, info = powell_landmarks(s, d, W, prior)
    f = np.ones(len(s))
    if config.landmark_loss != "none" and w.ndim == 3:
        # a click on a crease or across a depth step lands further off than its covariance says
        for _ in range(config.landmark_irls):
            r = apply(M, s) - d
            f_new = robust_weights(np.sqrt(np.einsum("ni,nij,nj->n", r, W, r)), config.landmark_loss,
                                   config.landmark_loss_c)
            alive = d[f_new > 0]
            if len(alive) < config.min_landmarks or _spread(alive) < config.collinear_ratio:
                break  # the landmarks it would keep leave the pose undetermined
            f = f_new
            M, info = powell_landmarks(s, d, W * f[:, None, None], prior)
    return M, info, s, d, w, f


def landmark_covariance(jac: F64 | None, T_model_from_scanner: F64, config: RegistrationConfig) -> F64:
    """Model-frame covariance (3×3, mm²) of one view's 3-D landmark: a click error of
    ``landmark_click_px`` (RGB px, isotropic) moves the point along the surface by J·δ, so the
    covariance is σ² J Jᵀ (flat across the surface normal), plus ``landmark_floor_mm``² isotropic
    (range noise, curvature, the operator's anatomical uncertainty). Without J (a hole fit) the
    point is taken as uncertain as 3 mm per pixel in every direction."""
    s2 = config.landmark_click_px ** 2
    floor2 = config.landmark_floor_mm ** 2
    if jac is None:
        return (s2 * 9.0 + floor2) * np.eye(3)
    R = T_model_from_scanner[:3, :3]
    Jm = R @ jac
    return s2 * (Jm @ Jm.T) + floor2 * np.eye(3)


def register_landmarks(meshes: dict[str, RangeMesh], landmarks_rgb: dict[str, dict[str, tuple[float, float]]],
                       T_init: dict[str, F64], config: RegistrationConfig
                       ) -> tuple[dict[str, F64], dict[str, object], dict[str, F64]]:
    """Landmark registration of every view onto the reference view, in the model frame.

    Returns the poses used (MAP with the turntable prior when ``config.prior``, else the landmarks
    alone), the report, and the landmarks-alone poses."""
    ref = config.reference
    if ref not in meshes:
        raise RegistrationError(f"reference view {ref} is missing from the session")
    if config.landmark_loss not in ("none", "tukey", "cauchy", "huber"):
        raise RegistrationError(f"registration.landmark_loss must be 'none', 'tukey', 'cauchy' or 'huber', "
                                f"got {config.landmark_loss!r}")
    no_range: dict[str, list[str]] = {v: [] for v in meshes}
    lm_conf: dict[str, dict[str, float]] = {v: {} for v in meshes}
    lm_sens: dict[str, dict[str, float]] = {v: {} for v in meshes}
    lm_jac: dict[str, dict[str, F64]] = {v: {} for v in meshes}
    lm3 = {v: landmarks_3d(v, meshes[v], landmarks_rgb.get(v, {}), no_range[v], config.min_landmark_confidence,
                           lm_conf[v], config.landmark_hole_fit_px, lm_sens[v], lm_jac[v],
                           config.landmark_hole_fit_rms_mm) for v in meshes}
    ref_model = {k: apply(T_init[ref], p[None])[0] for k, p in lm3[ref].items()}
    T_out: dict[str, F64] = {ref: T_init[ref]}
    T_alone: dict[str, F64] = {ref: T_init[ref]}
    rep: dict[str, object] = {}
    for v in meshes:
        if v == ref:
            continue
        common = sorted(set(lm3[v]) & set(ref_model))
        if len(common) < config.min_landmarks:
            gone = sorted(set(no_range[v]) | set(no_range[ref]))
            raise LandmarkError(f"view {v}: only {len(common)} usable landmark(s) in common with view {ref} "
                                f"({', '.join(common) or 'none'}); at least {config.min_landmarks} are needed"
                                + (f" (no reliable range data under {', '.join(gone)})" if gone else ""))
        src = apply(T_init[v], np.array([lm3[v][k] for k in common]))
        dst = np.array([ref_model[k] for k in common])
        _check_spread(v, common, dst, config.collinear_ratio)
        if config.landmark_weights == "anisotropic":
            # Mahalanobis weights: inverse covariance of the 3-D difference under click noise in both views
            conf = np.linalg.inv(np.array([landmark_covariance(lm_jac[v].get(k), T_init[v], config)
                                           + landmark_covariance(lm_jac[ref].get(k), T_init[ref], config)
                                           for k in common]))
        elif config.landmark_weights == "sensitivity":
            # inverse variance of the 3-D difference under click noise in both views (hole fits: 3 mm/px)
            var = np.array([min(lm_sens[v].get(k, 3.0), 3.0) ** 2 + min(lm_sens[ref].get(k, 3.0), 3.0) ** 2
                            for k in common])
            conf = 1.0 / np.maximum(var, 0.5)
        elif config.landmark_weights == "confidence":
            conf = np.array([lm_conf[v][k] * lm_conf[ref][k] for k in common])
        else:
            raise RegistrationError(f"registration.landmark_weights must be 'anisotropic', 'sensitivity' or "
                                    f"'confidence', "
                                    f"got {config.landmark_weights!r}")
        bad = ~consensus_inliers(src, dst, config.landmark_reject_mm, config.min_landmarks)
        dropped = [k for k, b in zip(common, bad, strict=True) if b]
        common = [k for k, b in zip(common, bad, strict=True) if not b]
        _check_spread(v, common, dst[~bad], config.collinear_ratio)
        M, info, src_k, dst_k, w, robust = solve_landmarks(src, dst, conf, config, ~bad)
        # the landmarks alone (no turntable prior): the paper's registration, reported separately
        M_alone = solve_landmarks(src, dst, conf, config, ~bad, prior_on=False)[0] if config.prior else M
        src, dst = src_k, dst_k
        # the cross-check: the closed form takes scalar weights only (1 / trace of each covariance),
        # so Powell is run on that same energy to check the solver; the Mahalanobis weights' and the
        # prior's effect is reported apart
        w_iso = robust / np.trace(np.linalg.inv(w), axis1=1, axis2=2) if w.ndim == 3 else w
        K = kabsch(src, dst, w_iso)
        M_iso = powell_landmarks(src, dst, w_iso)[0] if w.ndim == 3 or config.prior else M
        rms = float(np.sqrt(np.mean(np.sum((apply(M, src) - dst) ** 2, axis=1))))
        if not info["converged"] or rms > config.max_landmark_rms_mm:
            raise RegistrationError(f"view {v}: landmark registration did not converge (RMS {rms:.2f} mm over "
                                    f"{len(common)} landmarks); check the landmark placement in views {v} and {ref}")
        c = dst.mean(0)
        rep[v] = {
            "landmarks": common, "dropped": dropped, "unusable": no_range[v], "rms_mm": rms,
            "per_landmark_mm": {k: float(e) for k, e in zip(common, np.linalg.norm(apply(M, src) - dst, axis=1),
                                                             strict=True)},
            "powell": info,
            # each landmark's share of its Mahalanobis weight after the robust reweighting (MAP)
            "robust_weight": {k: float(f) for k, f in zip(common, robust, strict=True)},
            "downweighted": [k for k, f in zip(common, robust, strict=True) if f < 0.5],
            "kabsch_disagreement_deg": rotation_angle_deg(M_iso[:3, :3] @ K[:3, :3].T),
            "kabsch_disagreement_mm": float(np.linalg.norm(apply(M_iso, c[None]) - apply(K, c[None]))),
            "weights_and_prior_vs_kabsch_deg": rotation_angle_deg(M[:3, :3] @ K[:3, :3].T),
            "weights_and_prior_vs_kabsch_mm": float(np.linalg.norm(apply(M, c[None]) - apply(K, c[None]))),
            "correction_deg": rotation_angle_deg(M[:3, :3]),
            "turntable_prior": bool(config.prior),
            "landmarks_alone_vs_map_deg": rotation_angle_deg(M[:3, :3] @ M_alone[:3, :3].T),
            "landmarks_alone_vs_map_mm": float(np.linalg.norm(apply(M, c[None]) - apply(M_alone, c[None]))),
        }
        T_out[v] = M @ T_init[v]
        T_alone[v] = M_alone @ T_init[v]
    return T_out, rep, T_alone


@dataclass
class IcpView:
    """One view prepared for ICP (scanner frame, range grid, mm): the samples as measured, the
    surface the other views are matched against, normals, confidences, depth-noise σ and which
    samples take part."""

    points: F64
    surface: F64  # (H, W, 3): the samples, or with icp_target "grid_quadric" moved onto their quadric
    quadric: F64 | None  # (H, W, 6) local depth quadratics in range pixels (spikes.local_fit), NaN unfitted
    normals: F64
    confidence: F64
    sigma_mm: F64
    usable: NDArray[np.bool_]
    attrs: F64  # (H, W, 6): normals, usable (0/1), sigma_mm, confidence, sampled together by the other views


def prepare_icp_view(mesh: RangeMesh, config: RegistrationConfig) -> IcpView:
    """Per-view ICP data. With icp_target "quadric" (default) every sample gets the robust quadratic
    z(u, v) fitted to its (2r+1)² window including itself (the spike stage's fit): the target
    surface then carries a fraction of one sample's noise and follows the curvature between samples."""
    from pipeline.recon.spikes import SpikeConfig, local_fit

    if config.icp_target not in ("quadric", "grid_quadric", "samples"):
        raise RegistrationError(f"registration.icp_target must be 'quadric', 'grid_quadric' or 'samples', "
                                f"got {config.icp_target!r}")
    pts = mesh.points
    z = pts[..., 2]
    valid = np.isfinite(z) & (mesh.confidence > 0)
    sigma = np.nan_to_num(mesh.noise_mm, nan=0.1)
    surface, quadric = pts, None
    if config.icp_target != "samples":
        fit = local_fit(np.where(valid, z, np.nan), valid,
                        SpikeConfig(radius_px=config.icp_fit_radius_px, irls_iterations=config.icp_fit_irls),
                        float(np.median(sigma[valid])), include_centre=True)
        ok = valid & (fit.support >= 12) & np.isfinite(fit.pred)
        if config.icp_target == "quadric" and fit.coef is not None:
            quadric = np.where(ok[..., None], fit.coef, np.nan)
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(ok, fit.pred / np.where(valid, z, 1.0), 1.0)
            surface = np.where(valid[..., None], pts * scale[..., None], np.nan)
    # icp_edge_px > 0 leaves out samples that close to a hole or depth jump (measured: no gain)
    usable = valid & (ndimage.distance_transform_edt(valid) > config.icp_edge_px)
    attrs = np.concatenate([mesh.normals, usable[..., None].astype(np.float64), sigma[..., None],
                            np.nan_to_num(mesh.confidence)[..., None]], axis=-1)
    return IcpView(points=pts, surface=surface, quadric=quadric, normals=mesh.normals,
                   confidence=mesh.confidence, sigma_mm=sigma, usable=usable, attrs=attrs)


def sample_quadrics(quadric: F64, uv: F64, K: Intrinsics) -> tuple[F64, NDArray[np.bool_]]:
    """Scanner-frame surface points (N, 3) at range pixel coords uv (N, 2): the four surrounding
    samples' local quadratics evaluated at uv and blended bilinearly. Bilinear interpolation of the
    samples themselves cuts the chord of a curved surface (h²κ/8: 0.03 mm on a cheek at the 2 mm
    pixel pitch, 0.1 mm on the nose), which biased the poses by 0.02 mm on noise-free scans; a
    blend of quadratics follows the curvature."""
    h, w = quadric.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    z = np.zeros(len(uv))
    for dv, du, wt in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)), (1, 0, (1 - fu) * fv), (1, 1, fu * fv)):
        c = quadric[v0 + dv, u0 + du]
        a, b = fu - du, fv - dv
        z += wt * (c[:, 0] + c[:, 1] * a + c[:, 2] * b + c[:, 3] * a * a + c[:, 4] * b * b + c[:, 5] * a * b)
    ok = inside & np.isfinite(z)
    return pixel_rays(uv, K) * z[:, None], ok


@kernels.export("Tuple((float64[::1], boolean[::1], float64[:, ::1], boolean[::1]))"
                "(float64[:, :, ::1], float64[:, :, ::1], float64[:, ::1])")
def _sample_quadric_attrs(quadric: F64, attrs: F64, uv: F64) -> tuple[F64, NDArray[np.bool_], F64,
                                                                      NDArray[np.bool_]]:
    """`sample_quadrics`' depth z (N,) and `sample_grid` of ``attrs`` (N, C) at range pixel coords uv
    (N, 2) in one pass, with the same arithmetic in the same order (bit-identical); each with its
    validity (inside the grid, finite)."""
    h, w = quadric.shape[0], quadric.shape[1]
    nc = attrs.shape[2]
    n = uv.shape[0]
    z, ab = np.empty(n), np.empty((n, nc))
    ok_q, ok_a = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    for i in range(n):
        u, v = uv[i, 0], uv[i, 1]
        inside = u >= 0 and v >= 0 and u <= w - 1 and v <= h - 1
        u0 = min(max(int(np.floor(u)), 0), w - 2)
        v0 = min(max(int(np.floor(v)), 0), h - 2)
        fu, fv = min(max(u - u0, 0.0), 1.0), min(max(v - v0, 0.0), 1.0)
        zi = 0.0
        for dv, du, wt in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)), (1, 0, (1 - fu) * fv),
                           (1, 1, fu * fv)):
            c = quadric[v0 + dv, u0 + du]
            a, b = fu - du, fv - dv
            zi += wt * (c[0] + c[1] * a + c[2] * b + c[3] * a * a + c[4] * b * b + c[5] * a * b)
        z[i] = zi
        ok_q[i] = inside and np.isfinite(zi)
        fin = True
        for ch in range(nc):
            x = ((1 - fv) * ((1 - fu) * attrs[v0, u0, ch] + fu * attrs[v0, u0 + 1, ch])
                 + fv * ((1 - fu) * attrs[v0 + 1, u0, ch] + fu * attrs[v0 + 1, u0 + 1, ch]))
            ab[i, ch] = x
            fin = fin and np.isfinite(x)
        ok_a[i] = inside and fin
    return z, ok_q, ab, ok_a


def pair_correspondences(va: IcpView, vb: IcpView, Ta: F64, Tb: F64, K: Intrinsics, stride: int,
                          reject_mm: float, config: RegistrationConfig) -> tuple[F64, F64, F64, F64]:
    """Projective association: A's samples projected into B's range grid, B's surface sampled there.
    Returns model-frame p_a, q_b, the symmetric normal and each residual's weight (with
    icp_weights "inverse_variance": 1 / variance of the residual along the normal, mm⁻²)."""
    sl = (slice(None, None, stride), slice(None, None, stride))
    ok_a = va.usable[sl].ravel()
    pa = va.points[sl].reshape(-1, 3)[ok_a]
    na = va.normals[sl].reshape(-1, 3)[ok_a]
    sa, ca = va.sigma_mm[sl].ravel()[ok_a], va.confidence[sl].ravel()[ok_a]
    pm = apply(Ta, pa)
    nm = na @ Ta[:3, :3].T
    uv = project_points(apply(invert(Tb), pm), K)
    # lookup along B's ray through p keeps the in-plane offset p − q small, so normal noise adds little
    if vb.quadric is None:
        qb, ok_q = sample_grid(vb.surface, uv)
        ab, ok_n = sample_grid(vb.attrs, uv)
        ok = ok_q & ok_n & (ab[:, 3] > 0.999)
        qb = qb[ok]
    else:  # sample_quadrics and sample_grid(attrs) fused; the rays only where kept
        zq, ok_q, ab, ok_n = _sample_quadric_attrs(vb.quadric, vb.attrs, np.ascontiguousarray(uv))
        ok = ok_q & ok_n & (ab[:, 3] > 0.999)
        qb = pixel_rays(uv[ok], K) * zq[ok, None]
    nb, sb, cb = ab[ok, :3], ab[ok, 4], ab[ok, 5]
    nb /= np.maximum(np.linalg.norm(nb, axis=1, keepdims=True), 1e-12)
    qm = apply(Tb, qb)
    nbm = nb @ Tb[:3, :3].T
    pa, pm, nm, sa, ca = pa[ok], pm[ok], nm[ok], sa[ok], ca[ok]
    # symmetric point-to-plane: the mean of both normals halves the effect of either one's noise
    n_sym = nm + nbm
    n_sym /= np.maximum(np.linalg.norm(n_sym, axis=1, keepdims=True), 1e-12)
    # a depth error δz moves a sample by δz·p/p_z (along its ray), along the normal by δz·(n·p/p_z):
    # least at grazing incidence, where the confidence weighting gave such samples the least weight
    ga = np.abs(np.sum(((pa / pa[:, 2:3]) @ Ta[:3, :3].T) * n_sym, axis=1))
    gb = np.abs(np.sum(((qb / qb[:, 2:3]) @ Tb[:3, :3].T) * n_sym, axis=1))
    cos_min = np.cos(np.radians(config.icp_max_incidence_deg))
    keep = ((np.linalg.norm(pm - qm, axis=1) < reject_mm)
            & (np.sum(nm * nbm, axis=1) > np.cos(np.radians(config.icp_max_normal_deg)))
            & (ga > cos_min) & (gb > cos_min))
    if config.icp_weights == "inverse_variance":
        w = 1.0 / ((sa * ga) ** 2 + config.icp_target_variance * (sb * gb) ** 2)
    elif config.icp_weights == "confidence":  # the former weighting, kept for the measured comparison
        w = ca * inverse_variance(sa) * cb * inverse_variance(sb)
    else:
        raise RegistrationError(f"registration.icp_weights must be 'inverse_variance' or 'confidence', "
                                f"got {config.icp_weights!r}")
    return pm[keep], qm[keep], n_sym[keep], w[keep]


def robust_weights(z: F64, loss: str, c: float) -> F64:
    """IRLS weights of standardised residuals z for the M-estimator ``loss`` with tuning constant c
    (in units of the robust scale): "tukey" (biweight, redescending: a missed spike gets none),
    "cauchy", "huber"."""
    a = np.abs(z) / c
    if loss == "tukey":
        return np.clip(1.0 - a**2, 0.0, None) ** 2
    if loss == "cauchy":
        return 1.0 / (1.0 + a**2)
    if loss == "huber":
        return np.minimum(1.0, 1.0 / np.maximum(a, 1e-12))
    raise RegistrationError(f"registration.icp_loss must be 'tukey', 'cauchy' or 'huber', got {loss!r}")


def icp_joint(meshes: dict[str, RangeMesh], T0: dict[str, F64], K: Intrinsics, config: RegistrationConfig,
              views: dict[str, IcpView] | None = None) -> tuple[dict[str, F64], dict[str, object]]:
    """Point-to-plane ICP of all views at once: the reference is fixed, the others move together.

    Each residual is weighted by its inverse variance (both samples' measured depth noise projected
    on the normal) times an M-estimator weight on the residual standardised by that variance and
    by the robust (MAD) scale of all standardised residuals."""
    names = list(meshes)
    free = [v for v in names if v != config.reference]
    col = {v: 6 * i for i, v in enumerate(free)}
    T = {v: T0[v].copy() for v in names}
    if views is None:  # else prepared by the caller, who needs them again (the free-space test)
        views = {v: prepare_icp_view(meshes[v], config) for v in names}
    pairs = [(a, b) for a in names for b in names if a != b
             and (config.icp_pairs == "all" or config.reference in (a, b))]
    reject = config.icp_reject_mm
    history: list[dict[str, float]] = []
    counts: dict[str, int] = {}
    for it in range(config.icp_iterations):
        rows: list[F64] = []
        wts: list[F64] = []
        resid_all: list[F64] = []
        for a, b in pairs:
            if a not in col and b not in col:
                continue
            pm, qm, n, w = pair_correspondences(views[a], views[b], T[a], T[b], K, config.icp_stride, reject, config)
            counts[f"{a}->{b}"] = len(pm)
            if len(pm) == 0:
                continue
            r = np.sum((pm - qm) * n, axis=1)
            J = np.zeros((len(pm), 6 * len(free)))
            if a in col:
                J[:, col[a]:col[a] + 3] = np.cross(pm, n)
                J[:, col[a] + 3:col[a] + 6] = n
            if b in col:
                J[:, col[b]:col[b] + 3] = -np.cross(qm, n)
                J[:, col[b] + 3:col[b] + 6] = -n
            rows.append(J)
            wts.append(w)
            resid_all.append(r)
        for v in free:
            n_v = sum(c for k, c in counts.items() if v in k.split("->"))
            if n_v < config.icp_min_overlap:
                raise RegistrationError(f"view {v}: only {n_v} overlapping samples with the other views after "
                                        f"landmark registration; the views do not overlap (need "
                                        f"{config.icp_min_overlap}). Retake view {v} or check its landmarks")
        J = np.concatenate(rows)
        r_all = np.concatenate(resid_all)
        w_var = np.concatenate(wts)
        # standardised residuals; their robust scale (MAD) absorbs a mis-estimated noise level
        zs = r_all * np.sqrt(w_var)
        scale = 1.4826 * float(np.median(np.abs(zs)))
        wt = w_var * robust_weights(zs / max(scale, 1e-12), config.icp_loss, config.icp_loss_c)
        A = J.T @ (J * wt[:, None])
        g = -J.T @ (r_all * wt)
        x = np.linalg.solve(A + 1e-9 * np.eye(len(g)), g)
        max_rot, max_tr = 0.0, 0.0
        for v in free:
            xv = x[col[v]:col[v] + 6]
            D = homogeneous(Rotation.from_rotvec(xv[:3]).as_matrix(), np.asarray(xv[3:], dtype=np.float64))
            T[v] = D @ T[v]
            max_rot = max(max_rot, float(np.degrees(np.linalg.norm(xv[:3]))))
            max_tr = max(max_tr, float(np.linalg.norm(xv[3:])))
        if max_tr > config.icp_max_step_mm:
            raise RegistrationError(f"ICP did not converge: step of {max_tr:.1f} mm at iteration {it + 1}; "
                                    "check the landmarks of the side views")
        sigma = 1.4826 * float(np.median(np.abs(r_all)))
        history.append({"iteration": it + 1, "rms_mm": float(np.sqrt(np.mean(r_all**2))), "sigma_mm": sigma,
                        "step_deg": max_rot, "step_mm": max_tr})
        reject = max(config.icp_reject_min_mm, min(reject, config.icp_reject_k * 3.0 * sigma))
        if max_rot < config.icp_tol_deg and max_tr < config.icp_tol_mm:
            break
    else:
        if history and (history[-1]["step_deg"] > 100 * config.icp_tol_deg):
            raise RegistrationError(f"ICP did not converge in {config.icp_iterations} iterations "
                                    f"(last step {history[-1]['step_deg']:.4f}°)")
    per_pair = {}
    for a, b in pairs:
        pm, qm, n, _ = pair_correspondences(views[a], views[b], T[a], T[b], K, config.icp_stride, reject, config)
        if len(pm):
            r = np.sum((pm - qm) * n, axis=1)
            per_pair[f"{a}->{b}"] = {"correspondences": len(pm), "rms_mm": float(np.sqrt(np.mean(r**2))),
                                     "p95_mm": float(np.percentile(np.abs(r), 95))}
    return T, {"iterations": len(history), "history": history, "pairs": per_pair}


def register(meshes: dict[str, RangeMesh], landmarks_rgb: dict[str, dict[str, tuple[float, float]]],
             T_turntable: dict[str, F64], K: Intrinsics, config: RegistrationConfig,
             icp_views: dict[str, IcpView] | None = None) -> Registration:
    """Stage 3: landmark (Powell, Eq. 1–3) then joint point-to-plane ICP. Poses are model_from_scanner.
    ``icp_views``: the views prepared for ICP (`prepare_icp_view` with this config), if at hand."""
    T_lm, rep_lm, T_alone = register_landmarks(meshes, landmarks_rgb, T_turntable, config)
    if config.icp:
        T_fin, rep_icp = icp_joint(meshes, T_lm, K, config, icp_views)
    else:
        T_fin, rep_icp = T_lm, {}
    lm_model = {v: {k: apply(T_fin[v], p[None])[0]
                    for k, p in landmarks_3d(v, meshes[v], landmarks_rgb.get(v, {})).items()}
                for v in meshes}
    per_view = {}
    for v in meshes:
        rel = T_fin[v] @ invert(T_turntable[v])
        per_view[v] = {"change_from_turntable_deg": rotation_angle_deg(rel[:3, :3]),
                       "change_from_turntable_mm": float(np.linalg.norm(rel[:3, 3]))}
    return Registration(T_turntable=T_turntable, T_landmark=T_lm, T_final=T_fin, landmarks_model=lm_model,
                        report={"landmark": rep_lm, "icp": rep_icp, "views": per_view}, T_landmark_alone=T_alone)
