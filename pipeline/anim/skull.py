"""A procedural generic skull, its affine fit to a face, the hinged jaw and non-penetration.

The skull is a union of ellipsoids laid out from adult anthropometric proportions (Farkas 1994 face
dimensions, soft-tissue depths of pipeline.anim.tissue_depth): cranium, supraorbital ridge, nasal bones,
maxilla, zygomatic bodies and arches, upper and lower dental arches, mandibular body and rami. It is
defined in a canonical frame (origin between the ear canals, x = subject's left, y up, z forward, mm)
together with the average face's skin landmarks in the same frame. The fit maps canonical to model
coordinates with ``p_model = R · diag(s) · p + t`` (rotation, non-proportional scaling, translation);
an affine image of an ellipsoid is an ellipsoid, so inside tests stay exact after fitting.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.anim import kernels
from pipeline.anim.errors import AnimationError

F64 = NDArray[np.float64]

# name: (centre, semi-axes, moves with the jaw), canonical mm
ELLIPSOIDS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], bool]] = {
    "cranium": ((0.0, 48.0, -5.0), (74.0, 80.0, 100.0), False),
    "supraorbital_ridge": ((0.0, 24.0, 70.0), (52.0, 9.0, 24.0), False),
    "nasal_bones": ((0.0, 5.0, 88.0), (7.0, 14.0, 7.0), False),
    "maxilla": ((0.0, -30.0, 50.0), (45.0, 28.0, 44.0), False),
    "upper_teeth": ((0.0, -56.0, 62.0), (30.0, 8.0, 30.0), False),
    "right_zygoma": ((-45.0, -10.0, 52.0), (18.0, 13.0, 18.0), False),
    "left_zygoma": ((45.0, -10.0, 52.0), (18.0, 13.0, 18.0), False),
    "right_zygomatic_arch": ((-60.0, -5.0, 25.0), (10.0, 7.0, 30.0), False),
    "left_zygomatic_arch": ((60.0, -5.0, 25.0), (10.0, 7.0, 30.0), False),
    "lower_teeth": ((0.0, -66.0, 60.0), (28.0, 8.0, 29.0), True),
    "mandible_body": ((0.0, -88.0, 42.0), (50.0, 16.0, 48.0), True),
    "right_ramus": ((-50.0, -45.0, 15.0), (7.0, 38.0, 16.0), True),
    "left_ramus": ((50.0, -45.0, 15.0), (7.0, 38.0, 16.0), True),
}
CONDYLE_AXIS_POINT = np.array([0.0, -3.0, 10.0])    # on the line through both condyles (x direction)
JAW_MAX_DEG = 12.0                                   # jaw opening at jaw activation 1 (AU27-like)

# The average face's skin landmarks in the canonical frame (mm), used to fit the skull.
AVERAGE_LANDMARKS: dict[str, tuple[float, float, float]] = {
    "right_tragus": (-72, 0, 0), "left_tragus": (72, 0, 0),
    "right_eye_outer": (-46, 9, 72), "left_eye_outer": (46, 9, 72),
    "right_eye_inner": (-17, 9, 88), "left_eye_inner": (17, 9, 88),
    "right_pupil": (-31, 9, 84), "left_pupil": (31, 9, 84),
    "right_brow_inner": (-16, 26, 95), "left_brow_inner": (16, 26, 95),
    "right_brow_outer": (-50, 24, 68), "left_brow_outer": (50, 24, 68),
    "glabella": (0, 24, 99), "nasion": (0, 17, 97), "nose_tip": (0, -22, 114), "subnasale": (0, -37, 95),
    "right_alar": (-18, -31, 90), "left_alar": (18, -31, 90),
    "upper_lip_mid": (0, -53, 99), "lower_lip_mid": (0, -64, 96),
    "right_mouth_corner": (-26, -59, 82), "left_mouth_corner": (26, -59, 82),
    "chin": (0, -88, 84), "menton": (0, -101, 68),
    "right_cheekbone": (-60, -8, 48), "left_cheekbone": (60, -8, 48),
}


def rot_xyz(deg: F64) -> F64:
    """R = R_z · R_y · R_x for angles (rx, ry, rz) in degrees."""
    rx, ry, rz = np.radians(np.asarray(deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def euler_xyz(R: F64) -> F64:
    """Inverse of :func:`rot_xyz` (degrees)."""
    ry = np.arcsin(-np.clip(R[2, 0], -1.0, 1.0))
    rx = np.arctan2(R[2, 1], R[2, 2])
    rz = np.arctan2(R[1, 0], R[0, 0])
    return np.degrees(np.array([rx, ry, rz]))


def fit_affine(p: F64, q: F64, iterations: int = 50) -> tuple[F64, F64, F64]:
    """Least-squares R (3×3), s (3,), t (3,) with q ≈ R diag(s) p + t (alternating Kabsch / scale)."""
    s = np.ones(3)
    pc, qc = p - p.mean(0), q - q.mean(0)
    R = np.eye(3)
    for _ in range(iterations):
        ps = pc * s
        U, _, Vt = np.linalg.svd(qc.T @ ps)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        r = qc @ R                                   # back-rotated targets
        s = np.clip((pc * r).sum(0) / np.maximum((pc * pc).sum(0), 1e-9), 0.5, 2.0)
    t = q.mean(0) - R @ (s * p.mean(0))
    return R, s, t


@dataclass
class Skull:
    """A fitted skull. ``jaw_deg`` is the current jaw opening about the condyle axis."""

    R: F64
    s: F64
    t: F64
    centres: F64 = field(default_factory=lambda: np.array([e[0] for e in ELLIPSOIDS.values()], float))
    axes: F64 = field(default_factory=lambda: np.array([e[1] for e in ELLIPSOIDS.values()], float))
    jaw_part: NDArray[np.bool_] = field(default_factory=lambda: np.array([e[2] for e in ELLIPSOIDS.values()]))
    jaw_deg: float = 0.0

    def to_canonical(self, p: F64) -> F64:
        return ((np.asarray(p) - self.t) @ self.R) / self.s

    def to_model(self, q: F64) -> F64:
        return (q * self.s) @ self.R.T + self.t

    def _jaw_rot(self, deg: float) -> F64:
        a = np.radians(deg)
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def jaw_transform(self, p: F64, deg: float | None = None) -> F64:
        """Model points carried by the jaw opened by ``deg`` (default: the current opening)."""
        q = self.to_canonical(p) - CONDYLE_AXIS_POINT
        Rj = self._jaw_rot(self.jaw_deg if deg is None else deg)
        return self.to_model(q @ Rj.T + CONDYLE_AXIS_POINT)

    def _local(self, p: F64) -> tuple[F64, F64]:
        """Canonical coordinates of p, fixed bones and jaw bones (jaw undone): (N,3), (N,3)."""
        q = self.to_canonical(p)
        Rj = self._jaw_rot(self.jaw_deg)
        qj = (q - CONDYLE_AXIS_POINT) @ Rj + CONDYLE_AXIS_POINT
        return q, qj

    def _kernel_args(self) -> tuple[F64, F64, F64, F64, F64, F64, F64, NDArray[np.bool_]]:
        """The fit, jaw rotation and ellipsoids as contiguous arrays for pipeline.anim.kernels."""
        c = np.ascontiguousarray
        return (c(self.R, dtype=np.float64), c(self.s, dtype=np.float64), c(self.t, dtype=np.float64),
                self._jaw_rot(self.jaw_deg), CONDYLE_AXIS_POINT, c(self.centres, dtype=np.float64),
                c(self.axes, dtype=np.float64), c(self.jaw_part, dtype=np.bool_))

    def inside_value(self, p: F64) -> F64:
        """min over ellipsoids of |(q − c)/a|² (N,): < 1 means inside the skull (compiled loop)."""
        pts = np.ascontiguousarray(np.asarray(p, dtype=np.float64).reshape(-1, 3))
        out: F64 = kernels.inside_value(pts, *self._kernel_args())
        return out

    def pull_back(self, p_old: F64, p_new: F64) -> tuple[F64, NDArray[np.bool_]]:
        """Points of ``p_new`` inside the skull moved back along their path from ``p_old`` to the last
        point outside (bisection); points whose old position is inside too are projected radially.
        Never moves a point farther than it travelled in the step. Returns (points, moved mask)."""
        p = np.array(p_new, dtype=np.float64)
        inside = self.inside_value(p) < 1.0
        if not inside.any():
            return p, inside
        a = np.asarray(p_old, dtype=np.float64)[inside]
        b = p[inside]
        ok = self.inside_value(a) >= 1.0
        lo = np.zeros(len(a))
        hi = np.ones(len(a))
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            out = self.inside_value(a + mid[:, None] * (b - a)) >= 1.0
            lo = np.where(out, mid, lo)
            hi = np.where(out, hi, mid)
        moved_pts = a + lo[:, None] * (b - a)
        if (~ok).any():
            moved_pts[~ok] = self.project_out(b[~ok])[0]
        p[inside] = moved_pts
        return p, inside

    def contact(self, p: F64, k_mN_mm: float, band: float = 0.05) -> tuple[float, F64]:
        """Penalty energy (µJ) and gradient (N, 3) mN keeping points outside the bones.

        For each ellipsoid with normalised radius r = |(q − c)/a| < 1 + band, the energy is
        ½ k ((1 + band − r) ℓ)², ℓ the ellipsoid's mean semi-axis in model mm, so the solver itself
        keeps skin off the bone; :meth:`project_out` stays as the hard guarantee."""
        pts = np.ascontiguousarray(np.asarray(p, dtype=np.float64).reshape(-1, 3))
        g = np.zeros_like(pts)
        ell = np.cbrt(np.prod(self.axes * self.s, axis=1))
        e = kernels.contact(pts, float(k_mN_mm), float(band), *self._kernel_args(), ell, g)
        return float(e), g

    def project_out(self, p: F64, margin: float = 1e-3) -> tuple[F64, NDArray[np.bool_]]:
        """Push points inside any ellipsoid radially onto its surface. Returns (points, moved mask)."""
        p = np.array(p, dtype=np.float64)
        moved = np.zeros(len(p), dtype=bool)
        for _ in range(3):                           # overlaps: a pushed point may land in a neighbour
            q, qj = self._local(p)
            hit_any = False
            for c, a, jaw in zip(self.centres, self.axes, self.jaw_part, strict=True):
                qq = qj if jaw else q
                v = (((qq - c) / a) ** 2).sum(1)
                hit = v < 1.0
                if not hit.any():
                    continue
                hit_any = True
                qn = c + (qq[hit] - c) / np.sqrt(np.maximum(v[hit], 1e-12))[:, None] * (1.0 + margin)
                if jaw:
                    Rj = self._jaw_rot(self.jaw_deg)
                    qn = (qn - CONDYLE_AXIS_POINT) @ Rj.T + CONDYLE_AXIS_POINT
                p[hit] = self.to_model(qn)
                moved |= hit
                q, qj = self._local(p)
            if not hit_any:
                break
        return p, moved

    def bone_depth(self, v: F64, n: F64, max_mm: float, step_mm: float = 0.5) -> F64:
        """Distance (N,) mm along the inward normal from ``v`` to the skull; ``inf`` if none within max_mm."""
        ts = np.arange(step_mm, max_mm + step_mm, step_mm)
        out = np.full(len(v), np.inf)
        for t in ts:
            hit = (self.inside_value(v - n * t) < 1.0) & ~np.isfinite(out)
            out[hit] = t
        return out

    def fit_under(self, points: F64) -> F64:
        """Shrink each bone about its own centre so every point (N, 3) model mm lies outside it (used
        with the tissue-depth points below the skin, then with all rest nodes). Returns the per-bone
        factors (1 = untouched)."""
        q, qj = self._local(points)
        factors = np.ones(len(self.axes))
        for k, (c, a, jaw) in enumerate(zip(self.centres, self.axes, self.jaw_part, strict=True)):
            val = float(((((qj if jaw else q) - c) / a) ** 2).sum(1).min())
            if val < 1.0:
                factors[k] = 0.995 * np.sqrt(val)
        self.axes = self.axes * factors[:, None]
        return factors

    def params(self) -> dict[str, list[float]]:
        return {"rotation_deg": euler_xyz(self.R).round(4).tolist(), "scale": self.s.round(5).tolist(),
                "translation_mm": self.t.round(4).tolist()}

def fit_skull(landmarks: dict[str, F64], override: dict[str, Any] | None = None) -> Skull:
    """Fit the generic skull to a face's landmarks (model mm); ``override`` may set any of
    ``rotation_deg`` (3, rx ry rz), ``scale`` (3) and ``translation_mm`` (3) by hand."""
    names = [n for n in AVERAGE_LANDMARKS if n in landmarks]
    if len(names) < 6:
        raise AnimationError(f"only {len(names)} landmarks usable to fit the skull (need 6 or more)")
    p = np.array([AVERAGE_LANDMARKS[n] for n in names], dtype=np.float64)
    q = np.array([landmarks[n] for n in names], dtype=np.float64)
    R, s, t = fit_affine(p, q)
    ov = override or {}
    unknown = set(ov) - {"rotation_deg", "scale", "translation_mm"}
    if unknown:
        raise AnimationError(f"unknown skull override keys {sorted(unknown)}; use rotation_deg, scale, "
                             "translation_mm")
    try:
        if "rotation_deg" in ov:
            R = rot_xyz(np.asarray(ov["rotation_deg"], dtype=np.float64).reshape(3))
        if "scale" in ov:
            s = np.asarray(ov["scale"], dtype=np.float64).reshape(3)
            if np.any(s <= 0):
                raise AnimationError("skull scale must be positive")
        if "translation_mm" in ov:
            t = np.asarray(ov["translation_mm"], dtype=np.float64).reshape(3)
    except (ValueError, TypeError) as exc:
        raise AnimationError(f"skull override: each value must be three numbers ({exc})") from exc
    return Skull(R, s, t)
