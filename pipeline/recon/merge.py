"""Stage 4: merging the registered views into one surface by confidence-weighted fusion on a
spherical height field.

Every view's mesh is resampled onto one grid of directions (azimuth φ, elevation ψ) seen from a
centre inside the head; the fused radius of a cell is the confidence-weighted mean of the views that
see it. Because the result is one radius per direction it cannot have doubled layers, and because
the weights fall to zero at every view's border (distance to a missing sample) and at grazing
incidence, the views blend with no step or crack at the seams. The resampling uses the shared
renderer (pipeline.render) with the grid as a pinhole image: pixel ↔ (φ, ψ), depth ↔ radius.

The renderer interpolates each view linearly between its samples (≈ 2 mm apart), which cuts
every curved feature short by the chord's sag. So each cell's radius is then moved onto a local
quadric of that view's depth image instead (``resample="quadric"``): a 3×3 fit (nearly
interpolating, for lip, lid and nostril rims) blended into a 5×5 fit (which also averages the
noise) wherever the 5×5 fit's residual shows the window is smooth. Cells whose summed confidence
stays low (every view grazing or at its border) are left to the hole filling (stage 5), which
holds them softly to their fused radius (``SphereGrid.weak_radius``); so are the spike stage's
doubtful samples, resampled apart where no view measured a cell (``SphereGrid.doubtful_radius``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.geometry import Intrinsics, apply, invert
from pipeline.recon.compiled import Kernels
from pipeline.recon.rangemesh import RangeMesh, inverse_variance
from pipeline.render import Renderer

kernels = Kernels(__name__, __file__)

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
    resample: str = "quadric"  # "quadric" (local quadric of each view's depth) | "linear" (its triangles)
    fit_small_px: float = 0.5  # Gaussian σ (range px) of the 3×3 quadric fit
    fit_large_px: float = 1.2  # Gaussian σ (range px) of the 5×5 quadric fit
    smooth_lo: float = 1.5  # 5×5 fit used fully below this × the view's median 5×5 residual …
    smooth_hi: float = 2.5  # … and not above this (the 3×3 fit there)
    fit_max_range_mm: float = 16.0  # no fit over a window whose depths span more (a depth jump)
    fit_min_fraction: float = 0.6  # a fit needs at least this fraction of its window measured
    eval_partial: bool = True  # evaluate from the pixels that have a fit where not all four have one
    taper_cells: float = 2.0  # the correction fades in over this many cells from where it stops
    max_correction_mm: float = 1.0  # a quadric may move a cell's radius at most this far
    min_total_weight: float = 0.25  # cells with less summed confidence are left to the hole filling


@dataclass
class SphereGrid:
    """A radius per direction. Directions d(φ, ψ) = (cos ψ sin φ, sin ψ, cos ψ cos φ) in the model
    frame from ``centre``; column j ↔ φ = phi0 + j·step, row i ↔ ψ = psi0 − i·step (row 0 on top).

    radius: (H, W) mm, NaN where no data; weight: (H, W) summed confidence; filled: (H, W) cells
    whose radius was made by model editing rather than measured; weak_radius: (H, W) the fused
    radius of cells left out for too little confidence (NaN elsewhere), soft data for the filling;
    doubtful_radius / doubtful_weight: (H, W) mm / summed confidence of the views' doubtful samples
    (`spikes.SpikeResult.doubtful`) in cells with neither measured nor weak data (NaN / 0 elsewhere),
    soft data for the filling of interior holes only.
    """

    centre: F64
    phi0: float
    psi0: float
    step: float
    radius: F64
    weight: F64
    filled: NDArray[np.bool_]
    weak_radius: F64 | None = None
    doubtful_radius: F64 | None = None
    doubtful_weight: F64 | None = None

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
        """(H, W, 3) unit directions (read-only: shared by the grids of one frame)."""
        return _grid_directions(self.phi0, self.psi0, self.step, *self.shape)

    def points(self) -> F64:
        """(H, W, 3) model-frame points, NaN where no radius."""
        return self.centre + self.radius[..., None] * self.directions()


@functools.lru_cache(maxsize=2)
def _grid_directions(phi0: float, psi0: float, step: float, h: int, w: int) -> F64:
    """`SphereGrid.directions`, made once per grid frame (the merge's, edit's and mesh's grids share it)."""
    phi = phi0 + step * np.arange(w)
    psi = psi0 - step * np.arange(h)
    P, S = np.meshgrid(phi, psi)
    d = np.stack([np.cos(S) * np.sin(P), np.sin(S), np.cos(S) * np.cos(P)], axis=-1)
    d.flags.writeable = False
    return d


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
                      centre: F64, phi0: float, psi0: float, step: float, r_max: float,
                      sphere: tuple[F64, F64, F64] | None = None) -> tuple[F64, F64, NDArray[np.int32]]:
    """Resample a model-frame mesh onto the grid: radius, an interpolated per-vertex value in [0, 1]
    and the triangle id per cell (−1 where not covered). The outermost surface wins a cell.
    ``sphere``: the vertices' `to_sphere` about ``centre`` if already computed."""
    phi, psi, r = to_sphere(vertices, centre) if sphere is None else sphere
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


