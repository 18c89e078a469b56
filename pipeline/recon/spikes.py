"""Stage 2: spike (protruding vertex) correction on a view's organized grid.

A stripe scanner's spikes are samples pulled *towards* the scanner along their own ray (the peak
detector is pulled off the surface at reflectance and depth edges). On the organized grid that
is a smaller depth z at a fixed pixel, so each sample is judged by its depth against a robust
local surface z(u, v) predicted from its neighbours alone, and only in one direction:

- the surface is a leave-one-out quadratic fitted to the 5×5 neighbours that exist (neighbours
  across a depth jump excluded), so an edge sample with a one-sided neighbourhood is fitted from
  the side that is there (a small ridge on the quadratic terms makes such a window fit a plane
  rather than extrapolate an undetermined curvature); it is iteratively reweighted (Tukey biweight) so that neighbouring
  spikes — they come in runs along an edge — get no weight, and refitted with the samples already
  flagged left out;
- a sample is a spike when it lies in *front* of that surface by more than
  max(``min_mm``, ``k_sigma`` · σ), σ being the noise measured from the data at that place: the
  larger of the view's median fit RMS and the mean inlier RMS of the fits around the sample (it
  grows with distance, defocus and a weak laser return). A sample behind its surface is never a
  spike, which halves the false alarms of a two-sided test at the same threshold.

- a second prediction along the straightest of the four grid lines through the sample (a 1-D
  leave-one-out quadratic) catches the spikes inside one-pixel grooves and on one-pixel ridges
  (lip slit, nostril rims, silhouette columns), which a 5×5 surface smooths over. Next to an edge
  (a missing sample or a depth step within one pixel, derived from the range image; the spikes sit
  at depth and reflectance edges) a small margin flags; elsewhere, where fine relief puts good
  samples half a millimetre off a grid line, only a large one does.

- the registered RGB image says where the spikes can be: at reflectance edges (lip border, brows,
  nostrils, the silhouette against the background). A sample with no such edge in the image
  (``reflectance_contrast``) whose 5×5 verdict is marginal is a spike only when it is also in front
  of its 3×3 median (over seven simulated subjects 116 fewer good samples and no spike lost; over
  seven others 115 fewer and one lost).
  Conversely, at an image edge beside a depth edge, where a fifth of the samples are spikes, a
  weaker 5×5 verdict counts when the 3×3 median and the straightest grid line agree with it; at an
  image edge away from depth edges, standing in front of every nearly straight grid line counts at
  a smaller margin when the 3×3 median and the 5×5 fit lean the same way.

- the view's re-scan, where the station kept one (`pipeline.recon.rescan`), has replaced the spikes
  it disagrees with before this stage. A sample it agrees with is held to a larger margin, unless
  the scan's sample leans forward of the re-scan's by more than 3.6 σ of their difference: then a
  smaller margin counts, and the gates for untrusted fits and image regions without edges do not
  apply (subjects at ≥ 99 % of the spikes and < 1 % of the good samples removed: 48 → 51 of 54 on
  1–14 and 101–140, where its thresholds were chosen, 72 → 77 of 80 on 141–220; good samples
  removed, pooled, 0.71 → 0.74–0.75 %).

Spikes are moved along their ray onto the fitted surface (closing the one-sample holes they would
leave); where the fit is not trusted they are deleted. Those the re-scan confirms beside a missing
sample, where the fits extrapolate across the gap, are *doubtful*: at the nostril rims most of them
are good samples, so the hole filling (stage 5) takes the surface they make as soft data.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, mesh_from_points

F64 = NDArray[np.float64]
BoolGrid = NDArray[np.bool_]


@dataclass(frozen=True)
class SpikeConfig:
    """Spike test parameters (mm, range pixels).

    radius_px: half-width of the fitting window; jump_mm: neighbours further than this from the
    window's median depth are across a depth jump and not used; min_support: inliers needed for
    a fit (fewer: the sample is judged against its 3×3 median instead and deleted, not refilled);
    k_sigma, min_mm: a sample is a spike when it is in front of its fit by more than
    max(min_mm, k_sigma · σ); passes: fits, each later one without the samples flagged so far;
    irls_iterations: reweighting steps per fit; ridge: penalty on the quadratic terms (in units of
    one neighbour's weight at 1 px), so that a window whose curvature is undetermined fits a plane;
    edge_jump_mm, crease_mm, crease_k_sigma, crease_curvature_mm: the crease test
    (`crease_prediction`) on samples within one pixel of a missing sample or of a 4-neighbour depth
    step over ``edge_jump_mm``: a spike when in front of the straightest grid line's 1-D prediction
    by more than max(``crease_mm``, ``crease_k_sigma`` · σ) (σ: the view's median fit RMS), that
    line's curvature term being below ``crease_curvature_mm`` (the 3×3 median, wherever it is used,
    takes only the neighbours within ``edge_jump_mm`` of the sample); crease_interior_mm: the same test's
    margin on the other samples (0.75 mm there flags fine relief; this one flagged 2 spikes for 4 good
    samples over seven simulated subjects); untrusted_factor: a sample whose fit
    disagrees with its 3×3 median (an extrapolation past a silhouette) is a spike only when in front
    of the fit by more than this many thresholds, or also in front of the median; quiet_contrast,
    quiet_factor, quiet_median_mm: a sample whose RGB contrast (`reflectance_contrast`) is below
    ``quiet_contrast`` and that is in front of its fit by at most ``quiet_factor`` thresholds is a
    spike only when also in front of its 3×3 median by more than ``quiet_median_mm``;
    edge_contrast, agreed_factor, agreed_line_mm: an edge sample whose RGB contrast is above
    ``edge_contrast`` is a spike already when in front of its fit by ``agreed_factor`` thresholds,
    provided it is also in front of its 3×3 median and of its straightest grid line by more than
    that line's curvature term less ``agreed_line_mm``;
    interior_contrast, interior_line_mm, interior_curvature_mm, interior_factor: a sample away from
    edges whose RGB contrast is above ``interior_contrast`` is a spike already when in front of every
    nearly straight grid line through it (curvature term below ``interior_curvature_mm``,
    `nearest_straight_line`) by more than ``interior_line_mm`` (instead of ``crease_interior_mm``),
    provided it is also in front of its 3×3 median and of its 5×5 fit by ``interior_factor``
    thresholds; confirmed_mm: a sample its view's re-scan confirms (`RescanResult.agreed`) and that
    has no missing 8-neighbour is a spike only when in front of its 5×5 fit by more than this;
    leaning_mm: a sample its re-scan agrees with but that leans forward (`RescanResult.leaning`) is a
    spike already when in front of its 5×5 fit by more than this.
    """

    radius_px: int = 2
    jump_mm: float = 6.0
    min_support: int = 5
    k_sigma: float = 3.0
    min_mm: float = 0.4
    passes: int = 2
    irls_iterations: int = 3
    ridge: float = 0.1
    edge_jump_mm: float = 3.0
    crease_mm: float = 0.75
    crease_k_sigma: float = 5.0
    crease_curvature_mm: float = 0.5
    crease_interior_mm: float = 1.5
    untrusted_factor: float = 1.5
    quiet_contrast: float = 0.2
    quiet_factor: float = 1.5
    quiet_median_mm: float = 0.5
    edge_contrast: float = 0.4
    agreed_factor: float = 0.65
    agreed_line_mm: float = 0.1
    interior_contrast: float = 0.3
    interior_line_mm: float = 0.6
    interior_curvature_mm: float = 0.3
    interior_factor: float = 0.2
    # two scans agreeing within the re-scan's threshold leave only a spike repeated at the pixel
    # with a like offset, and a spike stands 1 mm or more in front; most of what the rules flag
    # there is surface the 5×5 fit or a grid line does not follow (creases, silhouettes)
    confirmed_mm: float = 0.6
    leaning_mm: float = 0.3


@dataclass
class SpikeResult:
    mesh: RangeMesh
    removed: BoolGrid  # (H, W) samples judged spikes
    refilled: int
    deleted: int
    excluded: BoolGrid  # (H, W) other samples in no triangle of the output (not surface)
    # (H, W) removed samples the re-scan confirms beside a missing sample, where the fits that judged
    # them extrapolate across the gap: out of the surface, but evidence for filling the hole there
    doubtful: BoolGrid


@dataclass
class LocalFit:
    """Per-sample leave-one-out surface (H, W): predicted depth (mm, NaN where not fitted), inlier
    residual RMS of the neighbours (mm) and inlier count; ``coef`` (H, W, 6): the quadratic's
    coefficients of 1, du, dv, du², dv², du·dv in range pixels about the sample (NaN where not
    fitted), kept only when asked for."""

    pred: F64
    rms: F64
    support: NDArray[np.int64]
    coef: F64 | None = None


def _shift(a: F64, dv: int, du: int, fill: float = np.nan) -> F64:
    """out[v, u] = a[v + dv, u + du] (fill outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    vs, vd = slice(max(dv, 0), h + min(dv, 0)), slice(max(-dv, 0), h + min(-dv, 0))
    us, ud = slice(max(du, 0), w + min(du, 0)), slice(max(-du, 0), w + min(-du, 0))
    out[vd, ud] = a[vs, us]
    return out


def _median3(z: F64, centre: F64, step_mm: float) -> F64:
    """Lower median of the valid samples of each 3×3 neighbourhood of ``z`` (mm) that lie within
    ``step_mm`` of ``centre``, the sample's own depth (NaN if none): across a depth step the other
    surface says nothing about the sample, as in the fits."""
    st = np.stack([_shift(z, dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=-1)
    st = np.where(np.abs(st - centre[..., None]) <= step_mm, st, np.nan)
    n = np.isfinite(st).sum(-1)
    st = np.sort(st, axis=-1)  # NaN last
    k = np.clip((n - 1) // 2, 0, 8)
    med = np.take_along_axis(st, k[..., None], -1)[..., 0]
    return np.where(n > 0, med, np.nan)


def _median_of(Zn: F64) -> F64:
    """Lower median of each row's finite values (NaN where none)."""
    n = np.isfinite(Zn).sum(1)
    st = np.sort(Zn, axis=1)
    k = np.clip((n - 1) // 2, 0, Zn.shape[1] - 1)
    med = np.take_along_axis(st, k[:, None], 1)[:, 0]
    return np.where(n > 0, med, np.nan)


def local_fit(z: F64, usable: BoolGrid, config: SpikeConfig, sigma_mm: float = 0.15,
              only: BoolGrid | None = None, include_centre: bool = False) -> LocalFit:
    """Robust leave-one-out quadratic prediction of z at the finite samples (``only``: a subset).

    z: (H, W) depth along the scanner's +Z (mm), NaN missing; usable: samples that may serve as
    neighbours; sigma_mm: noise σ setting the Tukey scale (4.685 σ); include_centre: fit the
    sample itself too (a denoised surface, not a test of the sample) and return the coefficients.
    The first step is a plain least-squares fit to the neighbours within ``jump_mm`` of their
    median; the reweighting then drops neighbouring spikes from it.
    """
    r = config.radius_px
    h, w = z.shape
    pad = np.pad(np.where(usable, z, np.nan), r, constant_values=np.nan)
    vv, uu = np.nonzero(np.isfinite(z) if only is None else np.isfinite(z) & only)
    offsets = [(dv, du) for dv in range(-r, r + 1) for du in range(-r, r + 1) if include_centre or (dv, du) != (0, 0)]
    B = np.array([[1.0, du, dv, du * du, dv * dv, du * dv] for dv, du in offsets])  # (n, 6)
    BB = (B[:, :, None] * B[:, None, :]).reshape(len(B), 36)
    Zn = np.stack([pad[vv + r + dv, uu + r + du] for dv, du in offsets], axis=1)  # (N, n)
    ref = _median_of(Zn)
    M = np.isfinite(Zn) & (np.abs(Zn - ref[:, None]) < config.jump_mm)
    Z0 = np.where(M, Zn, 0.0)
    c = 4.685 * max(sigma_mm, 0.03)
    # a one-sided or sparse window leaves the curvature undetermined: a ridge on the quadratic
    # terms turns that fit into a plane instead of an arbitrary extrapolation
    reg = np.diag([1e-6, 1e-6, 1e-6, config.ridge, config.ridge, config.ridge])
    W = M.astype(np.float64)
    coef = np.zeros((len(vv), 6))
    res = np.zeros_like(Z0)
    for _ in range(config.irls_iterations):
        ata = (W @ BB).reshape(-1, 6, 6) + reg
        coef = np.linalg.solve(ata, ((W * Z0) @ B)[..., None])[..., 0]
        res = np.where(M, Z0 - coef @ B.T, 0.0)
        W = np.where(M, np.clip(1.0 - (res / c) ** 2, 0.0, None) ** 2, 0.0)
    inl = W > 0.05
    support = inl.sum(1)
    rms = np.sqrt((np.where(inl, res, 0.0) ** 2).sum(1) / np.maximum(support - 6, 1))
    out = LocalFit(np.full((h, w), np.nan), np.full((h, w), np.nan), np.zeros((h, w), dtype=np.int64))
    out.pred[vv, uu], out.rms[vv, uu], out.support[vv, uu] = coef[:, 0], rms, support
    if include_centre:
        out.coef = np.full((h, w, 6), np.nan)
        out.coef[vv, uu] = coef
    return out


def _window_mean(a: F64, size: int) -> F64:
    """Mean of the finite values of each size×size window (NaN where none)."""
    ok = np.isfinite(a)
    num = ndimage.uniform_filter(np.where(ok, a, 0.0), size)
    den = ndimage.uniform_filter(ok * 1.0, size)
    # the filter's rounding leaves ~1e-17 instead of 0 where a window holds no value
    has = den > 0.5 / size**2
    return np.where(has, num / np.where(has, den, 1.0), np.nan)


def edge_samples(z: F64, jump_mm: float) -> BoolGrid:
    """(H, W) finite samples within one pixel (8-neighbourhood) of a sample that has a missing
    4-neighbour or a 4-neighbour more than ``jump_mm`` away in depth: silhouettes, hole borders and
    steps, derived from the range image alone."""
    valid = np.isfinite(z)
    step = np.zeros_like(valid)
    for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        zs = _shift(z, dv, du)
        with np.errstate(invalid="ignore"):
            step |= ~np.isfinite(zs) | (np.abs(zs - z) > jump_mm)
    return valid & ndimage.binary_dilation(step & valid, np.ones((3, 3), dtype=bool))


def crease_prediction(z: F64) -> tuple[F64, F64]:
    """Leave-one-out 1-D quadratic prediction of each sample along its straightest grid line.

    Along each of the four grid lines through a sample (rows, columns, diagonals) the quadratic
    through the neighbours at ±1 and ±2 predicts (−z₋₂ + 4z₋₁ + 4z₁ − z₂)/6; the line whose outer
    curvature term |z₋₂ + z₂ − z₋₁ − z₁|·2/3 (mm, ≈ 2·z'' per px²) is least is kept. Along a
    one-pixel groove or ridge that is the line along the crease, which a 5×5 surface cannot follow.
    z: (H, W) depth (mm), NaN where missing or not to be used. Returns (prediction, curvature),
    NaN / inf where no line has all four neighbours.
    """
    best_p = np.full(z.shape, np.nan)
    best_k = np.full(z.shape, np.inf)
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a2, a1 = _shift(z, -2 * dv, -2 * du), _shift(z, -dv, -du)
        b1, b2 = _shift(z, dv, du), _shift(z, 2 * dv, 2 * du)
        k = np.abs(a2 + b2 - a1 - b1) * (2.0 / 3.0)
        k = np.where(np.isfinite(k), k, np.inf)
        better = k < best_k
        best_k = np.where(better, k, best_k)
        best_p = np.where(better, (-a2 + 4.0 * a1 + 4.0 * b1 - b2) / 6.0, best_p)
    return best_p, best_k


def nearest_straight_line(z: F64, max_curvature_mm: float) -> F64:
    """(H, W) the leave-one-out 1-D prediction nearest the scanner (smallest z, mm) of each sample
    among the grid lines through it that are nearly straight (curvature term of `crease_prediction`
    below ``max_curvature_mm``); NaN where none is. A spike in a one-pixel groove is in front of the
    line along the groove, and the lines across it are bent; a good sample on a one-pixel ridge is
    in front of the straight lines across the ridge but not of the one along it, so a sample in
    front of every straight line is not on a ridge. z: (H, W) depth (mm), NaN where missing or not
    to be used.
    """
    nearest = np.full(z.shape, np.inf)
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a2, a1 = _shift(z, -2 * dv, -2 * du), _shift(z, -dv, -du)
        b1, b2 = _shift(z, dv, du), _shift(z, 2 * dv, 2 * du)
        with np.errstate(invalid="ignore"):
            straight = np.abs(a2 + b2 - a1 - b1) * (2.0 / 3.0) < max_curvature_mm
        nearest = np.where(straight, np.fmin(nearest, (-a2 + 4.0 * a1 + 4.0 * b1 - b2) / 6.0), nearest)
    return np.where(np.isfinite(nearest), nearest, np.nan)


def reflectance_contrast(rgb: NDArray[np.uint8], valid: BoolGrid) -> F64:
    """(H, W) reflectance-edge strength at each range pixel from the registered RGB image.

    rgb: (2H, 2W, 3) in RGB order, registered to the range grid (RGB pixels 2u, 2u + 1 cover range
    pixel u, docs/frames.md); valid: the range samples present. The red channel (skin's albedo
    edges are strongest there) is averaged over each range pixel's 2×2 RGB pixels; the result is
    the magnitude of its central-difference gradient over two range pixels, divided by the median
    red of the present samples, so that exposure and skin tone do not matter (0 on uniform skin,
    about 1 where the image goes from skin to black). Zero on the image border.
    """
    h, w = valid.shape
    if rgb.shape[:2] != (2 * h, 2 * w):
        raise ValueError(f"RGB image {rgb.shape[:2]} is not registered 2:1 to the {h}×{w} range grid")
    red = rgb[..., 0].astype(np.float64).reshape(h, 2, w, 2).mean(axis=(1, 3))
    g = np.zeros((h, w))
    g[1:-1, 1:-1] = np.hypot(red[1:-1, 2:] - red[1:-1, :-2], red[2:, 1:-1] - red[:-2, 1:-1])
    level = float(np.median(red[valid])) if valid.any() else 0.0
    return g / max(level, 1.0)


def remove_spikes(mesh: RangeMesh, mesh_config: RangeMeshConfig, config: SpikeConfig,
                  rgb: NDArray[np.uint8] | None = None, confirmed: BoolGrid | None = None,
                  leaning: BoolGrid | None = None) -> SpikeResult:
    """Stage 2. Returns the corrected mesh and which samples were removed as spikes.

    rgb: the view's registered RGB image (400×400×3), if at hand: where it shows no reflectance
    edge, a marginal verdict needs the 3×3 median's agreement. Samples in no triangle of the input
    mesh (silhouettes, islands of one) are not judged: they are not surface and stay out of the
    output mesh (``excluded``). confirmed: (H, W) samples the view's re-scan agrees with
    (``SpikeConfig.confirmed_mm``); leaning: (H, W) those of them in front of the re-scan's sample by
    more than its noise explains (``SpikeConfig.leaning_mm``; not held to ``confirmed_mm``).
    """
    pts = mesh.points
    z = pts[..., 2]
    valid = np.isfinite(z)
    in_mesh = mesh.confidence > 0
    flagged = np.zeros_like(valid)
    sigma = 0.15
    fit = LocalFit(np.full(z.shape, np.nan), np.full(z.shape, np.nan), np.zeros(z.shape, dtype=np.int64))
    thr = np.full(z.shape, np.inf)
    win = 2 * config.radius_px + 1
    for k in range(config.passes):
        # later passes refit only where the window held a flagged sample
        near = None if k == 0 else ndimage.binary_dilation(flagged, np.ones((win, win)))
        f = local_fit(z, valid & ~flagged, config, sigma, near)
        sel = np.ones_like(valid) if near is None else near
        fit.pred[sel], fit.rms[sel], fit.support[sel] = f.pred[sel], f.rms[sel], f.support[sel]
        fit_ok = valid & (fit.support >= config.min_support)
        # the view's noise level: the median fit RMS (one fit's RMS is inflated by a neighbouring
        # spike or a crease); noisier places (far, defocused, dark) raise it locally
        sigma = float(np.median(fit.rms[fit_ok])) if fit_ok.any() else 0.15
        local = np.nan_to_num(_window_mean(fit.rms, win), nan=0.0)
        thr = np.maximum(config.min_mm, config.k_sigma * np.fmax(sigma, local))
        # one-sided, along the ray: a spike is always in front of the surface (smaller depth)
        flagged = fit_ok & in_mesh & (fit.pred - z > thr)
    # creases and silhouettes, where the spikes are: the 5×5 surface cannot follow a one-pixel groove
    # or ridge, the straightest grid line through the sample can (with a small margin only next to an
    # edge: elsewhere that margin flags fine relief and finds almost no spike)
    surface = fit.pred.copy()  # the 5×5 fits, before the grid lines replace some
    line, curv = crease_prediction(np.where(valid & ~flagged, z, np.nan))
    edge = edge_samples(z, config.edge_jump_mm)
    margin = np.where(edge, config.crease_mm, config.crease_interior_mm)
    crease = (in_mesh & ~flagged & (curv < config.crease_curvature_mm)
              & (line - z > np.maximum(margin, config.crease_k_sigma * sigma)))
    fit.pred = np.where(crease, line, fit.pred)
    flagged |= crease
    # too few neighbours for a surface fit (hole borders, silhouettes): judged in front of the 3×3
    # median, and deleted rather than refilled. The median (a second witness for the rules below)
    # takes the neighbours on the sample's side of a depth step only: at a silhouette the nearer
    # surface put it in front of a spike on the farther one, and the gates then kept the spike
    med = _median3(np.where(valid & ~flagged, z, np.nan), z, config.edge_jump_mm)
    contrast = None if rgb is None else reflectance_contrast(rgb, valid)
    if contrast is not None:
        # at a reflectance edge beside a depth edge, where spikes are common, weaker evidence from
        # the 5×5 fit is enough when the 3×3 median and the straightest grid line agree with it
        agreed = (in_mesh & ~flagged & edge & fit_ok & (contrast > config.edge_contrast)
                  & (fit.pred - z > config.agreed_factor * thr) & (med - z > 0.0)
                  & (line - z > curv - config.agreed_line_mm))
        flagged |= agreed
        # away from depth edges, a reflectance edge raises the prior odds the same way: standing in
        # front of every nearly straight grid line (not on a one-pixel ridge, which the line along it
        # follows), with the 3×3 median and the 5×5 fit leaning the same way, is enough at a smaller
        # margin than ``crease_interior_mm``; the lines keep the samples flagged so far, so that a
        # one-pixel ridge whose neighbours were flagged is still followed by the line along it
        nearest = nearest_straight_line(np.where(valid, z, np.nan), config.interior_curvature_mm)
        inner = (in_mesh & ~flagged & ~edge & fit_ok & (contrast > config.interior_contrast)
                 & (nearest - z > config.interior_line_mm) & (med - z > 0.0)
                 & (fit.pred - z > config.interior_factor * thr))
        flagged |= inner
    # in front of the re-scan by more than the noise explains (short of its threshold) and in front
    # of the 5×5 fit: two independent leanings, each alone too weak
    lean = np.zeros_like(valid) if leaning is None else in_mesh & fit_ok & leaning & (surface - z > config.leaning_mm)
    flagged |= lean
    # beside a missing sample the 5×5 fit extrapolates across the gap: not a measure there
    border = ndimage.binary_dilation(~valid, np.ones((3, 3))) & valid
    sure = np.zeros_like(valid) if confirmed is None else confirmed if leaning is None else confirmed & ~leaning
    flagged &= ~(sure & ~border & np.isfinite(surface) & ~(surface - z > config.confirmed_mm))
    lonely = valid & in_mesh & ~flagged & (fit.support < config.min_support) & (med - z > 2 * config.min_mm)
    # a fit that disagrees with the 3×3 median is not trusted for refilling: delete instead
    refill = flagged & (np.abs(fit.pred - med) <= np.maximum(thr, 2 * config.min_mm))
    # an untrusted fit's verdict needs a margin, or the 3×3 median's agreement (a fit extrapolated
    # past a silhouette is off by about its threshold)
    weak = flagged & ~refill & ~crease & (fit.pred - z <= config.untrusted_factor * thr) & ~(med - z > 0.0)
    if contrast is not None:
        # no reflectance edge in the image, where spikes are rare: a marginal verdict needs the median
        quiet = contrast < config.quiet_contrast
        weak |= (flagged & ~crease & quiet & (fit.pred - z <= config.quiet_factor * thr)
                 & ~(med - z > config.quiet_median_mm))
    weak &= ~lean
    flagged &= ~weak
    refill &= ~weak
    lonely |= flagged & ~refill
    flagged |= lonely
    new = pts.copy()
    new[lonely] = np.nan
    # a refilled sample moves along its own ray to the fitted depth
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(refill, fit.pred / np.where(valid, z, 1.0), 1.0)
    new = new * scale[..., None]
    # local noise σ for inverse-variance weighting downstream (smoothed so one neighbour does not
    # dominate), without the spikes' inflated fits
    noise = _window_mean(np.where(flagged, np.nan, fit.rms), 5)
    out = mesh_from_points(new, mesh_config, noise)
    return SpikeResult(mesh=out, removed=flagged, refilled=int(refill.sum()), deleted=int(lonely.sum()),
                       excluded=valid & ~flagged & (out.confidence == 0), doubtful=flagged & border & sure)


def doubtful_mesh(kept: RangeMesh, raw_points: F64, doubtful: BoolGrid, mesh_config: RangeMeshConfig) -> RangeMesh:
    """The surface the doubtful samples (`SpikeResult.doubtful`) would make: the kept mesh (scanner
    frame, mm) with them put back at ``raw_points`` (H, W, 3), only its triangles with a doubtful
    corner."""
    m = mesh_from_points(np.where(doubtful[..., None], raw_points, kept.points), mesh_config, kept.noise_mm)
    return replace(m, faces=m.faces[doubtful.ravel()[m.faces].any(axis=1)])


def recheck_beside(z: F64, removed: BoolGrid, noise_mm: F64, in_mesh: BoolGrid, config: SpikeConfig,
                   factor: float) -> BoolGrid:
    """(H, W) samples beside removed ones that are in front of a fit without any removed sample.

    A run of spikes hides itself: each one's 5×5 fit leans on its neighbours in the run, and the
    samples flagged late (crease line, image edge, median, another view) were still in the fits
    that judged their neighbours. Here the samples within the window of a removed one are refitted
    with every removed sample left out, and flagged when in front of that fit by more than
    ``factor`` thresholds (max(min_mm, k_sigma · σ), σ the larger of the view's median and the
    local noise ``noise_mm``). z: (H, W) depth (mm), NaN missing; in_mesh: samples that are surface.
    """
    valid = np.isfinite(z)
    win = 2 * config.radius_px + 1
    near = ndimage.binary_dilation(removed, np.ones((win, win), dtype=bool)) & valid & ~removed & in_mesh
    if not near.any():
        return near
    known = np.isfinite(noise_mm)
    sigma = float(np.median(noise_mm[known])) if known.any() else 0.15
    fit = local_fit(z, valid & ~removed, config, sigma, only=near)
    thr = np.maximum(config.min_mm, config.k_sigma * np.fmax(sigma, np.nan_to_num(noise_mm, nan=0.0)))
    with np.errstate(invalid="ignore"):
        return near & (fit.support >= config.min_support) & (fit.pred - z > factor * thr)
