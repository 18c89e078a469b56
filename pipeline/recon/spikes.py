"""Stage 2: spike (protruding vertex) correction on a view's organized grid.

Each sample is compared with a leave-one-out quadratic surface fitted to its 5×5 neighbourhood
(neighbours across a depth jump excluded); samples further from it than a robust threshold are
deleted, and the one-sample holes they leave are closed with the fitted surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, mesh_from_points

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SpikeConfig:
    """radius_px: half-width of the fitting window; threshold: |residual| > max(min_mm, k_sigma · median local RMS);
    min_support: neighbours needed to fit (and to refill a deleted sample, else it stays missing)."""

    radius_px: int = 2
    min_mm: float = 0.8
    k_sigma: float = 6.0
    jump_mm: float = 6.0
    min_support: int = 7
    passes: int = 3


@dataclass
class SpikeResult:
    mesh: RangeMesh
    removed: NDArray[np.bool_]  # (H, W) samples judged spikes
    refilled: int
    deleted: int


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


def local_fit(z: F64, usable: NDArray[np.bool_], config: SpikeConfig) -> tuple[F64, F64, NDArray[np.int64]]:
    """Leave-one-out quadratic prediction of z at every sample, local residual RMS, and support count."""
    r = config.radius_px
    ref = _median3(np.where(usable, z, np.nan))
    h, w = z.shape
    ata = np.zeros((h, w, 6, 6))
    atb = np.zeros((h, w, 6))
    support = np.zeros((h, w), dtype=np.int64)
    zu = np.where(usable, z, np.nan)
    offsets = [(dv, du) for dv in range(-r, r + 1) for du in range(-r, r + 1) if (dv, du) != (0, 0)]
    shifted = {}
    for dv, du in offsets:
        zn = _shift(zu, dv, du)
        m = np.isfinite(zn) & (np.abs(zn - ref) < config.jump_mm)
        shifted[(dv, du)] = (zn, m)
        basis = np.array([1.0, du, dv, du * du, dv * dv, du * dv])
        mf = m.astype(np.float64)
        ata += mf[..., None, None] * np.outer(basis, basis)
        atb += (mf * np.nan_to_num(zn))[..., None] * basis
        support += m
    ata += np.eye(6) * 1e-6
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    ss = np.zeros((h, w))
    for (dv, du), (zn, m) in shifted.items():
        basis = np.array([1.0, du, dv, du * du, dv * dv, du * dv])
        ss += np.where(m, (np.nan_to_num(zn) - coef @ basis) ** 2, 0.0)
    dof = np.maximum(support - 6, 1)
    return coef[..., 0], np.sqrt(ss / dof), support


def remove_spikes(mesh: RangeMesh, mesh_config: RangeMeshConfig, config: SpikeConfig) -> SpikeResult:
    """Stage 2. Returns the corrected mesh and which samples were removed as spikes."""
    pts = mesh.points
    z = pts[..., 2]
    valid = np.isfinite(z)
    flagged = np.zeros_like(valid)
    pred = z
    support = np.zeros(z.shape, dtype=np.int64)
    for _ in range(config.passes):
        pred, rms, support = local_fit(z, valid & ~flagged, config)
        # a robust view-wide noise level: a local RMS is inflated by a neighbouring spike
        sigma = float(np.median(rms[valid & (support >= config.min_support)])) if valid.any() else 0.0
        thr = max(config.min_mm, config.k_sigma * sigma)
        flagged = valid & ((support < config.min_support) | (np.abs(z - pred) > thr))
        # isolated samples without enough support are not spikes, just sparse: keep them
        flagged &= support >= config.min_support
    refill = flagged & (support >= config.min_support)
    new = pts.copy()
    # a refilled sample moves along its own ray to the fitted depth
    scale = np.where(refill, pred / np.where(valid, z, 1.0), 1.0)
    new = new * scale[..., None]
    new[flagged & ~refill] = np.nan
    return SpikeResult(mesh=mesh_from_points(new, mesh_config), removed=flagged,
                       refilled=int(refill.sum()), deleted=int((flagged & ~refill).sum()))