_MONOMIALS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))  # (p, q) of du^p dv^q


def fit_quadrics(z: F64, sigma_px: float, radius_px: int, max_range_mm: float, min_fraction: float = 1.0
                 ) -> tuple[F64, NDArray[np.bool_], F64]:
    """Weighted least-squares quadric z(du, dv) = c·(1, du, dv, du², du dv, dv²) of a depth image
    (H, W, mm, NaN missing) about every pixel, over its (2r+1)² window with Gaussian weights σ (px).

    Returns coefficients (H, W, 6) (mm, px), where a fit exists (the pixel measured, at least
    ``min_fraction`` of its window measured with the six coefficients well determined by those
    samples, and their depths spanning ≤ ``max_range_mm``), and the window's weighted residual
    RMS (mm). All sums are correlations of the image with fixed kernels (missing samples weigh
    zero), so the cost does not depend on the window. They are made over the measured samples'
    bounding box with a 2r margin of missing ones (the same numbers: every window reaching past it
    holds missing samples only, as the constant and reflected borders of the filters do)."""
    valid = np.isfinite(z)
    h, w = z.shape
    c = np.zeros(z.shape + (6,))
    ok = np.zeros(z.shape, dtype=bool)
    res = np.zeros(z.shape)
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if len(rows) == 0:
        return c, ok, res
    m = 2 * radius_px
    box = (slice(max(int(rows[0]) - m, 0), min(int(rows[-1]) + 1 + m, h)),
           slice(max(int(cols[0]) - m, 0), min(int(cols[-1]) + 1 + m, w)))
    c[box], ok[box], res[box] = _fit_quadrics_box(z[box], sigma_px, radius_px, max_range_mm, min_fraction)
    return c, ok, res


