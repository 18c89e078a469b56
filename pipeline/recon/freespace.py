"""Cross-view spike test after registration (stage 3b): free-space violations.

A stripe scanner's spike is a sample pulled towards its own scanner, off the surface into the air
in front of it. Another view that sees the same place looked through that air: along its own ray,
it measured the surface *behind* the spike. So a sample of view A is a spike when, carried into
view B by the registered poses, it lies in front of B's surface along B's ray by more than
max(``min_mm``, ``k_sigma`` · σ) measured across the surface (σ: both samples' measured depth
noise projected on the normal, as in the ICP weights). The test is one-sided: a sample behind B's
surface is occluded in B or B's own spike is in front of it, and is never flagged. Only where B
measured the surface (its local quadratics at all four corners, seen at most ``max_incidence_deg``
obliquely) is it applied, and only to A's samples next to an edge (a missing sample or a depth
step, `spikes.edge_samples`), where the spikes are. B's quadratics are the ICP's (from at least
12 of the 5×5 neighbours); where B has too few for those, next to its own holes and silhouettes,
the spike stage's robust fit from fewer neighbours stands in (`target_quadrics`).

Flagged samples are deleted (``refill``: moved along their own ray onto the robust quadratic of
their neighbours instead). Two more uses of the registered views: the samples beside any removal
are judged again with every removed sample left out of their fits (`spikes.recheck_beside`: a run
of spikes hides itself in the fits that judge it), and a removal or rechecked sample that the view
seeing it most nearly head-on measured as surface, within its noise, is kept or put back as
measured (`confirmed_samples`: the spike stage's false alarms sit at creases, ridges and
silhouettes that a view 45° away often sees on a smooth part).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import Intrinsics, apply, invert, project_points
from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, mesh_from_points
from pipeline.recon.register import IcpView, RegistrationConfig, prepare_icp_view, sample_grid, sample_quadrics
from pipeline.recon.spikes import SpikeConfig, edge_samples, local_fit, recheck_beside

F64 = NDArray[np.float64]
BoolGrid = NDArray[np.bool_]


@dataclass(frozen=True)
class FreeSpaceConfig:
    """enabled: run the test; k_sigma, min_mm: a sample is a spike when it is in front of another
    view's surface by more than max(min_mm, k_sigma · σ) (mm, across the surface);
    max_incidence_deg: the other view's surface must be seen at most this obliquely there;
    target_variance: variance of the other view's fitted surface relative to one sample's;
    edges_only: test only samples next to a missing sample or a depth step (`spikes.edge_samples`):
    elsewhere the test found 2 spikes for 73 good samples over seven simulated subjects;
    fallback_support: where the other view has no ICP quadric, its robust 5×5 quadric from at least
    this many neighbours is its surface (0: no fallback, such places are not tested);
    fallback_variance: that fit's variance relative to one sample's (as ``target_variance``);
    confirm, confirm_band, confirm_spike_mm, confirm_separation: put back the spike stage's
    removals that the view seeing them most nearly head-on measured as surface: between
    ``confirm_band[0]`` σ behind and ``confirm_band[1]`` σ in front of it, asked only of views for
    which a spike of ``confirm_spike_mm`` along the sample's own ray would lie more than
    ``confirm_band[1] + confirm_separation`` σ in front (`confirmed_samples`);
    recheck_factor: the samples beside a removal are spikes when in front of a fit without any
    removed sample by this many spike-stage thresholds (`spikes.recheck_beside`; 0: off);
    refill: move flagged samples onto their neighbours' fit instead of deleting them (deleting is
    better here: the samples this stage finds sit where the local fit does not follow the surface,
    and the merge bridges a missing sample better than a refill that smooths the crease; over
    seven simulated subjects merged-face p99 0.229-0.294 against 0.242-0.298 mm refilled)."""

    enabled: bool = True
    k_sigma: float = 2.5
    min_mm: float = 0.3
    max_incidence_deg: float = 70.0
    target_variance: float = 0.2
    edges_only: bool = True
    fallback_support: int = 7
    fallback_variance: float = 1.0
    confirm: bool = True
    confirm_band: tuple[float, float] = (2.0, 1.0)
    confirm_spike_mm: float = 1.0
    confirm_separation: float = 3.0
    recheck_factor: float = 2.0
    refill: bool = False


@dataclass
class FreeSpaceResult:
    meshes: dict[str, RangeMesh]
    removed: dict[str, BoolGrid]  # (H, W) per view: samples found in another view's free space
    refilled: dict[str, int]
    excluded: dict[str, BoolGrid]  # (H, W) samples left in no triangle by the deletions
    restored: dict[str, BoolGrid]  # (H, W) spike-stage removals confirmed by another view, put back
    report: dict[str, object] = field(default_factory=dict)


def target_quadrics(view: IcpView, min_support: int, spikes: SpikeConfig | None = None
                    ) -> tuple[F64 | None, BoolGrid]:
    """(H, W, 6) local quadratics of a view's surface (`spikes.LocalFit.coef`, range pixels about each
    sample): the ICP's, and where it has none (too few neighbours: beside the view's holes and
    silhouettes, where other views' spikes are looked for) the robust fit of the samples there with
    at least ``min_support`` inliers (fitted with ``spikes``, the session's spike settings); and
    (H, W) which are those fallback fits. None if the view has no quadrics (ICP on raw samples)."""
    none = np.zeros(view.usable.shape, dtype=bool)
    if view.quadric is None or min_support <= 0:
        return view.quadric, none
    z = view.points[..., 2]
    valid = np.isfinite(z) & (view.confidence > 0)
    need = valid & ~np.isfinite(view.quadric[..., 0])
    if not need.any():
        return view.quadric, none
    fit = local_fit(np.where(valid, z, np.nan), valid, spikes or SpikeConfig(), float(np.median(view.sigma_mm[valid])),
                    only=need, include_centre=True)
    assert fit.coef is not None
    ok = need & (fit.support >= min_support)
    out = view.quadric.copy()
    out[ok] = fit.coef[ok]
    return out, ok


def _cross_view(a: str, pa: F64, sa: F64, views: dict[str, IcpView], targets: dict[str, tuple[F64 | None, BoolGrid]],
                T_model_from_scanner: dict[str, F64], K: Intrinsics, config: FreeSpaceConfig
                ) -> list[tuple[F64, F64, F64, F64, BoolGrid]]:
    """Points ``pa`` (N, 3) of view ``a`` (its scanner frame, mm; depth noise ``sa``, mm) against
    each other view B's surface: per B, (how far each point lies in front of B's surface along B's
    ray, measured across the surface (mm); that difference's σ (mm); the cosine of B's incidence
    there; whether B measured the surface there at most ``max_incidence_deg`` obliquely)."""
    cos_min = np.cos(np.radians(config.max_incidence_deg))
    pm = apply(T_model_from_scanner[a], pa)
    out = []
    for b, vb in views.items():
        qb, fallback = targets[b]
        if b == a or qb is None:
            continue
        Tb = T_model_from_scanner[b]
        pb = apply(invert(Tb), pm)
        front = pb[:, 2] > 1.0  # in front of B's scanner (only such points project into its image)
        pb[~front] = [0.0, 0.0, 1.0]
        uv = project_points(pb, K)
        q, ok = sample_quadrics(qb, uv, K)
        nb, ok_n = sample_grid(vb.normals, uv)
        sb, _ = sample_grid(np.stack([vb.sigma_mm, fallback.astype(np.float64)], axis=-1), uv)
        ok &= ok_n
        nb = nb / np.maximum(np.linalg.norm(nb, axis=1, keepdims=True), 1e-12)
        ray_b = pb / pb[:, 2:3]  # (x_n, y_n, 1) of B's ray through the sample
        gb = np.abs(np.sum(nb * ray_b, axis=1))
        # A's depth noise across the surface, in B's frame
        ray_a = ((pa / pa[:, 2:3]) @ T_model_from_scanner[a][:3, :3].T) @ Tb[:3, :3]
        ga = np.abs(np.sum(nb * ray_a, axis=1))
        cos_b = gb / np.linalg.norm(ray_b, axis=1)
        seen = ok & front & (cos_b > cos_min)
        # along B's ray, depth in front of B's surface; across the surface: × |n·ray| (ray z = 1)
        ahead = (q[:, 2] - pb[:, 2]) * gb
        # a fallback fit from few samples carries more of one sample's noise than a full one
        var_b = config.target_variance + (config.fallback_variance - config.target_variance) * sb[:, 1]
        sigma = np.sqrt((sa * ga) ** 2 + var_b * (sb[:, 0] * gb) ** 2)
        out.append((ahead, sigma, cos_b, ga / np.linalg.norm(ray_a, axis=1), seen))
    return out


def free_space_violations(meshes: dict[str, RangeMesh], T_model_from_scanner: dict[str, F64], K: Intrinsics,
                          config: FreeSpaceConfig, views: dict[str, IcpView] | None = None,
                          spikes: SpikeConfig | None = None) -> dict[str, BoolGrid]:
    """(H, W) per view: samples lying in front of another view's surface along that view's rays.
    ``views``: the meshes prepared as for ICP (`register.prepare_icp_view`), if at hand; ``spikes``:
    the session's spike settings (edge test and fallback fits; None: the defaults)."""
    spikes = spikes or SpikeConfig()
    if views is None:
        views = {v: prepare_icp_view(m, RegistrationConfig()) for v, m in meshes.items()}
    targets = {v: target_quadrics(vb, config.fallback_support, spikes) for v, vb in views.items()}
    out: dict[str, BoolGrid] = {}
    for a, va in views.items():
        cand = va.usable
        if config.edges_only:
            cand = cand & edge_samples(va.points[..., 2], spikes.edge_jump_mm)
        flag = np.zeros(int(cand.sum()), dtype=bool)
        for ahead, sigma, _, _, seen in _cross_view(a, va.points[cand], va.sigma_mm[cand], views, targets,
                                                 T_model_from_scanner, K, config):
            flag |= seen & (ahead > np.maximum(config.min_mm, config.k_sigma * sigma))
        grid = np.zeros(cand.shape, dtype=bool)
        grid[cand] = flag
        out[a] = grid
    return out


