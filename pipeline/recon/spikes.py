"""Stage 2: spike (protruding vertex) correction on a view's organized grid.

Each sample is compared with a leave-one-out quadratic surface fitted to its 5×5 neighbourhood
(neighbours across a depth jump excluded); samples further from it than a robust threshold are
deleted, and the one-sample holes they leave are closed with the fitted surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, mesh_from_points

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SpikeConfig:
    """radius_px: half-width of the fitting window; threshold: |residual| > max(min_mm, k_sigma · median local RMS);
    min_support: neighbours needed to fit (and to refill a deleted sample, else it stays missing)."""

    radius_px: int = 2
    min_mm: float = 0.7
    k_sigma: float = 5.0
    jump_mm: float = 6.0
    min_support: int = 7
    passes: int = 2
    irls_iterations: int = 4
    neighbour_factor: float = 0.0
    start_scale_mm: float = 1e6
    low_confidence: float = 0.25
    low_confidence_factor: float = 1.0
    min_cos: float = 0.3
    cos_power: float = 0.5


@dataclass
class SpikeResult:
    mesh: RangeMesh
    removed: NDArray[np.bool_]  # (H, W) samples judged spikes
    refilled: int
    deleted: int
    excluded: NDArray[np.bool_]  # (H, W) other samples in no triangle of the output (not surface)


def _shift(a: F64, dv: int, du: int, fill: float = np.nan) -> F64:
    """out[v, u] = a[v + dv, u + du] (fill outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    vs, vd = slice(max(dv, 0), h + min(dv, 0)), slice(max(-dv, 0), h + min(-dv, 0))
    us, ud = slice(max(du, 0), w + min(du, 0)), slice(max(-du, 0), w + min(-du, 0))
    out[vd, ud] = a[vs, us]
    return out


def _median3(z: F64) -> F64:
    """Lower median of the valid samples of each 3×3 neighbourhood (NaN if none)."""
    st = np.stack([_shift(z, dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=-1)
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


def local_fit(z: F64, usable: NDArray[np.bool_], config: SpikeConfig, sigma_mm: float = 0.15,
              only: NDArray[np.bool_] | None = None) -> tuple[F64, F64, NDArray[np.int64], F64]:
    """Robust leave-one-out quadratic prediction of z at every finite sample, the local residual RMS
    of the inliers, and the inlier count.

    The fit is iteratively reweighted (Tukey biweight, scale ``sigma_mm``) so that neighbouring
    spikes — they come in clusters along edges — do not pull the surface towards themselves.
    """
    r = config.radius_px
    h, w = z.shape
    zu = np.where(usable, z, np.nan)
    pad = np.pad(zu, r, constant_values=np.nan)
    vv, uu = np.nonzero(np.isfinite(z) if only is None else np.isfinite(z) & only)
    offsets = [(dv, du) for dv in range(-r, r + 1) for du in range(-r, r + 1) if (dv, du) != (0, 0)]
    B = np.array([[1.0, du, dv, du * du, dv * dv, du * dv] for dv, du in offsets])  # (24, 6)
    BB = (B[:, :, None] * B[:, None, :]).reshape(len(B), 36)
    Zn = np.stack([pad[vv + r + dv, uu + r + du] for dv, du in offsets], axis=1)  # (N, 24)
    ref = _median_of(Zn)
    M = np.isfinite(Zn) & (np.abs(Zn - ref[:, None]) < config.jump_mm)
    Zn0 = np.where(M, Zn, 0.0)
    c = 4.685 * max(sigma_mm, 0.03)
    # start from the median, not a plain least-squares fit a spike cluster could drag
    W = np.where(M, np.clip(1.0 - ((Zn0 - ref[:, None]) / config.start_scale_mm) ** 2, 0.0, None) ** 2, 0.0)
    coef = np.zeros((len(vv), 6))
    for _ in range(config.irls_iterations):
        ata = (W @ BB).reshape(-1, 6, 6) + np.eye(6) * 1e-6
        atb = (W * Zn0) @ B
        coef = np.linalg.solve(ata, atb[..., None])[..., 0]
        res = np.where(M, Zn0 - coef @ B.T, 0.0)
        W = np.where(M, np.clip(1.0 - (res / c) ** 2, 0.0, None) ** 2, 0.0)
    inl = W > 0.05
    support = inl.sum(1)
    res = np.where(inl, Zn0 - coef @ B.T, 0.0)
    rms = np.sqrt((res**2).sum(1) / np.maximum(support - 6, 1))
    pred_g = np.full((h, w), np.nan)
    rms_g = np.full((h, w), np.nan)
    sup_g = np.zeros((h, w), dtype=np.int64)
    pred_g[vv, uu], rms_g[vv, uu], sup_g[vv, uu] = coef[:, 0], rms, support
    # nearest-neighbour consistency: the smallest misfit of an 8-neighbour to the sample's own plane
    near = [k for k, (dv, du) in enumerate(offsets) if abs(dv) <= 1 and abs(du) <= 1]
    pn = Zn[:, near] - z[vv, uu][:, None] - coef[:, 1:2] * B[near, 1] - coef[:, 2:3] * B[near, 2]
    nn = np.nanmin(np.where(np.isfinite(pn), np.abs(pn), np.inf), axis=1)
    nn_g = np.full((h, w), np.inf)
    nn_g[vv, uu] = nn
    return pred_g, rms_g, sup_g, nn_g


def remove_spikes(mesh: RangeMesh, mesh_config: RangeMeshConfig, config: SpikeConfig) -> SpikeResult:
    """Stage 2. Returns the corrected mesh and which samples were removed as spikes.

    A sample is a spike when it is further than the threshold from its robust local surface *and*
    from every one of its 8 neighbours (after the local slope): a real crease (lip slit, eyelid)
    always has a neighbour along it that agrees, an isolated spike has none.
    """
    pts = mesh.points
    z = pts[..., 2]
    valid = np.isfinite(z)
    flagged = np.zeros_like(valid)
    sigma = 0.15
    in_mesh = mesh.confidence > 0
    ray = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    cos_inc = np.nan_to_num(np.abs(np.sum(mesh.normals * ray, axis=-1)), nan=1.0)
    pred, rms, support = z, np.full(z.shape, np.nan), np.zeros(z.shape, dtype=np.int64)
    nn = np.full(z.shape, np.inf)
    for k in range(config.passes):
        # later passes only revisit samples whose window held a flagged one
        near = None if k == 0 else ndimage.binary_dilation(flagged, np.ones((2 * config.radius_px + 1,) * 2))
        p_, r_, s_, n_ = local_fit(z, valid & ~flagged, config, sigma, near)
        if near is None:
            pred, rms, support, nn = p_, r_, s_, n_
        else:
            pred, rms = np.where(near, p_, pred), np.where(near, r_, rms)
            support, nn = np.where(near, s_, support), np.where(near, n_, nn)
        fit_ok = valid & (support >= config.min_support)
        # a robust view-wide noise level: a local RMS is inflated by a neighbouring spike
        sigma = float(np.median(rms[fit_ok])) if fit_ok.any() else 0.15
        # noisier places (grazing, dark) get a proportionally higher threshold: inlier RMS, 5×5 mean
        ok = np.isfinite(rms)
        with np.errstate(invalid="ignore", divide="ignore"):
            local = ndimage.uniform_filter(np.where(ok, rms, 0.0), 5) / ndimage.uniform_filter(ok * 1.0, 5)
        thr = np.maximum(config.min_mm, config.k_sigma * np.fmax(sigma, np.nan_to_num(local, posinf=0.0)))
        # next to holes and at grazing incidence the quadratic fit itself is least reliable
        thr = thr * np.where(mesh.confidence < config.low_confidence, config.low_confidence_factor, 1.0)
        # judged off the surface, not along the ray: a grazing ray's depth error is mostly along it
        thr = thr / np.maximum(cos_inc, config.min_cos) ** config.cos_power
        # samples in no triangle (silhouettes, islands of one) are not part of the surface: not judged
        flagged = fit_ok & in_mesh & (np.abs(z - pred) > thr) & (nn > config.neighbour_factor * thr)
    # too few neighbours for a surface fit (hole borders, silhouettes): judge against the 3×3 median
    # and delete rather than refill
    med = _median3(np.where(valid & ~flagged, z, np.nan))
    lonely = valid & in_mesh & ~flagged & (support < config.min_support) & (np.abs(z - med) > 2 * config.min_mm)
    # a fit that disagrees with the 3×3 median is not trusted for refilling: delete instead
    refill = flagged & (np.abs(pred - med) <= np.maximum(thr, 2 * config.min_mm))
    lonely |= flagged & ~refill
    flagged |= lonely
    new = pts.copy()
    new[lonely] = np.nan
    # a refilled sample moves along its own ray to the fitted depth
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(refill, pred / np.where(valid, z, 1.0), 1.0)
    new = new * scale[..., None]
    # local noise σ for inverse-variance weighting downstream; smoothed so one neighbour does not dominate
    ok = np.isfinite(rms) & ~flagged
    num = ndimage.uniform_filter(np.where(ok, rms, 0.0), 5)
    den = ndimage.uniform_filter(ok.astype(np.float64), 5)
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = np.where(den > 0, num / den, np.nan)
    out = mesh_from_points(new, mesh_config, noise)
    return SpikeResult(mesh=out, removed=flagged, refilled=int(refill.sum()), deleted=int(lonely.sum()),
                       excluded=valid & ~flagged & (out.confidence == 0))