def _fit_quadrics_box(z: F64, sigma_px: float, radius_px: int, max_range_mm: float, min_fraction: float
                      ) -> tuple[F64, NDArray[np.bool_], F64]:
    """`fit_quadrics` over the whole of ``z``."""
    valid = np.isfinite(z)
    vf = valid.astype(np.float64)
    z0 = np.where(valid, z, 0.0)
    r = radius_px
    t = np.arange(-r, r + 1, dtype=np.float64)
    g1 = np.exp(-0.5 * t**2 / sigma_px**2)

    def rows(img: F64, p: int) -> F64:
        """Σ along each row of the window of g · du^p · img (the Gaussian kernel is separable)."""
        return np.asarray(ndimage.correlate1d(img, g1 * t**p, axis=1, mode="constant"))

    def cols(a: F64, q: int) -> F64:
        return np.asarray(ndimage.correlate1d(a, g1 * t**q, axis=0, mode="constant"))

    def corrs(img: F64, pqs: list[tuple[int, int]]) -> dict[tuple[int, int], F64]:
        """Σ over the window of g · du^p dv^q · img per (p, q), each row pass done once."""
        by_p = {p: rows(img, p) for p in sorted({p for p, _ in pqs})}
        return {(p, q): cols(by_p[p], q) for p, q in pqs}

    mom = corrs(vf, [(p, q) for p in range(5) for q in range(5 - p)])
    full = ndimage.minimum_filter(vf, size=2 * r + 1, mode="constant") > 0
    count = ndimage.uniform_filter(vf, size=2 * r + 1, mode="constant") * (2 * r + 1) ** 2
    ok = full | (valid & (count >= min_fraction * (2 * r + 1) ** 2 - 1e-6))
    span = (ndimage.maximum_filter(np.where(valid, z, -np.inf), size=2 * r + 1)
            - ndimage.minimum_filter(np.where(valid, z, np.inf), size=2 * r + 1))
    ok &= span <= max_range_mm
    # depths relative to the window's weighted mean, for a well-conditioned residual
    sz = corrs(z0, list(_MONOMIALS))
    s0 = sz[(0, 0)]
    zc = s0 / np.maximum(mom[(0, 0)], 1e-12)
    rhs = np.stack([sz[pq] - zc * mom[pq] for pq in _MONOMIALS], axis=-1)
    zz = cols(rows(z0 * z0, 0), 0) - 2.0 * zc * s0 + zc * zc * mom[(0, 0)]
    def normal_matrices(sel: NDArray[np.bool_]) -> F64:
        return np.stack([np.stack([mom[(pa + pb, qa + qb)][sel] for pb, qb in _MONOMIALS], -1)
                         for pa, qa in _MONOMIALS], -2)

    # a partly measured window (a view's border, a lip or lid rim) may leave a coefficient
    # undetermined (a whole row missing): no fit there
    part = ok & ~full
    A = normal_matrices(part)
    if len(A):
        ev = np.linalg.eigvalsh(A)
        bad = ev[:, 0] <= 1e-4 * ev[:, -1]
        ok.flat[np.flatnonzero(part)[bad]] = False
        part.flat[np.flatnonzero(part)[bad]] = False
        A = A[~bad]
    c = np.zeros(z.shape + (6,))
    c[part] = np.linalg.solve(A, rhs[part][..., None])[..., 0]
    # every fully measured window has the same (bit-identical) matrix: one copy, broadcast to the
    # batched solve, which still solves each pixel on its own (the same result as a stacked copy)
    inner = ok & full
    if inner.any():
        k = int(np.flatnonzero(inner)[0])
        A1 = np.array([[mom[(pa + pb, qa + qb)].flat[k] for pb, qb in _MONOMIALS] for pa, qa in _MONOMIALS])
        c[inner] = np.linalg.solve(np.broadcast_to(A1, (int(inner.sum()), 6, 6)), rhs[inner][..., None])[..., 0]
    res2 = np.zeros(z.shape)
    res2[ok] = zz[ok] - np.einsum("ni,ni->n", c[ok], rhs[ok])
    c[..., 0] += zc
    return c, ok, np.sqrt(np.maximum(res2, 0.0) / np.maximum(mom[(0, 0)], 1e-12))


def adaptive_quadrics(z: F64, config: MergeConfig) -> tuple[F64, NDArray[np.bool_]]:
    """Per-pixel quadric of a depth image: the 3×3 fit blended into the 5×5 fit where the 5×5
    window is smooth (residual within ``smooth_lo…smooth_hi`` × the image's median residual, which
    tracks the noise level); an edge-preserving denoise that keeps curvature (a 0.3 mm wrinkle)."""
    cs, oks, _ = fit_quadrics(z, config.fit_small_px, 1, config.fit_max_range_mm, config.fit_min_fraction)
    cl, okl, res = fit_quadrics(z, config.fit_large_px, 2, config.fit_max_range_mm, config.fit_min_fraction)
    if not okl.any():
        return cs, oks
    med = float(np.median(res[okl]))
    a = np.clip((config.smooth_hi * med - res) / ((config.smooth_hi - config.smooth_lo) * med + 1e-12), 0.0, 1.0)
    a = np.where(okl, a, 0.0)[..., None]
    return a * cl + (1.0 - a) * cs, oks | okl


