"""Stage 1a: a view's scan combined with its re-scan (a second scan of the same pose).

The station scans every view twice (the second scan feeds its motion gate, and the session keeps
it). A spike is a random event of one scan (the peak detector pulled towards the scanner at a
reflectance or depth edge), so at a fixed pixel of a still subject a spike of the scan stands
1–4 mm in *front* of the re-scan's sample, while two good samples agree within the noise. On the
organized grid, pixel by pixel (d = re-scan − scan depth, mm along scanner +Z):

- d > T: the scan's sample is in front of the re-scan's, a spike; the re-scan's sample replaces it
  (``replaced``; counted with the spike stage's removals, and the re-scan's sample is judged by
  that stage like any other);
- d < −T: the re-scan's sample is the spike; the scan's sample stays;
- |d| ≤ T: the two agree; their mean halves the noise variance. Where d > ``lean_k_sigma`` · σ_d
  the scan's sample leans forward (``leaning``): the noise seldom reaches that far, and a small
  spike (0.7–1.2 mm on a noisy subject) lands there; the spike stage asks less of such a sample;
- a sample in one scan only stays as it is (only the scan's samples: the re-scan adds none).

The spike stage judges the scan with its spikes replaced, not the means: averaging a sample with a
repeated spike at its pixel, or a sample's neighbours, moves the evidence the spike tests were
made for (over subjects 101–110 judging the means removed 99.48 % of the spikes and 0.92 % of the
good samples, judging the scan 99.63 % and 0.86 %). It asks a larger margin of the samples both
scans agree on (``agreed``; `SpikeConfig.confirmed_mm`). The samples it keeps then take the mean
(``with_means``).

T = max(``min_mm``, ``k_sigma`` · σ_d), σ_d the robust spread (1.4826 · MAD) of d over the view.

A subject who moved between the two scans makes d systematic: a depth shift, a tilt, or a lateral
shift that shows as d following the surface's slope. d is fitted by least squares over the agreeing
samples as a + b·u + c·v + e·∂z/∂u + f·∂z/∂v (range pixels); when that fit's RMS exceeds
``max_motion_mm`` the re-scan is not used and the view goes on as a single scan.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.recon.rangemesh import RangeMeshConfig, mesh_from_points
from pipeline.recon.spikes import SpikeResult

F64 = NDArray[np.float64]
BoolGrid = NDArray[np.bool_]


@dataclass(frozen=True)
class RescanConfig:
    """Scan/re-scan combination (mm). enabled: use re-scans the session holds; min_mm, k_sigma: the
    disagreement threshold T = max(min_mm, k_sigma · σ_d); max_motion_mm: the largest RMS of the
    fitted systematic difference (subject motion) at which the re-scan is still used; min_common:
    samples both scans must have for the comparison; average: give the samples both scans agree on
    their mean; lean_k_sigma: an agreeing scan sample in front of the re-scan's by more than this
    many σ_d is ``leaning`` (`RescanResult`)."""

    enabled: bool = True
    min_mm: float = 0.45
    k_sigma: float = 4.5
    max_motion_mm: float = 0.08
    min_common: int = 500
    average: bool = True
    lean_k_sigma: float = 3.6


@dataclass
class RescanResult:
    """range_mm: (H, W) the scan's depth (mm along scanner +Z, NaN missing) with the re-scan's samples
    where the scan's were in front of them, the scan's own when the re-scan was not used; replaced:
    (H, W) those scan samples (spikes); agreed: (H, W) the samples both scans agree on (none when the
    re-scan was not used); leaning: (H, W) agreed samples of the scan in front of the re-scan's by
    more than ``lean_k_sigma`` σ_d (one pair of good samples in 1,450 over subjects 1–14 and
    101–140, and 86 of the 119 spikes of one scan the threshold let through); mean_mm: (H, W) the
    two scans' mean where they agree, NaN elsewhere and when not averaging; figures: what the report
    shows."""

    range_mm: F64
    replaced: BoolGrid
    agreed: BoolGrid
    leaning: BoolGrid
    mean_mm: F64
    figures: dict[str, Any] = field(default_factory=dict)


def systematic_difference_mm(d: F64, z: F64, use: BoolGrid) -> float:
    """RMS (mm) of the least-squares fit of d = a + b·u + c·v + e·∂z/∂u + f·∂z/∂v over ``use``.

    d, z: (H, W) mm; the depth gradient is taken in range pixels (central differences, NaN where a
    neighbour is missing). A still subject gives noise only, a fit RMS near zero."""
    gv, gu = (np.asarray(g, dtype=np.float64) for g in np.gradient(z))
    ok = use & np.isfinite(gu) & np.isfinite(gv)
    if ok.sum() < 6:
        return float("nan")
    v, u = np.nonzero(ok)
    h, w = z.shape
    A = np.stack([np.ones(len(u)), (u - w / 2) / w, (v - h / 2) / h, gu[ok], gv[ok]], axis=1)
    coef, *_ = np.linalg.lstsq(A, d[ok], rcond=None)
    return float(np.sqrt(np.mean((A @ coef) ** 2)))


def combine_rescan(range_mm: NDArray[np.floating], rescan_mm: NDArray[np.floating] | None,
                   config: RescanConfig) -> RescanResult:
    """Stage 1a. range_mm, rescan_mm: (H, W) depth along scanner +Z (mm), NaN missing, the same
    view's scan and re-scan (None: the view has no re-scan). Returns the depth the range mesh is
    made from and which scan samples the re-scan showed to be spikes."""
    z1 = np.asarray(range_mm, dtype=np.float64)

    def unused(why: str, figures: dict[str, Any] | None = None) -> RescanResult:
        none = np.zeros(z1.shape, dtype=bool)
        return RescanResult(z1.copy(), none, none.copy(), none.copy(), np.full(z1.shape, np.nan),
                            {**(figures or {}), "used": False, "why": why})

    if rescan_mm is None or not config.enabled:
        return unused("no re-scan" if rescan_mm is None else "re-scans disabled in the config")
    z2 = np.asarray(rescan_mm, dtype=np.float64)
    if z2.shape != z1.shape:
        return unused(f"re-scan is {z2.shape}, scan {z1.shape}")
    both = np.isfinite(z1) & np.isfinite(z2)
    if both.sum() < config.min_common:
        return unused(f"only {int(both.sum())} samples in common")
    d = np.where(both, z2 - z1, np.nan)
    sigma_d = 1.4826 * float(np.median(np.abs(d[both] - np.median(d[both]))))
    T = max(config.min_mm, config.k_sigma * sigma_d)
    with np.errstate(invalid="ignore"):
        agree = both & (np.abs(d) <= T)
        replaced = both & (d > T)
        leaning = agree & (d > config.lean_k_sigma * sigma_d)
    motion = systematic_difference_mm(d, z1, agree)
    figures: dict[str, Any] = {"threshold_mm": round(T, 4), "difference_sigma_mm": round(sigma_d, 4),
                               "systematic_mm": round(motion, 4), "common": int(both.sum())}
    if not motion <= config.max_motion_mm:
        return unused(f"the subject moved between the scans (systematic difference {motion:.2f} mm RMS)", figures)
    z = z1.copy()
    z[replaced] = z2[replaced]
    mean = np.full(z1.shape, np.nan)
    if config.average:
        mean[agree] = 0.5 * (z1[agree] + z2[agree])
    return RescanResult(z, replaced, agree, leaning, mean,
                        {**figures, "used": True, "replaced": int(replaced.sum()),
                         "averaged": int(agree.sum()) if config.average else 0,
                         "leaning": int(leaning.sum()), "rescan_spikes": int((both & (d < -T)).sum())})


def at_mean(points: F64, mean_mm: F64) -> F64:
    """Scanner-frame points (H, W, 3, mm) moved along their rays to the depth ``mean_mm`` (H, W, mm)
    where it is finite (the two scans' mean, ``RescanResult.mean_mm``)."""
    take = np.isfinite(mean_mm) & np.isfinite(points[..., 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(take, mean_mm / np.where(take, points[..., 2], 1.0), 1.0)
    return np.asarray(points * scale[..., None])


def with_means(spikes: SpikeResult, mean_mm: F64, mesh_config: RangeMeshConfig) -> SpikeResult:
    """The spike stage's result with every sample it kept and both scans agree on moved along its ray
    to the two scans' mean (``RescanResult.mean_mm``, mm) and the mesh rebuilt. Unchanged when there
    are no means.

    The noise estimate stays the single scan's: the free-space test's margin follows it and covers
    registration and resampling error too, and with it divided by √2 that test removed more good
    samples (subject 102: 37 → 59 removals in all)."""
    mesh = spikes.mesh
    mean_kept = np.where(spikes.removed, np.nan, mean_mm)
    if not (np.isfinite(mean_kept) & np.isfinite(mesh.points[..., 2])).any():
        return spikes
    out = mesh_from_points(at_mean(mesh.points, mean_kept), mesh_config, mesh.noise_mm)
    valid = np.isfinite(out.points[..., 2])
    return SpikeResult(mesh=out, removed=spikes.removed, refilled=spikes.refilled, deleted=spikes.deleted,
                       excluded=valid & ~spikes.removed & (out.confidence == 0), doubtful=spikes.doubtful)
