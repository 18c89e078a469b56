"""Per-view quality gates on a captured range image (mm, NaN missing) and its RGB image.

Pure functions: arrays in, a :class:`QualityReport` out. Every gate says in plain words
what it measured, the limit, and whether the view passes. Range images are in the
``range_px`` frame, RGB in ``rgb_px`` (docs/frames.md); depths are scanner +Z in mm.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import Intrinsics, range_to_points

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class GateThresholds:
    """Limits of the quality gates (mm, mm², fractions). Defaults suit a face at about 1 m."""

    min_valid_fraction: float = 0.85      # valid samples / face-region area
    max_hole_mm2: float = 400.0           # largest interior hole (pupils, brows and nostrils drop out)
    max_noise_mm: float = 0.6             # robust local-plane residual σ
    max_motion_mm: float = 1.0            # subject motion between the scan and its quick re-scan
    standoff_min_mm: float = 700.0        # median face depth must lie in this window
    standoff_max_mm: float = 1300.0
    max_focus_error_mm: float = 150.0     # |focus setting − median face depth| (half the depth of field)
    max_clipped_fraction: float = 0.05    # saturated or black RGB pixels in the face region
    min_face_area_mm2: float = 8000.0     # smaller near components are not a face (hand, noise)
    face_depth_mm: float = 220.0          # depth band behind the nearest surface that counts as face
    face_radius_mm: float = 95.0          # the face: within this distance of its most protruding point

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GateThresholds:
        return cls(**{k: float(v) for k, v in d.items()})


@dataclass(frozen=True)
class GateResult:
    """One gate: the measured value, its limit, pass/fail and a plain-words reason."""

    name: str
    value: float
    threshold: float
    unit: str
    passed: bool
    reason: str

    def to_dict(self) -> dict[str, Any]:
        v = self.value if np.isfinite(self.value) else None
        return {"value": v, "threshold": self.threshold, "unit": self.unit, "passed": self.passed,
                "reason": self.reason}


@dataclass(frozen=True)
class QualityReport:
    """All gates of one view."""

    gates: tuple[GateResult, ...]
    face_pixels: int
    median_depth_mm: float
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(g.passed for g in self.gates)

    def failures(self) -> list[GateResult]:
        return [g for g in self.gates if not g.passed]

    def reason(self) -> str:
        """The failed gates' reasons joined in one sentence ('' when every gate passes)."""
        return "; ".join(dict.fromkeys(g.reason for g in self.failures()))

    def gate(self, name: str) -> GateResult:
        for g in self.gates:
            if g.name == name:
                return g
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "face_pixels": self.face_pixels,
                "median_depth_mm": self.median_depth_mm if np.isfinite(self.median_depth_mm) else None,
                "gates": {g.name: g.to_dict() for g in self.gates}, **self.extra}


def pixel_area_mm2(depth_mm: float | F64, K: Intrinsics) -> float | F64:
    """Footprint of one range pixel on a fronto-parallel surface at ``depth_mm`` (mm²)."""
    return (np.asarray(depth_mm) / K.fx) * (np.asarray(depth_mm) / K.fy)


def _largest_component(mask: Mask) -> Mask:
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return np.zeros(mask.shape, dtype=bool)
    sizes = ndimage.sum_labels(mask, labels, index=np.arange(1, n + 1))
    return np.asarray(labels == int(np.argmax(sizes)) + 1)