def eval_quadrics(coef: F64, ok: NDArray[np.bool_], u: F64, v: F64, partial: bool = False
                  ) -> tuple[F64, NDArray[np.bool_]]:
    """Depth at continuous pixel coordinates (u, v): the four surrounding pixels' quadrics, each
    evaluated at (u, v), blended bilinearly (a partition of unity, so the result is continuous).
    Returns the depth and where all four fits exist; with ``partial``, where the pixels with a fit
    hold at least half the bilinear weight (their weights renormalised: next to a missing sample)."""
    depth, flag = _eval_quadrics(np.ascontiguousarray(coef, dtype=np.float64).reshape(-1, 6),
                                 np.ascontiguousarray(ok).ravel(), ok.shape[0], ok.shape[1],
                                 np.ascontiguousarray(u, dtype=np.float64), np.ascontiguousarray(v, dtype=np.float64),
                                 partial)
    return depth, flag


@kernels.export("Tuple((float64[::1], boolean[::1]))"
                "(float64[:, ::1], boolean[::1], int64, int64, float64[::1], float64[::1], boolean)")
def _eval_quadrics(coef: F64, ok: NDArray[np.bool_], h: int, w: int, u: F64, v: F64, partial: bool
                   ) -> tuple[F64, NDArray[np.bool_]]:
    """`eval_quadrics` on flat (H·W, 6) coefficients; corners in the order (0, 0), (0, 1), (1, 0),
    (1, 1) of (Δu, Δv) and each polynomial summed term by term left to right, as the NumPy form
    did (the same numbers, tests/test_recon_kernels.py)."""
    n = len(u)
    out = np.empty(n)
    flag = np.empty(n, dtype=np.bool_)
    for i in range(n):
        u0, v0 = int(np.floor(u[i])), int(np.floor(v[i]))
        acc, wsum, good = 0.0, 0.0, True
        for du0 in range(2):
            for dv0 in range(2):
                uu, vv = min(max(u0 + du0, 0), w - 1), min(max(v0 + dv0, 0), h - 1)
                x, y = u[i] - uu, v[i] - vv
                wgt = min(max(1.0 - abs(x), 0.0), 1.0) * min(max(1.0 - abs(y), 0.0), 1.0)
                at = vv * w + uu
                if partial and not ok[at]:
                    wgt = 0.0
                c = coef[at]
                acc += wgt * (c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * x * y + c[5] * y * y)
                wsum += wgt
                good &= ok[at]
        if partial:
            out[i] = acc / max(wsum, 1e-12)
            flag[i] = wsum >= 0.5
        else:
            out[i] = acc
            flag[i] = good
    return out, flag


def quadric_radius(mesh: RangeMesh, T_model_from_scanner: F64, radius: F64, tri: NDArray[np.int32],
                   centre: F64, phi0: float, psi0: float, step: float, config: MergeConfig,
                   sphere: tuple[F64, F64, F64] | None = None) -> F64:
    """Move each covered cell's radius (linear resampling of ``mesh``) onto the view's local quadric.

    The cell's direction gives barycentric coordinates in its triangle (in the (φ, ψ) domain), hence
    its range-pixel coordinates (u, v). The rasterised point (interpolated in (φ, ψ, r), not along
    the 3-D chord) has depth z in the scanner; the quadric's depth there differs by Δz along the
    scanner ray, a displacement D that moves the surface by n·D along its normal n and the cell's
    radius by n·D / (n·d) along the cell direction d (skipped where the surface is edge-on,
    |n·d| < 0.2, or no fit exists; faded in over ``taper_cells`` from there, so it adds no step).
    ``sphere``: `to_sphere` of the view's model-frame points (NaN → 0) about ``centre`` if already computed."""
    h, w = radius.shape
    H, W = mesh.points.shape[:2]
    pts = np.nan_to_num(mesh.points.reshape(-1, 3))
    R = T_model_from_scanner[:3, :3]
    phi, psi, _ = to_sphere(apply(T_model_from_scanner, pts), centre) if sphere is None else sphere
    cells = np.flatnonzero(tri.ravel() >= 0)
    f = mesh.faces[tri.ravel()[cells]]
    u, v, inside = _range_coordinates(np.ascontiguousarray(phi), np.ascontiguousarray(psi),
                                      np.ascontiguousarray(f, dtype=np.int64), cells, w, W, phi0, psi0, step)
    d = _grid_directions(phi0, psi0, step, h, w).reshape(-1, 3)[cells]
    p_s = apply(invert(T_model_from_scanner), centre + radius.ravel()[cells, None] * d)
    z_s = np.where(p_s[:, 2] > 0, p_s[:, 2], 1.0)
    coef, ok = adaptive_quadrics(mesh.points[..., 2], config)
    z_q, good = eval_quadrics(coef, ok, u, v, config.eval_partial)
    good &= inside
    D = (p_s / z_s[:, None] * np.where(good, z_q - z_s, 0.0)[:, None]) @ R.T
    near = np.rint(v).astype(np.int64).clip(0, H - 1) * W + np.rint(u).astype(np.int64).clip(0, W - 1)
    n = np.nan_to_num(mesh.normals.reshape(-1, 3)[near]) @ R.T
    nd = np.sum(n * d, 1)
    edge_on = np.abs(nd) < 0.2
    corr = np.where(edge_on, 0.0, np.sum(n * D, 1) / np.where(edge_on, 1.0, nd))
    # fade the correction in from every cell that has none (no fit, edge-on, not covered): no step
    has = np.zeros(h * w, dtype=bool)
    has[cells] = good & ~edge_on
    fade = np.clip(_distance_to_false(has.reshape(h, w)).ravel()[cells] / config.taper_cells, 0.0, 1.0)
    out = radius.copy()
    out.ravel()[cells] += fade * np.clip(corr, -config.max_correction_mm, config.max_correction_mm)
    return out


