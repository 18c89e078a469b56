"""Stage 4: merging the registered views into one surface by confidence-weighted fusion on a
spherical height field.

Every view's mesh is resampled onto one grid of directions (azimuth φ, elevation ψ) seen from a
centre inside the head; the fused radius of a cell is the confidence-weighted mean of the views that
see it. Because the result is one radius per direction it cannot have doubled layers, and because
the weights fall to zero at every view's border (distance to a missing sample) and at grazing
incidence, the views blend with no step or crack at the seams. The resampling uses the shared
renderer (pipeline.render) with the grid as a pinhole image: pixel ↔ (φ, ψ), depth ↔ radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import Intrinsics, apply
from pipeline.recon.rangemesh import RangeMesh, inverse_variance
from pipeline.render import Renderer

F64 = NDArray[np.float64]

# the grid "camera" sits this far (mm) in front of the outermost radius; large → negligible warp
_Z0 = 1000.0


@dataclass(frozen=True)
class MergeConfig:
    """spacing_mm: grid step on the surface (at the median radius); centre_back_mm: how far behind the
    points' centroid (along model −Z) the centre of the directions lies; outlier_mm: a view further
    than this from the best-confidence view in a cell is left out there; margin_cells: empty border;
    blend: how overlapping views combine — the alternatives exist to measure the choice
    (docs/reconstruction.md)."""

    spacing_mm: float = 1.0
    centre_back_mm: float = 90.0
    outlier_mm: float = 1.0
    min_weight: float = 1e-3
    margin_cells: int = 4
    smooth_mm: float = 0.0
    noise_weighting: bool = False  # measured: slightly worse (the local RMS also holds curvature misfit)
    blend: str = "weighted"  # "weighted" (default) | "uniform" (no feathering) | "best" (one view per cell)


@dataclass
class SphereGrid:
    """A radius per direction. Directions d(φ, ψ) = (cos ψ sin φ, sin ψ, cos ψ cos φ) in the model
    frame from ``centre``; column j ↔ φ = phi0 + j·step, row i ↔ ψ = psi0 − i·step (row 0 on top).

    radius: (H, W) mm, NaN where no data; weight: (H, W) summed confidence; filled: (H, W) cells
    whose radius was made by model editing rather than measured.
    """

    centre: F64
    phi0: float
    psi0: float
    step: float
    radius: F64
    weight: F64
    filled: NDArray[np.bool_]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.radius.shape[0]), int(self.radius.shape[1]))

    def angles(self) -> tuple[F64, F64]:
        h, w = self.shape
        phi = self.phi0 + self.step * np.arange(w)
        psi = self.psi0 - self.step * np.arange(h)
        P, S = np.meshgrid(phi, psi)
        return P, S

    def directions(self) -> F64:
        P, S = self.angles()
        return np.stack([np.cos(S) * np.sin(P), np.sin(S), np.cos(S) * np.cos(P)], axis=-1)

    def points(self) -> F64:
        """(H, W, 3) model-frame points, NaN where no radius."""
        return self.centre + self.radius[..., None] * self.directions()


def to_sphere(points: F64, centre: F64) -> tuple[F64, F64, F64]:
    """Model-frame points (N, 3) → (φ, ψ, r) about ``centre`` (radians, mm)."""
    d = points - centre
    r = np.linalg.norm(d, axis=1)
    phi = np.arctan2(d[:, 0], d[:, 2])
    psi = np.arcsin(np.clip(d[:, 1] / np.maximum(r, 1e-12), -1.0, 1.0))
    return phi, psi, r


def grid_camera(grid_phi0: float, grid_psi0: float, step: float) -> Intrinsics:
    """Pinhole intrinsics that map (x_n, y_n) = (φ, −ψ) to the grid's pixel (column, row)."""
    return Intrinsics(1.0 / step, 1.0 / step, -grid_phi0 / step, grid_psi0 / step)


def rasterize_on_grid(renderer: Renderer, vertices: F64, faces: NDArray[np.int64], values: F64,
                      centre: F64, phi0: float, psi0: float, step: float, r_max: float
                      ) -> tuple[F64, F64, NDArray[np.int32]]:
    """Resample a model-frame mesh onto the grid: radius, an interpolated per-vertex value in [0, 1]
    and the triangle id per cell (−1 where not covered). The outermost surface wins a cell."""
    phi, psi, r = to_sphere(vertices, centre)
    z = _Z0 + (r_max - r)
    warped = np.stack([phi * z, -psi * z, z], axis=1)
    K = grid_camera(phi0, psi0, step)
    col = np.repeat(np.clip(values, 0.0, 1.0)[:, None], 3, axis=1)
    # unlit: the renderer's normals are not used, so none are computed
    res = renderer.render(warped, faces, K, colors=col, normals=np.zeros_like(warped),
                          outputs=("depth", "tri_id", "albedo"),
                          near_mm=_Z0 * 0.5, far_mm=_Z0 + 4 * r_max)
    assert res.depth_mm is not None and res.tri_id is not None and res.albedo is not None
    radius = r_max + _Z0 - res.depth_mm.astype(np.float64)
    val = res.albedo[..., 0].astype(np.float64) / 255.0
    return radius, np.where(res.tri_id >= 0, val, 0.0), res.tri_id