def face_region(range_mm: F32 | F64, K: Intrinsics, th: GateThresholds) -> tuple[Mask, Mask]:
    """Find the face: the largest connected surface near the front, around its most protruding point.

    Samples deeper than ``face_depth_mm`` behind the robust nearest depth (1st percentile)
    are background. Of the largest 8-connected component, the samples within
    ``face_radius_mm`` (3-D) of its nearest point (the nose tip, or the cheek in a side
    view) are the face; this leaves out the neck, whose shadow under the chin is no hole
    in the face. Returns ``(component, region)``: the face's valid samples, and the same
    with interior holes filled (the area the face covers). Both are all-False when the face
    is smaller than ``min_face_area_mm2``.
    """
    valid = np.isfinite(range_mm)
    empty = np.zeros(range_mm.shape, dtype=bool)
    if valid.sum() < 10:
        return empty, empty
    near_z = float(np.percentile(range_mm[valid], 1.0))
    near = valid & (np.where(valid, range_mm, np.inf) <= near_z + th.face_depth_mm)
    component = _largest_component(near)
    if not component.any():
        return empty, empty
    pts = range_to_points(np.asarray(range_mm, dtype=np.float64), K)
    zc = np.where(component, range_mm, np.inf)
    tip = pts[np.unravel_index(int(np.argmin(zc)), zc.shape)]
    dist = np.linalg.norm(np.where(component[:, :, None], pts, np.inf) - tip, axis=2)
    component = _largest_component(component & (dist <= th.face_radius_mm))
    z_med = float(np.median(range_mm[component]))
    if float(component.sum()) * float(pixel_area_mm2(z_med, K)) < th.min_face_area_mm2:
        return empty, empty
    region = ndimage.binary_fill_holes(component)
    return component, np.asarray(region, dtype=bool)