@kernels.export("Tuple((float64[::1], float64[::1], boolean[::1]))"
                "(float64[::1], float64[::1], int64[:, ::1], int64[::1], int64, int64, float64, float64, float64)")
def _range_coordinates(phi: F64, psi: F64, faces: NDArray[np.int64], cells: NDArray[np.int64], w: int, W: int,
                       phi0: float, psi0: float, step: float) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Per covered cell (flat index in a grid ``w`` wide) and its triangle (vertex indices into a range
    image ``W`` wide, with their directions φ, ψ rad): the barycentric coordinates of the cell's
    direction in the triangle, in the (φ, ψ) domain, hence its range-pixel coordinates (u, v); and
    whether all three coordinates lie in (−0.05, 1.05) (not so in a triangle degenerate in (φ, ψ): no
    correction there). The operations and their order are those of the NumPy form this replaced."""
    n = len(cells)
    u = np.empty(n)
    v = np.empty(n)
    inside = np.empty(n, dtype=np.bool_)
    for i in range(n):
        row, col = cells[i] // w, cells[i] % w
        P, S = phi0 + col * step, psi0 - row * step
        f0, f1, f2 = faces[i, 0], faces[i, 1], faces[i, 2]
        x1, y1 = phi[f1] - phi[f0], psi[f1] - psi[f0]
        x2, y2 = phi[f2] - phi[f0], psi[f2] - psi[f0]
        px, py = P - phi[f0], S - psi[f0]
        det = x1 * y2 - x2 * y1
        if not abs(det) > 1e-18:
            det = 1e-18
        b1, b2 = (px * y2 - x2 * py) / det, (x1 * py - px * y1) / det
        b0 = 1.0 - b1 - b2
        u[i] = b0 * (f0 % W) + b1 * (f1 % W) + b2 * (f2 % W)
        v[i] = b0 * (f0 // W) + b1 * (f1 // W) + b2 * (f2 // W)
        inside[i] = -0.05 < b0 < 1.05 and -0.05 < b1 < 1.05 and -0.05 < b2 < 1.05
    return u, v, inside


def _distance_to_false(mask: NDArray[np.bool_]) -> F64:
    """ndimage.distance_transform_edt of ``mask`` (cells), computed over its True cells' bounding box
    and a one-cell margin (all False, so every True cell's nearest False one lies within it)."""
    dist = np.zeros(mask.shape)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows):
        box = (slice(max(int(rows[0]) - 1, 0), int(rows[-1]) + 2), slice(max(int(cols[0]) - 1, 0), int(cols[-1]) + 2))
        dist[box] = ndimage.distance_transform_edt(mask[box])
    return dist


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