def grid_frame(meshes: dict[str, RangeMesh], poses: dict[str, F64], config: MergeConfig
               ) -> tuple[F64, float, float, float, int, int, float]:
    """Centre, grid origin, angular step and size covering all views' points."""
    pts = np.concatenate([apply(poses[v], m.points[m.confidence > 0]) for v, m in meshes.items()])
    centroid = pts.mean(0)
    centre = centroid - np.array([0.0, 0.0, config.centre_back_mm])
    phi, psi, r = to_sphere(pts, centre)
    r_med = float(np.median(r))
    step = config.spacing_mm / r_med
    m = config.margin_cells * step
    phi0, phi1 = float(phi.min()) - m, float(phi.max()) + m
    psi1, psi0 = float(psi.min()) - m, float(psi.max()) + m
    w = int(np.ceil((phi1 - phi0) / step)) + 1
    h = int(np.ceil((psi0 - psi1) / step)) + 1
    return centre, phi0, psi0, step, h, w, float(r.max()) + 50.0


def smooth_radius(radius: F64, weight: F64, sigma_cells: float) -> F64:
    """Weight-normalised Gaussian smoothing of the fused radius over measured cells only."""
    ok = np.isfinite(radius) & (weight > 0)
    w = np.where(ok, weight, 0.0)
    num = ndimage.gaussian_filter(np.where(ok, radius, 0.0) * w, sigma_cells, truncate=2.5)
    den = ndimage.gaussian_filter(w, sigma_cells, truncate=2.5)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok & (den > 0), num / den, np.nan)


@dataclass
class MergeResult:
    grid: SphereGrid
    per_view_radius: dict[str, F64]
    per_view_weight: dict[str, F64]
    report: dict[str, object]


def merge_views(meshes: dict[str, RangeMesh], poses: dict[str, F64], config: MergeConfig) -> MergeResult:
    """Stage 4. meshes in their scanner frames, poses model_from_scanner (4×4). Returns the fused grid."""
    centre, phi0, psi0, step, h, w, r_max = grid_frame(meshes, poses, config)
    renderer = Renderer(w, h)
    try:
        radii, weights = {}, {}
        for v, m in meshes.items():
            verts = apply(poses[v], np.nan_to_num(m.points.reshape(-1, 3)))
            # confidence × inverse noise variance, scaled into [0, 1] for the 8-bit colour channel
            wv = m.confidence * (inverse_variance(m.noise_mm) if config.noise_weighting else 1.0)
            wv = wv / max(float(np.max(wv)), 1e-12) if config.noise_weighting else wv
            rad, wt, tri = rasterize_on_grid(renderer, verts, m.faces, wv.ravel(), centre, phi0, psi0,
                                             step, r_max)
            ok = (tri >= 0) & (wt > config.min_weight)
            radii[v] = np.where(ok, rad, np.nan)
            weights[v] = np.where(ok, wt, 0.0)
    finally:
        renderer.release()
    R = np.stack(list(radii.values()))
    W = np.stack(list(weights.values()))
    best = np.take_along_axis(R, np.argmax(W, axis=0)[None], 0)[0]
    agree = np.abs(R - best) <= config.outlier_mm
    W = np.where(agree & np.isfinite(R), W, 0.0)
    if config.blend == "uniform":
        W = (W > 0).astype(np.float64)
    elif config.blend == "best":
        W = np.where(np.arange(len(W))[:, None, None] == np.argmax(W, axis=0)[None], W, 0.0)
    elif config.blend != "weighted":
        raise ValueError(f"merge blend must be weighted, uniform or best, got {config.blend!r}")
    wsum = W.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fused = np.where(wsum > 0, np.nansum(np.where(W > 0, R, 0.0) * W, axis=0) / wsum, np.nan)
    if config.smooth_mm > 0:
        fused = smooth_radius(fused, wsum, config.smooth_mm / config.spacing_mm)
    n_views = (W > 0).sum(0)
    grid = SphereGrid(centre=centre, phi0=phi0, psi0=psi0, step=step, radius=fused, weight=wsum,
                      filled=np.zeros(fused.shape, dtype=bool))
    report = {"grid_shape": [h, w], "spacing_mm": config.spacing_mm, "step_deg": float(np.degrees(step)),
              "cells_measured": int(np.isfinite(fused).sum()),
              "cells_by_view_count": {str(k): int((n_views == k).sum()) for k in range(1, len(meshes) + 1)},
              "cells_rejected_as_outliers": int((~agree & np.isfinite(R)).sum())}
    return MergeResult(grid=grid, per_view_radius=radii, per_view_weight=weights, report=report)


def grid_mesh(grid: SphereGrid, max_slope_deg: float = 85.0) -> tuple[F64, NDArray[np.int64], NDArray[np.int64]]:
    """Triangulate the valid cells: vertices (N, 3) model frame, faces (M, 3) CCW seen from outside,
    and the flat cell index of every vertex. Triangles steeper than ``max_slope_deg`` to the radial
    direction (a depth jump seen from the centre) are left out."""
    h, w = grid.shape
    P = grid.points().reshape(-1, 3)
    valid = np.isfinite(grid.radius).ravel()
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    # row 0 on top (ψ high), columns grow with φ (towards +X seen from outside): (a, c, b) is CCW from outside
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    tris = tris[np.all(valid[tris], axis=1)]
    pa, pb, pc = P[tris[:, 0]], P[tris[:, 1]], P[tris[:, 2]]
    n = np.cross(pb - pa, pc - pa)
    radial = (pa + pb + pc) / 3.0 - grid.centre
    cosang = np.sum(n * radial, 1) / (np.linalg.norm(n, axis=1) * np.linalg.norm(radial, axis=1) + 1e-300)
    tris = tris[cosang > np.cos(np.radians(max_slope_deg))]
    used = np.unique(tris)
    remap = np.full(h * w, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return P[used], remap[tris], used.astype(np.int64)