def confirmed_samples(raw: dict[str, RangeMesh], removed: dict[str, BoolGrid], T_model_from_scanner: dict[str, F64],
                      K: Intrinsics, config: FreeSpaceConfig, views: dict[str, IcpView],
                      spikes: SpikeConfig | None = None) -> dict[str, BoolGrid]:
    """(H, W) per view: samples the spike stage removed that another view confirms as surface.

    raw: the views as measured (before the spike stage); removed: the spike stage's removals;
    views: the spike-corrected views prepared as for ICP. A removed sample, at its measured place,
    is confirmed when the view that sees that place most nearly head-on (within
    ``max_incidence_deg``) measured its surface within ``confirm_band`` (σ units, behind, in front)
    of it: a spike lies 1–4 mm along its own ray in front of the surface, which a view 45° away
    sees 0.7–2.8 mm across it. The spike stage's false alarms sit where its local surface cannot
    follow the shape (creases, ridges, silhouettes), which another view often sees on a smooth part.
    """
    targets = {v: target_quadrics(vb, config.fallback_support, spikes) for v, vb in views.items()}
    behind, front = config.confirm_band
    out: dict[str, BoolGrid] = {}
    for a, m in raw.items():
        cand = removed[a] & np.isfinite(m.points[..., 2])
        noise = views[a].sigma_mm
        sa = noise[cand]
        sa = np.where(np.isfinite(sa) & (sa > 0), sa, float(np.median(noise[views[a].usable])))
        n = int(cand.sum())
        best_cos, best_score = np.zeros(n), np.full(n, np.nan)
        for ahead, sigma, cos_b, cos_a, seen in _cross_view(a, m.points[cand], sa, views, targets,
                                                            T_model_from_scanner, K, config):
            sig = np.maximum(sigma, 1e-6)
            # only where a spike would stand out: its smallest offset along A's ray, across the surface
            telling = config.confirm_spike_mm * cos_a / sig > front + config.confirm_separation
            better = seen & telling & (cos_b > best_cos)
            best_cos = np.where(better, cos_b, best_cos)
            best_score = np.where(better, ahead / sig, best_score)
        with np.errstate(invalid="ignore"):
            ok = (best_score > -behind) & (best_score < front)
        grid = np.zeros(cand.shape, dtype=bool)
        grid[cand] = ok
        out[a] = grid
    return out


