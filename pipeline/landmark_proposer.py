"""Automatic landmark proposals from range curvature/relief plus RGB features (pure functions).

The paper has an operator click the landmarks; this proposer pre-fills them so the operator
only corrects. It works in the ``model`` frame (docs/frames.md: +Y up, +Z out of the face
at table angle 0, +X the subject's left), reached from the range image with the calibrated
intrinsics, turntable axis and the view's table angle, so the same rules hold for every view:

- nose tip: the most protruding face point (largest model Z);
- subnasale: the deepest point of the midline profile just below the nose tip;
- pupils: the darkest blob in each eye window (the laser also drops out there);
- eye corners: the ends of the eye fissure (bright sclera or dark iris, unlike skin)
  along the model X direction;
- mouth corners and lip midpoints: the ends and the top/bottom of the lip-coloured region;
- inner brow ends: the medial end of the dark band above each eye;
- crista philtri: the top of the lip region beside the midline (Cupid's bow peaks);
- sublabiale: the floor of the labiomental fold on the midline profile below the lower lip;
- mid-philtrum: halfway between subnasale and labrale superius;
- nasion, glabella, supraglabella, rhinion, chin, orbitale (little relief of their own in a range
  image): placed from the pupils, the nose tip and the lower lip by adult anthropometry, with low
  confidence.

- metopion, lateral orbit, supra-M2, occlusal line, sub-M2: offsets from the pupils and the
  found eye and mouth corners (anthropometry, low confidence).

The other landmarks (pipeline.landmarks: temples, brow borders, alar base, cheekbone, gonion,
gnathion, menton, ears) are left to the operator.

Outputs are RGB pixel coordinates (u, v) with a confidence in [0, 1] (docs/frames.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import Intrinsics, T_scanner_from_model, apply, invert, project_points, range_to_points

F64 = NDArray[np.float64]
Mask = NDArray[np.bool_]

# Search bands relative to the nose tip in the model frame (mm): x across, y up. They are wide
# enough for adult anthropometric variation (Farkas) and narrow enough to exclude neighbours.
PROFILE_HALF_WIDTH_MM = 4.0
SIDE_VIEW_DEG = 20.0
EYE_REACH_PX = 24.0   # pupil to eye corner, RGB px (about 20 mm at a 1 m standoff)
SUBNASALE_Y = (-30.0, -6.0)
EYE_X = (12.0, 55.0)
EYE_Y = (18.0, 52.0)
MOUTH_X = 40.0
MOUTH_Y = (-55.0, -22.0)
BROW_X = (4.0, 55.0)
CPH_X_MM = (4.0, 6.0)            # philtral columns' distance from the midline
# below labrale inferius (mm): the lower lip's own front above the first, the chin between the others
SUBLABIALE_REACH_MM = (4.0, 10.0, 30.0)
ORBITALE_BELOW_PUPIL_MM = 11.0


@dataclass(frozen=True)
class Proposal:
    """A proposed landmark: RGB pixel coordinates and a confidence (1 = certain)."""

    u: float
    v: float
    confidence: float


@dataclass
class _Face:
    """Per-range-pixel geometry of one view."""

    d: F64            # (200, 200, 3) model-frame offset from the nose tip, mm (NaN off the face)
    face: Mask        # face pixels (valid range samples of the face component)
    cover: Mask       # face area with interior holes filled (eyes, nostrils drop out)
    tip_px: tuple[int, int]
    x_dir_rgb: F64    # image direction (unit, RGB px) of model +X at the nose tip
    y_dir_rgb: F64    # image direction of model +Y


def _largest(mask: Mask) -> Mask:
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return mask
    sizes = ndimage.sum_labels(mask, lab, index=np.arange(1, n + 1))
    return np.asarray(lab == int(np.argmax(sizes)) + 1)


def _rgb_px(uv_range: tuple[float, float]) -> tuple[float, float]:
    """Range pixel → RGB pixel of the registered image (docs/frames.md)."""
    return 2.0 * uv_range[0] + 0.5, 2.0 * uv_range[1] + 0.5


def _upsample(mask: Mask) -> Mask:
    return np.repeat(np.repeat(mask, 2, axis=0), 2, axis=1)


def _face_geometry(range_mm: NDArray[np.floating], K: Intrinsics, table_angle_deg: float,
                   axis_point_mm: Sequence[float], axis_direction: Sequence[float]) -> _Face | None:
    z = np.asarray(range_mm, dtype=np.float64)
    valid = np.isfinite(z)
    if valid.sum() < 200:
        return None
    near = valid & (np.where(valid, z, np.inf) <= np.percentile(z[valid], 1.0) + 250.0)
    comp = _largest(near)
    T_m_s = invert(T_scanner_from_model(table_angle_deg, np.asarray(axis_point_mm, float),
                                        np.asarray(axis_direction, float)))
    P = range_to_points(z, K)
    Pm = apply(T_m_s, P.reshape(-1, 3)).reshape(P.shape)
    # Nose tip: largest model Z after a 3×3 median, so one spike cannot win.
    zm = np.where(comp, Pm[:, :, 2], np.nan)
    zs = ndimage.median_filter(np.nan_to_num(zm, nan=-1e9), size=3, mode="constant", cval=-1e9)
    zs[~comp] = -np.inf
    iv, iu = np.unravel_index(int(np.argmax(zs)), zs.shape)
    tip = Pm[iv, iu]
    d = Pm - tip
    face = comp & (np.linalg.norm(np.where(comp[:, :, None], d, np.inf), axis=2) < 130.0)
    d[~face] = np.nan
    cover = np.asarray(ndimage.binary_fill_holes(face), dtype=bool)
    # Image directions of model X and Y at the tip, for "left/right/up" in any view.
    T_s_m = invert(T_m_s)
    pts = apply(T_s_m, np.array([tip, tip + [10.0, 0, 0], tip + [0, 10.0, 0]]))
    uv = project_points(pts, K.rgb())
    xd, yd = uv[1] - uv[0], uv[2] - uv[0]
    return _Face(d, face, cover, (int(iu), int(iv)), xd / np.linalg.norm(xd), yd / np.linalg.norm(yd))


def _band(f: _Face, x: tuple[float, float], y: tuple[float, float], mask: Mask | None = None) -> Mask:
    dx, dy = f.d[:, :, 0], f.d[:, :, 1]
    with np.errstate(invalid="ignore"):
        m = (dx >= x[0]) & (dx <= x[1]) & (dy >= y[0]) & (dy <= y[1])
    return m & (f.face if mask is None else mask)


def _extreme(f: _Face, m: Mask, key: int, largest: bool) -> tuple[tuple[float, float], int] | None:
    """Range pixel of the largest/smallest model coordinate ``key`` (0 x, 1 y, 2 z) inside ``m``."""
    n = int(m.sum())
    if n == 0:
        return None
    vals = np.where(m, f.d[:, :, key], np.nan)
    flat = int(np.nanargmax(vals) if largest else np.nanargmin(vals))
    iv, iu = np.unravel_index(flat, vals.shape)
    return (float(iu), float(iv)), n


def _profile(f: _Face, out: dict[str, Proposal]) -> None:
    """Nose tip (most protruding point) and subnasale (deepest midline point under the nose)."""
    w = PROFILE_HALF_WIDTH_MM
    out["nose_tip"] = Proposal(*_rgb_px((float(f.tip_px[0]), float(f.tip_px[1]))), 0.9)
    r = _extreme(f, _band(f, (-w, w), SUBNASALE_Y), 2, False)
    if r is not None and r[1] >= 5:
        out["subnasale"] = Proposal(*_rgb_px(r[0]), min(0.8, r[1] / 40.0))


def _model_y(f: _Face, p: Proposal) -> float:
    """Model-frame height (mm above the nose tip) of the surface around an RGB pixel."""
    iu, iv = int(round((p.u - 0.5) / 2.0)), int(round((p.v - 0.5) / 2.0))
    patch = f.d[max(iv - 3, 0):iv + 4, max(iu - 3, 0):iu + 4, 1]
    return float(np.nanmedian(patch)) if np.isfinite(patch).any() else float("nan")


def _midline_at(f: _Face, y: float) -> tuple[float, float] | None:
    """RGB pixel of the midline surface point at height ``y`` (mm above the nose tip)."""
    m = _band(f, (-PROFILE_HALF_WIDTH_MM, PROFILE_HALF_WIDTH_MM), (y - 2.0, y + 2.0))
    if not m.any():
        return None
    err = np.where(m, np.abs(f.d[:, :, 1] - y) + 0.5 * np.abs(f.d[:, :, 0]), np.inf)
    iv, iu = np.unravel_index(int(np.argmin(err)), err.shape)
    return _rgb_px((float(iu), float(iv)))


def _surface_at(f: _Face, x: float, y: float) -> tuple[float, float] | None:
    """RGB pixel of the face point nearest to model (x, y) (mm from the nose tip), within 2 mm."""
    m = _band(f, (x - 2.0, x + 2.0), (y - 2.0, y + 2.0))
    if not m.any():
        return None
    err = np.where(m, np.hypot(f.d[:, :, 0] - x, f.d[:, :, 1] - y), np.inf)
    iv, iu = np.unravel_index(int(np.argmin(err)), err.shape)
    return _rgb_px((float(iu), float(iv)))


def _model_xy(f: _Face, p: Proposal) -> tuple[float, float] | None:
    """Model-frame (x, y) (mm from the nose tip) of the surface around an RGB pixel."""
    iu, iv = int(round((p.u - 0.5) / 2.0)), int(round((p.v - 0.5) / 2.0))
    patch = f.d[max(iv - 2, 0):iv + 3, max(iu - 2, 0):iu + 3, :2].reshape(-1, 2)
    patch = patch[np.isfinite(patch).all(axis=1)]
    return (float(np.median(patch[:, 0])), float(np.median(patch[:, 1]))) if len(patch) else None


def _sublabiale(f: _Face, out: dict[str, Proposal]) -> None:
    """Sublabiale: the midline profile point deepest behind the chord from the lower lip to the
    chin's most protruding point (the labiomental fold's floor)."""
    if "lower_lip_mid" not in out:
        return
    y_li = _model_y(f, out["lower_lip_mid"])
    if not np.isfinite(y_li):
        return
    m = _band(f, (-PROFILE_HALF_WIDTH_MM / 2, PROFILE_HALF_WIDTH_MM / 2), (y_li - SUBLABIALE_REACH_MM[2], y_li))
    if m.sum() < 10:
        return
    vs, us = np.nonzero(m)
    y, z = f.d[vs, us, 1], f.d[vs, us, 2]
    # the lower lip's own front and the chin (pogonion): the most protruding points above and below
    lip, chin = y > y_li - SUBLABIALE_REACH_MM[0], y < y_li - SUBLABIALE_REACH_MM[1]
    if not lip.any() or not chin.any():
        return
    a, b = int(np.argmax(np.where(lip, z, -np.inf))), int(np.argmax(np.where(chin, z, -np.inf)))
    if y[a] - y[b] < 6.0:
        return
    t = np.clip((y - y[b]) / (y[a] - y[b]), 0.0, 1.0)
    depth = z[b] + t * (z[a] - z[b]) - z
    inner = (y < y[a] - 2.0) & (y > y[b] + 3.0)   # off the lip's and the chin's own slopes
    ys = np.sort(np.concatenate([[y[b], y[a]], y[(y > y[b]) & (y < y[a])]]))
    if not inner.any() or depth[inner].max() < 1.0 or np.diff(ys).max() > 4.0:
        return  # no fold between lip and chin, or the profile there is not seen
    k = int(np.flatnonzero(inner)[np.argmax(depth[inner])])
    out["sublabiale"] = Proposal(*_rgb_px((float(us[k]), float(vs[k]))), round(min(0.6, depth[k] / 5.0), 3))


def _priors(f: _Face, out: dict[str, Proposal]) -> None:
    """Midline points with little relief of their own, placed from found features by anthropometry.

    The nasion lies about 9 mm above the pupil line, the glabella about 6 mm and the supraglabella
    about 16 mm above that, the rhinion 60 % of the way from the nasion down to the nose tip; the
    pogonion about 11 mm below the lower-lip midpoint; each orbitale about 11 mm below its pupil
    (adult means, Farkas 1994). Their confidence is low: the operator should check them. The
    mid-philtrum is halfway between the subnasale and the upper lip's midpoint.
    """
    ys = [_model_y(f, out[n]) for n in ("right_pupil", "left_pupil") if n in out]
    ys = [y for y in ys if np.isfinite(y)]
    if ys:
        y_eye = float(np.mean(ys))
        for name, dy in (("nasion", 9.0), ("glabella", 15.0), ("supraglabella", 25.0)):
            uv = _midline_at(f, y_eye + dy)
            if uv is not None:
                out[name] = Proposal(uv[0], uv[1], 0.35 if name != "supraglabella" else 0.25)
        # rhinion: about 60 % of the way down the dorsum from the nasion to the tip (y = 0 here)
        uv = _midline_at(f, 0.4 * (y_eye + 9.0))
        if uv is not None:
            out["rhinion"] = Proposal(uv[0], uv[1], 0.3)
    # mid-philtrum: halfway between subnasale and labrale superius, both found from the relief/colour
    if "subnasale" in out and "upper_lip_mid" in out:
        y_sn, y_ls = _model_y(f, out["subnasale"]), _model_y(f, out["upper_lip_mid"])
        uv = _midline_at(f, 0.5 * (y_sn + y_ls)) if np.isfinite(y_sn) and np.isfinite(y_ls) else None
        if uv is not None:
            out["mid_philtrum"] = Proposal(uv[0], uv[1], 0.5)
    for side in ("right", "left"):
        pupil = out.get(f"{side}_pupil")
        xy = _model_xy(f, pupil) if pupil is not None else None
        if xy is not None:
            # orbitale: the infraorbital rim about 11 mm below the pupil centre
            uv = _surface_at(f, xy[0], xy[1] - ORBITALE_BELOW_PUPIL_MM)
            if uv is not None:
                out[f"{side}_orbitale"] = Proposal(uv[0], uv[1], 0.3)
    if "lower_lip_mid" in out:
        y_lip = _model_y(f, out["lower_lip_mid"])
        uv = _midline_at(f, y_lip - 11.0) if np.isfinite(y_lip) else None
        if uv is not None:
            out["chin"] = Proposal(uv[0], uv[1], 0.3)


# Landmarks placed relative to a found one (model mm: lateral away from the midline, up), adult
# anthropometry (Farkas 1994; tissue-depth landmark descriptions): rough pre-fills for the operator.
RELATIVE_MM: dict[str, tuple[str, float, float]] = {
    "lateral_orbit": ("eye_outer", 7.0, 1.0),
    "supra_m2": ("mouth_corner", 14.0, 14.0),
    "occlusal_line": ("mouth_corner", 16.0, 0.0),
    "sub_m2": ("mouth_corner", 12.0, -14.0),
}
METOPION_ABOVE_PUPILS_MM = 45.0


def _relative(f: _Face, out: dict[str, Proposal]) -> None:
    """Metopion above the pupils and the cheek/orbit points beside a found eye or mouth corner, on
    the surface, with low confidence; none where the surface there is not seen."""
    ys = [xy[1] for n in ("right_pupil", "left_pupil") if n in out and (xy := _model_xy(f, out[n])) is not None]
    if ys:
        uv = _midline_at(f, float(np.mean(ys)) + METOPION_ABOVE_PUPILS_MM)
        if uv is not None:
            out["metopion"] = Proposal(uv[0], uv[1], 0.2)
    for side, sx in (("right", -1.0), ("left", 1.0)):
        for name, (ref, dx, dy) in RELATIVE_MM.items():
            p = out.get(f"{side}_{ref}")
            xy = _model_xy(f, p) if p is not None else None
            if xy is None:
                continue
            uv = _surface_at(f, xy[0] + sx * dx, xy[1] + dy)
            if uv is not None:
                out[f"{side}_{name}"] = Proposal(uv[0], uv[1], 0.2)


def _lab(rgb: NDArray[np.uint8]) -> F64:
    return np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB), dtype=np.float64)


def _ends(mask_rgb: Mask, xdir: F64) -> tuple[F64, F64] | None:
    """The two extreme pixels of a mask along an image direction: (towards −xdir, towards +xdir)."""
    vs, us = np.nonzero(mask_rgb)
    if len(us) < 4:
        return None
    s = us * xdir[0] + vs * xdir[1]
    lo, hi = int(np.argmin(s)), int(np.argmax(s))
    return np.array([us[lo], vs[lo]], float), np.array([us[hi], vs[hi]], float)


def _component_near(mask: Mask, seed_uv: tuple[float, float]) -> Mask:
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return mask
    u, v = int(round(seed_uv[0])), int(round(seed_uv[1]))
    h, w = mask.shape
    ys, xs = np.nonzero(lab > 0)
    k = int(np.argmin((xs - u) ** 2 + (ys - v) ** 2))
    best = lab[ys[k], xs[k]]
    if (xs[k] - u) ** 2 + (ys[k] - v) ** 2 > 12 ** 2 or not (0 <= u < w and 0 <= v < h):
        return np.zeros_like(mask)
    return np.asarray(lab == best)


def _eyes(f: _Face, rgb: NDArray[np.uint8], lab: F64, skin_L: float, out: dict[str, Proposal]) -> None:
    grey = cv2.GaussianBlur(lab[:, :, 0], (0, 0), 1.5)
    chroma = np.hypot(lab[:, :, 1] - 128.0, lab[:, :, 2] - 128.0)
    for side, sign in (("right", -1.0), ("left", 1.0)):
        xb = (EYE_X[0], EYE_X[1]) if sign > 0 else (-EYE_X[1], -EYE_X[0])
        # Pupils and irises drop out of the range image: close the window over them.
        win_r = np.asarray(ndimage.binary_closing(_band(f, xb, EYE_Y), iterations=3), dtype=bool) & f.cover
        if win_r.sum() < 30:
            continue
        win = _upsample(win_r)
        vis = min(1.0, float(win_r.sum()) / 250.0)
        # An iris is dark with bright sclera on both sides; a brow or the hairline is not.
        side_l = np.roll(ndimage.maximum_filter1d(grey, size=9, axis=1), 10, axis=1)
        side_r = np.roll(ndimage.maximum_filter1d(grey, size=9, axis=1), -10, axis=1)
        score = np.where(win, np.minimum(side_l, side_r) - grey, -np.inf)
        pv, pu = np.unravel_index(int(np.argmax(score)), score.shape)
        contrast = float(score[pv, pu])
        if contrast < 20.0:  # no iris between bright sclera here (eye closed or hidden)
            continue
        out[f"{side}_pupil"] = Proposal(float(pu), float(pv), round(min(1.0, contrast / 60.0) * vis, 3))
        # Fissure: sclera (bright, grey) or iris/pupil (dark), connected to the pupil.
        sclera = (lab[:, :, 0] > skin_L + 12.0) & (chroma < 18.0)
        iris = lab[:, :, 0] < skin_L - 30.0
        fissure = np.asarray(ndimage.binary_closing((sclera | iris) & win, iterations=1), dtype=bool)
        # An eye fissure is at most ~20 mm from pupil to corner and a few mm high.
        vv, uu = np.mgrid[0:fissure.shape[0], 0:fissure.shape[1]]
        along = (uu - pu) * f.x_dir_rgb[0] + (vv - pv) * f.x_dir_rgb[1]
        across = (uu - pu) * f.y_dir_rgb[0] + (vv - pv) * f.y_dir_rgb[1]
        fissure &= (np.abs(along) <= EYE_REACH_PX) & (np.abs(across) <= 9.0)
        fissure = _component_near(fissure, (float(pu), float(pv)))
        ends = _ends(fissure, f.x_dir_rgb)
        if ends is None:
            continue
        # Towards −X is the subject's right; the inner corner of each eye faces the midline.
        minus, plus = ends
        inner, outer = (plus, minus) if sign < 0 else (minus, plus)
        conf = round(0.7 * vis, 3)
        out[f"{side}_eye_inner"] = Proposal(float(inner[0]), float(inner[1]), conf)
        out[f"{side}_eye_outer"] = Proposal(float(outer[0]), float(outer[1]), conf)


def _brows(f: _Face, lab: F64, skin_L: float, out: dict[str, Proposal]) -> None:
    for side, sign in (("right", -1.0), ("left", 1.0)):
        pupil = out.get(f"{side}_pupil")
        if pupil is None:
            continue
        xb = (BROW_X[0], BROW_X[1]) if sign > 0 else (-BROW_X[1], -BROW_X[0])
        pv_r = int(np.clip(round((pupil.v - 0.5) / 2.0), 0, 199))
        pu_r = int(np.clip(round((pupil.u - 0.5) / 2.0), 0, 199))
        py = f.d[pv_r, pu_r, 1]
        if not np.isfinite(py):
            py = 32.0
        win = _upsample(_band(f, xb, (py + 8.0, py + 26.0), f.cover) & f.cover)
        dark = win & (cv2.GaussianBlur(lab[:, :, 0], (0, 0), 1.0) < skin_L - 18.0)
        dark = _largest(np.asarray(ndimage.binary_opening(dark, iterations=1), dtype=bool))
        ends = _ends(dark, f.x_dir_rgb)
        if ends is None or dark.sum() < 20:
            continue
        minus, plus = ends
        inner = plus if sign < 0 else minus
        # Only the inner end: the outer end fades into the temple and is not found reliably
        # (tests/benchmarks/bench_landmark_proposer.py measured errors of 15–25 px for it).
        out[f"{side}_brow_inner"] = Proposal(float(inner[0]), float(inner[1]), 0.4)


def _mouth(f: _Face, lab: F64, skin_a: float, skin_L: float, out: dict[str, Proposal]) -> None:
    win = _upsample(_band(f, (-MOUTH_X, MOUTH_X), MOUTH_Y, f.cover) & f.cover)
    if win.sum() < 50:
        return
    a = cv2.GaussianBlur(lab[:, :, 1], (0, 0), 1.0)
    L = cv2.GaussianBlur(lab[:, :, 0], (0, 0), 1.0)
    # Lips are redder than skin; the slit between them and the corner pits are darker: together
    # they reach the corners, where the red fades.
    red = win & (a > skin_a + 4.0)
    near_red = np.asarray(ndimage.binary_dilation(red, iterations=4), dtype=bool)
    lips = red | (win & near_red & (skin_L - 15.0 > L))
    lips = _largest(np.asarray(ndimage.binary_opening(lips, iterations=1), dtype=bool))
    if lips.sum() < 30:
        return
    ends = _ends(lips, f.x_dir_rgb)
    if ends is None:
        return
    minus, plus = ends
    conf = round(min(0.8, float(lips.sum()) / 600.0), 3)
    out["right_mouth_corner"] = Proposal(float(minus[0]), float(minus[1]), conf)
    out["left_mouth_corner"] = Proposal(float(plus[0]), float(plus[1]), conf)
    # Lip midpoints: the top and bottom of the lips on the face's midline (model x ≈ 0).
    midline = _upsample(_band(f, (-2.5, 2.5), MOUTH_Y, f.cover))
    vs, us = np.nonzero(lips & midline)
    if len(us) >= 3:
        up = us * f.y_dir_rgb[0] + vs * f.y_dir_rgb[1]
        top, bottom = int(np.argmax(up)), int(np.argmin(up))
        out["upper_lip_mid"] = Proposal(float(us[top]), float(vs[top]), conf * 0.8)
        out["lower_lip_mid"] = Proposal(float(us[bottom]), float(vs[bottom]), conf * 0.8)
    # Crista philtri: where each philtral column meets the upper vermilion border (the top of the
    # lips at |x| ≈ 5 mm), one pixel above the border.
    for side, (x0, x1) in (("right", (-CPH_X_MM[1], -CPH_X_MM[0])), ("left", CPH_X_MM)):
        vs, us = np.nonzero(lips & _upsample(_band(f, (x0, x1), MOUTH_Y, f.cover)))
        if len(us) >= 3:
            up = us * f.y_dir_rgb[0] + vs * f.y_dir_rgb[1]
            k = int(np.argmax(up))
            out[f"{side}_crista_philtri"] = Proposal(float(us[k] + f.y_dir_rgb[0]), float(vs[k] + f.y_dir_rgb[1]),
                                                     round(conf * 0.7, 3))


def propose_landmarks(range_mm: NDArray[np.floating], rgb: NDArray[np.uint8], K: Intrinsics,
                      table_angle_deg: float, axis_point_mm: Sequence[float],
                      axis_direction: Sequence[float]) -> dict[str, Proposal]:
    """Propose landmark positions (RGB px) for one view.

    range_mm: (200, 200) depth mm, NaN missing; rgb: (400, 400, 3) uint8; K: range intrinsics;
    table_angle_deg and the axis (scanner frame, mm; direction up) place the view in the
    model frame. Landmarks whose feature is not found (e.g. hidden in a side view) are left out.
    """
    f = _face_geometry(range_mm, K, table_angle_deg, axis_point_mm, axis_direction)
    if f is None:
        return {}
    out: dict[str, Proposal] = {}
    _profile(f, out)
    lab = _lab(np.ascontiguousarray(rgb, dtype=np.uint8))
    cheeks = _upsample(_band(f, (-60.0, 60.0), (-15.0, 5.0)))
    cheeks &= ~_upsample(_band(f, (-15.0, 15.0), (-40.0, 15.0)))  # not the nose
    if cheeks.sum() < 50:
        return out
    skin_L = float(np.median(lab[:, :, 0][cheeks]))
    skin_a = float(np.median(lab[:, :, 1][cheeks]))
    _eyes(f, rgb, lab, skin_L, out)
    _brows(f, lab, skin_L, out)
    _mouth(f, lab, skin_a, skin_L, out)
    _sublabiale(f, out)
    _priors(f, out)
    if abs(table_angle_deg) > SIDE_VIEW_DEG:
        # In a side view the far eye's outer corner, mouth corner and brow end are behind the
        # cheek and nose: what the rules find there is the silhouette, not the feature.
        far = "left" if table_angle_deg > 0 else "right"
        for name in (f"{far}_eye_outer", f"{far}_mouth_corner"):
            out.pop(name, None)
    _relative(f, out)
    return out