def _fuse(R: F64, W: F64, config: MergeConfig) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Per cell, the weighted mean radius (mm) of the views (stacked (V, H, W), weights 0 where a view
    has none) within ``outlier_mm`` of the most confident one: (radius, the views' weights in it,
    agreement with the most confident view)."""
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
    return fused, W, agree


def merge_views(meshes: dict[str, RangeMesh], poses: dict[str, F64], config: MergeConfig,
                doubtful: dict[str, RangeMesh] | None = None) -> MergeResult:
    """Stage 4. meshes in their scanner frames, poses model_from_scanner (4×4). Returns the fused grid.
    doubtful: per view, the triangles of its doubtful samples (`spikes.doubtful_mesh`), resampled
    linearly into the grid's doubtful data where no view measured a cell."""
    centre, phi0, psi0, step, h, w, r_max = grid_frame(meshes, poses, config)
    renderer = Renderer(w, h)
    doubtful_r, doubtful_w = [], []
    try:
        for v, m in (doubtful or {}).items():
            if len(m.faces):
                verts = apply(poses[v], np.nan_to_num(m.points.reshape(-1, 3)))
                rad, wt, tri = rasterize_on_grid(renderer, verts, m.faces, m.confidence.ravel(), centre,
                                                 phi0, psi0, step, r_max)
                ok = (tri >= 0) & (wt > config.min_weight)
                doubtful_r.append(np.where(ok, rad, np.nan))
                doubtful_w.append(np.where(ok, wt, 0.0))
        radii, weights = {}, {}
        for v, m in meshes.items():
            verts = apply(poses[v], np.nan_to_num(m.points.reshape(-1, 3)))
            # confidence × inverse noise variance, scaled into [0, 1] for the 8-bit colour channel
            wv = m.confidence * (inverse_variance(m.noise_mm) if config.noise_weighting else 1.0)
            wv = wv / max(float(np.max(wv)), 1e-12) if config.noise_weighting else wv
            sphere = to_sphere(verts, centre)
            rad, wt, tri = rasterize_on_grid(renderer, verts, m.faces, wv.ravel(), centre, phi0, psi0,
                                             step, r_max, sphere)
            if config.resample == "quadric":
                rad = quadric_radius(m, poses[v], rad, tri, centre, phi0, psi0, step, config, sphere)
            elif config.resample != "linear":
                raise ValueError(f"merge resample must be quadric or linear, got {config.resample!r}")
            ok = (tri >= 0) & (wt > config.min_weight)
            radii[v] = np.where(ok, rad, np.nan)
            weights[v] = np.where(ok, wt, 0.0)
    finally:
        renderer.release()
    R = np.stack(list(radii.values()))
    fused, W, agree = _fuse(R, np.stack(list(weights.values())), config)
    wsum = W.sum(0)
    if config.smooth_mm > 0:
        fused = smooth_radius(fused, wsum, config.smooth_mm / config.spacing_mm)
    weak = np.isfinite(fused) & (wsum < config.min_total_weight)
    weak_radius = np.where(weak, fused, np.nan)
    n_views = np.where(weak, 0, (W > 0).sum(0))
    d_radius, d_weight = None, None
    if doubtful_r:
        d_radius, Wd, _ = _fuse(np.stack(doubtful_r), np.stack(doubtful_w), config)
        d_radius = np.where(np.isfinite(fused), np.nan, d_radius)
        d_weight = np.where(np.isfinite(d_radius), Wd.sum(0), 0.0)
    fused = np.where(weak, np.nan, fused)
    grid = SphereGrid(centre=centre, phi0=phi0, psi0=psi0, step=step, radius=fused, weight=wsum,
                      filled=np.zeros(fused.shape, dtype=bool), weak_radius=weak_radius,
                      doubtful_radius=d_radius, doubtful_weight=d_weight)
    report = {"grid_shape": [h, w], "spacing_mm": config.spacing_mm, "step_deg": float(np.degrees(step)),
              "cells_measured": int(np.isfinite(fused).sum()),
              "cells_by_view_count": {str(k): int((n_views == k).sum()) for k in range(1, len(meshes) + 1)},
              "cells_rejected_as_outliers": int((~agree & np.isfinite(R)).sum()),
              "cells_below_min_weight": int(weak.sum()),
              "cells_with_doubtful_data": 0 if d_radius is None else int(np.isfinite(d_radius).sum()),
              "resample": config.resample}
    return MergeResult(grid=grid, per_view_radius=radii, per_view_weight=weights, report=report)