def remove_free_space_spikes(meshes: dict[str, RangeMesh], T_model_from_scanner: dict[str, F64], K: Intrinsics,
                             mesh_config: RangeMeshConfig, config: FreeSpaceConfig,
                             views: dict[str, IcpView] | None = None, raw: dict[str, RangeMesh] | None = None,
                             spike_removed: dict[str, BoolGrid] | None = None,
                             spikes: SpikeConfig | None = None) -> FreeSpaceResult:
    """Stage 3b: flag free-space violations with the registered poses and correct them (refill along
    the sample's ray onto its neighbours' quadratic, or delete). ``views`` as for
    `free_space_violations`. With ``spike_removed`` (the spike stage's removals) the samples beside
    any removal are judged again without the removed ones (`spikes.recheck_beside`, when
    ``config.recheck_factor`` > 0); with ``raw`` (the views before the spike stage) too, the
    removals and rechecked samples another view confirms as surface are kept or put back as
    measured (`confirmed_samples`, when ``config.confirm``), and ``excluded`` is then every present
    sample, not removed, in no triangle of the output. ``removed``: free-space violations and
    rechecked samples; ``restored``: the spike stage's removals put back. ``spikes``: the session's
    spike settings, for every fit and edge test here (None: the defaults)."""
    spike_cfg = spikes or SpikeConfig()
    if config.enabled:
        if views is None:
            views = {v: prepare_icp_view(m, RegistrationConfig()) for v, m in meshes.items()}
        flags = free_space_violations(meshes, T_model_from_scanner, K, config, views, spike_cfg)
    else:
        flags = {v: np.zeros(m.valid.shape, dtype=bool) for v, m in meshes.items()}
    rechecked = {v: np.zeros(m.valid.shape, dtype=bool) for v, m in meshes.items()}
    if config.enabled and spike_removed is not None and config.recheck_factor > 0:
        # the neighbours of every removal, judged again without any removed sample in their fits
        for v, m in meshes.items():
            rechecked[v] = recheck_beside(m.points[..., 2], spike_removed[v] | flags[v], m.noise_mm,
                                          m.confidence > 0, spike_cfg, config.recheck_factor) & ~flags[v]
    restore = config.enabled and config.confirm and raw is not None and spike_removed is not None
    if restore:
        assert raw is not None and spike_removed is not None and views is not None
        confirmed = confirmed_samples(raw, {v: spike_removed[v] | rechecked[v] for v in meshes}, T_model_from_scanner,
                                      K, config, views, spike_cfg)
        # a sample in front of some view's surface stays removed whatever another view says
        restored = {v: confirmed[v] & spike_removed[v] & ~flags[v] for v in meshes}
        rechecked = {v: rechecked[v] & ~confirmed[v] for v in meshes}
    else:
        restored = {v: np.zeros(m.valid.shape, dtype=bool) for v, m in meshes.items()}
    flags = {v: flags[v] | rechecked[v] for v in meshes}
    out: dict[str, RangeMesh] = {}
    refilled: dict[str, int] = {}
    excluded: dict[str, BoolGrid] = {}
    for v, m in meshes.items():
        f = flags[v]
        pts = m.points
        if restored[v].any():
            assert raw is not None
            pts = np.where(restored[v][..., None], raw[v].points, pts)
        z = pts[..., 2]
        valid = np.isfinite(z)
        if not f.any() and not restored[v].any():
            out[v], refilled[v], excluded[v] = m, 0, np.zeros_like(f)
            continue
        new = pts.copy()
        refill = np.zeros_like(f)
        if f.any() and config.refill:
            sigma = float(np.nanmedian(m.noise_mm)) if np.isfinite(m.noise_mm).any() else 0.15
            fit = local_fit(z, valid & ~f, spike_cfg, sigma, only=f)
            refill = f & (fit.support >= spike_cfg.min_support) & np.isfinite(fit.pred)
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(refill, fit.pred / np.where(valid, z, 1.0), 1.0)
            new = new * scale[..., None]
        new[f & ~refill] = np.nan
        out[v] = mesh_from_points(new, mesh_config, m.noise_mm)
        refilled[v] = int(refill.sum())
        if restore:
            assert raw is not None and spike_removed is not None
            gone = (spike_removed[v] & ~restored[v]) | f
            excluded[v] = np.isfinite(raw[v].points[..., 2]) & ~gone & (out[v].confidence == 0)
        else:
            # samples of the old mesh that the deletions left in no triangle
            excluded[v] = (m.confidence > 0) & ~f & np.isfinite(new[..., 2]) & (out[v].confidence == 0)
    report = {"enabled": config.enabled, **{v: {"removed": int(flags[v].sum()), "refilled": refilled[v],
                                                "deleted": int(flags[v].sum()) - refilled[v],
                                                "restored": int(restored[v].sum())} for v in meshes}}
    return FreeSpaceResult(meshes=out, removed=flags, refilled=refilled, excluded=excluded, restored=restored,
                           report=report)