def largest_hole_mm2(range_mm: F32 | F64, component: Mask, region: Mask, K: Intrinsics) -> float:
    """Area (mm²) of the largest interior hole: missing samples enclosed by the face component.

    Each hole pixel is weighted by its footprint at the median depth of the face samples
    bordering the hole, which is where the missing surface must lie.
    """
    holes = region & ~component
    labels, n = ndimage.label(holes, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return 0.0
    best = 0.0
    ring_struct = np.ones((3, 3), dtype=bool)
    objects = ndimage.find_objects(labels)
    for i, sl in enumerate(objects, start=1):
        if sl is None:
            continue
        # Grow the bounding box by one so the bordering ring is inside the crop.
        ys = slice(max(sl[0].start - 1, 0), sl[0].stop + 1)
        xs = slice(max(sl[1].start - 1, 0), sl[1].stop + 1)
        hole = labels[ys, xs] == i
        ring = ndimage.binary_dilation(hole, structure=ring_struct) & component[ys, xs]
        z = float(np.median(range_mm[ys, xs][ring])) if ring.any() else float(np.nanmedian(range_mm[component]))
        best = max(best, float(hole.sum()) * float(pixel_area_mm2(z, K)))
    return best


def depth_noise_mm(range_mm: F32 | F64, mask: Mask) -> float:
    """Robust depth-noise σ (mm) from the residual to a local surface fit.

    The residual is the 3×3 second-difference filter D2x·D2y (kernel [1 −2 1]ᵀ[1 −2 1]),
    which is zero on any local plane and any local quadratic, so the face's curvature
    does not count as noise. For white noise of σ the filtered value has standard
    deviation 6σ (the kernel's L2 norm); σ comes from the residuals' MAD, so edge spikes
    at lips and brows do not inflate it. Only pixels whose whole 3×3 patch is valid count.
    """
    finite = np.isfinite(range_mm)
    z = np.where(finite, range_mm, 0.0).astype(np.float64)
    full = ndimage.minimum_filter(finite, size=3, mode="constant", cval=False)
    use = full & mask
    if use.sum() < 20:
        return float("nan")
    d2 = np.array([1.0, -2.0, 1.0])
    r = ndimage.correlate(z, np.outer(d2, d2), mode="constant")[use]
    mad = float(np.median(np.abs(r - np.median(r))))
    return 1.4826 * mad / 6.0


def _register_depth(z1: F64, z2: F64, use: Mask, p0: F64, max_grad: float, iters: int = 8) -> F64:
    """Gauss–Newton fit of (du, dv, dz) with z2(u + du, v + dv) − dz ≈ z1(u, v) over ``use`` pixels.

    du, dv in range pixels, dz in mm. Uses z1's gradient (inverse-compositional style) and
    drops steep pixels (depth gradient above ``max_grad`` mm per pixel: silhouettes) and
    residual outliers (3 × MAD) at every step.
    """
    grads = np.gradient(z1)
    gv, gu = np.asarray(grads[0], dtype=np.float64), np.asarray(grads[1], dtype=np.float64)
    h, w = z1.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    z2f = np.where(np.isfinite(z2), z2, np.nan).astype(np.float32)
    p = p0.astype(np.float64).copy()
    base = use & np.isfinite(gu) & np.isfinite(gv) & (np.hypot(gu, gv) < max_grad)
    for _ in range(iters):
        warped = cv2.remap(z2f, uu + np.float32(p[0]), vv + np.float32(p[1]), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        r: F64 = np.asarray(warped, dtype=np.float64) - p[2] - z1
        ok = base & np.isfinite(r)
        if ok.sum() < 50:
            break
        med = float(np.median(r[ok]))
        mad = 1.4826 * float(np.median(np.abs(r[ok] - med))) + 1e-3
        ok &= np.abs(r - med) <= 3.0 * mad + 0.05
        J = np.column_stack([gu[ok], gv[ok], -np.ones(int(ok.sum()))])
        delta, *_ = np.linalg.lstsq(J, -r[ok], rcond=None)
        p += delta
        if np.abs(delta).max() < 1e-3:
            break
    return p


def subject_motion_mm(range_mm: F32 | F64, rescan_mm: F32 | F64, mask: Mask, K: Intrinsics,
                      bands: int = 4) -> float:
    """Subject motion (mm) between a scan and a quick re-scan from the same angle.

    The re-scan is registered to the scan (in-image shift and depth shift, see
    :func:`_register_depth`) over the whole face, then separately over ``bands`` column
    bands: the laser stripe sweeps across the columns, so a subject who moves during the
    sweep shows a different displacement in each band. The result is the largest band
    displacement, converted to mm at the face's depth.
    """
    z1 = np.asarray(range_mm, dtype=np.float64)
    z2 = np.asarray(rescan_mm, dtype=np.float64)
    use = mask & np.isfinite(z1) & np.isfinite(z2)
    if use.sum() < 100:
        return float("nan")
    z_med = float(np.median(z1[use]))
    px_x, px_y = z_med / K.fx, z_med / K.fy

    def length(p: F64) -> float:
        return float(np.sqrt((p[0] * px_x) ** 2 + (p[1] * px_y) ** 2 + p[2] ** 2))

    max_grad = 2.5 * px_x  # slopes steeper than ~68° are silhouettes, not surface
    g = _register_depth(z1, z2, use, np.zeros(3), max_grad)
    worst = length(g)
    cols = np.nonzero(use.any(axis=0))[0]
    edges = np.linspace(cols[0], cols[-1] + 1, bands + 1).astype(int)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        band = use.copy()
        band[:, :lo] = False
        band[:, hi:] = False
        if band.sum() >= 150:
            worst = max(worst, length(_register_depth(z1, z2, band, g, max_grad)))
    return worst


def clipped_fraction(rgb: NDArray[np.uint8], region_range: Mask) -> tuple[float, float]:
    """Fractions of face-region RGB pixels that are saturated (any channel ≥ 254) or black (all ≤ 3)."""
    region = np.repeat(np.repeat(region_range, 2, axis=0), 2, axis=1)
    if region.shape != rgb.shape[:2] or not region.any():
        region = np.ones(rgb.shape[:2], dtype=bool)
    px = rgb[region]
    sat = float(np.mean(px.max(axis=1) >= 254))
    black = float(np.mean(px.max(axis=1) <= 3))
    return sat, black


def _gate(name: str, value: float, threshold: float, unit: str, ok: bool, fail: str, good: str) -> GateResult:
    return GateResult(name, float(value), float(threshold), unit, bool(ok), good if ok else fail)


def evaluate_view(range_mm: F32 | F64, rgb: NDArray[np.uint8], K: Intrinsics, focus_mm: float,
                  th: GateThresholds, rescan_mm: F32 | F64 | None = None) -> QualityReport:
    """Run every gate on one view.

    range_mm: (200, 200) depth mm, NaN missing; rgb: (400, 400, 3) uint8; K: range intrinsics;
    focus_mm: the focus distance the scan used; rescan_mm: a quick second scan from the same
    angle for the motion gate (the gate is reported as not measured when it is None).
    """
    component, region = face_region(range_mm, K, th)
    if not component.any():
        reason = ("no face was seen: nothing large enough in front of the scanner (check that the "
                  "subject sits on the turntable facing the scanner, and the laser power)")
        nan = float("nan")
        none_seen = tuple(GateResult(n, nan, t, u, False, reason) for n, t, u in (
            ("valid_fraction", th.min_valid_fraction, ""), ("largest_hole", th.max_hole_mm2, "mm²"),
            ("depth_noise", th.max_noise_mm, "mm"), ("standoff", th.standoff_min_mm, "mm"),
            ("focus", th.max_focus_error_mm, "mm"), ("exposure", th.max_clipped_fraction, "")))
        return QualityReport(none_seen, 0, nan)

    z_med = float(np.median(range_mm[component]))
    valid_frac = float(component.sum()) / float(region.sum())
    hole = largest_hole_mm2(range_mm, component, region, K)
    noise = depth_noise_mm(range_mm, component)
    focus_err = abs(focus_mm - z_med)
    sat, black = clipped_fraction(rgb, region)
    clipped = sat + black

    gates = [
        _gate("valid_fraction", valid_frac, th.min_valid_fraction, "", valid_frac >= th.min_valid_fraction,
              f"only {valid_frac:.0%} of the face was measured (need {th.min_valid_fraction:.0%}); "
              "check for hair or glasses over the face and the laser power",
              f"{valid_frac:.0%} of the face measured"),
        _gate("largest_hole", hole, th.max_hole_mm2, "mm²", hole <= th.max_hole_mm2,
              f"a hole of {hole:.0f} mm² in the face (limit {th.max_hole_mm2:.0f} mm²); "
              "hair, glasses or a dark patch may cover part of the face",
              f"largest hole {hole:.0f} mm²"),
        _gate("depth_noise", noise, th.max_noise_mm, "mm",
              bool(np.isfinite(noise) and noise <= th.max_noise_mm),
              f"the depth is noisy ({noise:.2f} mm, limit {th.max_noise_mm:.2f} mm); "
              "check the focus and the laser power",
              f"depth noise {noise:.2f} mm"),
        _gate("standoff", z_med, th.standoff_min_mm, "mm", th.standoff_min_mm <= z_med <= th.standoff_max_mm,
              f"the face is {z_med:.0f} mm from the scanner, outside {th.standoff_min_mm:.0f}–"
              f"{th.standoff_max_mm:.0f} mm; move the chair " + ("closer" if z_med > th.standoff_max_mm
                                                                 else "back"),
              f"standoff {z_med:.0f} mm"),
        _gate("focus", focus_err, th.max_focus_error_mm, "mm", focus_err <= th.max_focus_error_mm,
              f"the focus is set to {focus_mm:.0f} mm but the face is at {z_med:.0f} mm "
              f"(limit ±{th.max_focus_error_mm:.0f} mm)",
              f"focus error {focus_err:.0f} mm"),
        _gate("exposure", clipped, th.max_clipped_fraction, "", clipped <= th.max_clipped_fraction,
              f"{clipped:.0%} of the face is {'over' if sat >= black else 'under'}-exposed in the colour image "
              f"(limit {th.max_clipped_fraction:.0%}); adjust exposure or lighting",
              f"{clipped:.1%} of the colour image clipped"),
    ]
    extra = {"saturated_fraction": sat, "black_fraction": black}
    if rescan_mm is not None:
        motion = subject_motion_mm(range_mm, rescan_mm, component, K)
        gates.append(_gate("motion", motion, th.max_motion_mm, "mm",
                           bool(np.isfinite(motion) and motion <= th.max_motion_mm),
                           f"the subject moved {motion:.1f} mm during the scan (limit {th.max_motion_mm:.1f} mm); "
                           "ask the subject to keep still" if np.isfinite(motion) else
                           "the re-scan did not see the face, so motion could not be checked",
                           f"motion {motion:.2f} mm"))
    return QualityReport(tuple(gates), int(component.sum()), z_med, extra)