def grid_mesh(grid: SphereGrid, max_slope_deg: float = 85.0) -> tuple[F64, NDArray[np.int64], NDArray[np.int64]]:
    """Triangulate the valid cells: vertices (N, 3) model frame, faces (M, 3) CCW seen from outside,
    and the flat cell index of every vertex. Triangles steeper than ``max_slope_deg`` to the radial
    direction (a depth jump seen from the centre) are left out."""
    h, w = grid.shape
    P = grid.points().reshape(-1, 3)
    tris = grid_triangles(np.isfinite(grid.radius))
    tris = tris[triangle_cosines(P, tris, grid.centre) > np.cos(np.radians(max_slope_deg))]
    # the used cells in increasing order, as np.unique would give them (a mask is ~20× cheaper)
    mask = np.zeros(h * w, dtype=bool)
    mask[tris] = True
    used = np.flatnonzero(mask)
    remap = np.full(h * w, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return P[used], remap[tris], used.astype(np.int64)


def grid_triangles(valid: NDArray[np.bool_]) -> NDArray[np.int64]:
    """The grid's triangles (M, 3) of flat cell indices whose three cells are ``valid`` (H, W): per
    quad (a, b / c, d) first every (a, c, b), then every (b, c, d), each in row-major quad order —
    CCW seen from outside (row 0 on top, ψ high; columns grow with φ, towards +X)."""
    h, w = valid.shape
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    upper, lower = va & vc & vb, vb & vc & vd
    return np.concatenate([np.stack([a[upper], c[upper], b[upper]], -1),
                           np.stack([b[lower], c[lower], d[lower]], -1)])


def triangle_cosines(points: F64, tris: NDArray[np.int64], centre: F64) -> F64:
    """Cosine (M,) between each triangle's normal (points (N, 3) mm, tris (M, 3)) and the radial
    direction from ``centre`` (mm) through its centroid: 1 facing straight out, ≤ 0 facing the centre."""
    return _triangle_terms(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(tris, dtype=np.int64),
                           np.ascontiguousarray(centre, dtype=np.float64))[0]


def triangle_areas(points: F64, tris: NDArray[np.int64]) -> F64:
    """Area (M,) mm² of each triangle (points (N, 3) mm, tris (M, 3))."""
    return 0.5 * _triangle_terms(np.ascontiguousarray(points, dtype=np.float64),
                                 np.ascontiguousarray(tris, dtype=np.int64), np.zeros(3))[1]


@kernels.export("UniTuple(float64[::1], 2)(float64[:, ::1], int64[:, ::1], float64[::1])")
def _triangle_terms(points: F64, tris: NDArray[np.int64], centre: F64) -> tuple[F64, F64]:
    """Per triangle (a, b, c): n = (b − a) × (c − a); the cosine of n with the centroid's radial
    direction and |n|. The same operations in the same order as NumPy's cross, sum and norm (so
    the same numbers), without their (M, 3) temporaries."""
    m = tris.shape[0]
    cos = np.empty(m)
    nn = np.empty(m)
    for k in range(m):
        a, b, c = tris[k, 0], tris[k, 1], tris[k, 2]
        a0, a1, a2 = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1], points[b, 2] - points[a, 2]
        b0, b1, b2 = points[c, 0] - points[a, 0], points[c, 1] - points[a, 1], points[c, 2] - points[a, 2]
        n0 = a1 * b2 - a2 * b1
        n1 = a2 * b0 - a0 * b2
        n2 = a0 * b1 - a1 * b0
        r0 = (points[a, 0] + points[b, 0] + points[c, 0]) / 3.0 - centre[0]
        r1 = (points[a, 1] + points[b, 1] + points[c, 1]) / 3.0 - centre[1]
        r2 = (points[a, 2] + points[b, 2] + points[c, 2]) / 3.0 - centre[2]
        nn[k] = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        cos[k] = (n0 * r0 + n1 * r1 + n2 * r2) / (nn[k] * np.sqrt(r0 * r0 + r1 * r1 + r2 * r2) + 1e-300)
    return cos, nn
