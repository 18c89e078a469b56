"""Stage 5: model editing (paper Fig. 5) on the fused spherical height field.

- small disconnected islands are removed;
- gaps between components are bridged (morphological closing of the covered cells);
- every hole not connected to the outside is filled by growing the mesh into it cell by cell
  (grid triangles in the (φ, ψ) domain, so no new triangle can overlap another there; each new
  triangle is also checked in 3-D to face outwards) and the new radii are faired by minimising the
  squared Laplacian (thin-plate energy) plus a weak membrane term (tension on the departure from
  the rim's quadric) with the measured ring around the hole held fixed, so a patch continues the
  surrounding curvature near its rim but does not carry the rim's slope (and its noise) far into a
  large hole. Cells the merge left out for too little confidence (``SphereGrid.weak_radius``) are
  unknowns of the patch too, but held to their fused radius by a data term weighted by their
  confidence: the patch follows weak evidence and smooths its noise. In small holes (what a rim
  hides) the spike stage's doubtful samples (``SphereGrid.doubtful_radius``) hold it the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from pipeline.recon.compiled import Kernels
from pipeline.recon.merge import SphereGrid, grid_triangles, triangle_areas, triangle_cosines

kernels = Kernels(__name__, __file__)

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class EditConfig:
    """min_island_mm2: components smaller than this area are removed; gap_mm: gaps up to about twice
    this wide are bridged; max_hole_mm2: larger holes are reported but still filled; fair_order:
    2 = thin plate Σ(Δr)², 3 = Σ|∇Δr|² (curvature continuous with the rim); tension_mm: length
    beyond which a patch relaxes to a membrane about its rim's quadric (0 = none);
    weak_data_weight: data-term weight per unit of summed confidence for weak cells inside a hole
    (0 = ignore them); occluding_slope / occluding_max_mm2: see below (0 = off)."""

    min_island_mm2: float = 150.0
    gap_mm: float = 2.5
    max_hole_mm2: float = 4000.0
    # order 3 against the thin plate (docs/reconstruction.md, 24 Dec): filled RMS lower on 40 of 42
    # subjects with re-scans (36 of 42 with single scans), worst 0.436 -> 0.425 mm
    fair_order: int = 3
    # tension length ℓ (mm): energy Σ(Δr)² (Σ|∇Δr|² at order 3) + (h/ℓ)² Σ|∇(r − q)|² at grid
    # step h, q the hole's rim quadric. The thin plate alone keeps the rim's slope (and its noise)
    # across the whole hole (clamped to the neck's slope it dipped below the unobserved chin-neck
    # crease); the membrane term bends a patch back to the rim's quadric beyond about ℓ from it.
    # Measured on subjects 1-12 with the thin plate (docs/reconstruction.md): 1.8-5.8 mm about
    # equal, 0 (pure thin plate) worst; a pure membrane loses the curvature near the rim. With
    # order 3 (24 Dec, 42 subjects, one-off) 2.0 and 4.5 mm were both worse than 3
    tension_mm: float = 3.0
    # × summed confidence: how firmly a patch follows weak measurements. Measured on subjects 1-7
    # (docs/reconstruction.md): a firm hold (100, i.e. 10-25 per weak cell against the fairing's
    # O(10) terms) beats a loose one (3): weak cells are 0.17-0.19 mm RMS from the truth, the
    # thin plate far from the rim is not (it rounds off the chin-neck crease by up to 2.4 mm)
    weak_data_weight: float = 100.0
    weak_border: bool = True  # also fair the weak cells at the outer border (needs weak_data_weight > 0)
    # × summed confidence: how firmly a patch follows the views' doubtful samples (SphereGrid.
    # doubtful_radius: removed as spikes beside a missing sample, where the re-scan agreed) inside
    # interior holes of at most doubtful_max_mm2 (what a rim hides: the nostrils, the tragi; in a
    # larger hole, the chin's underside, the weak cells carry the patch); 0 = ignore them
    doubtful_data_weight: float = 100.0
    doubtful_max_mm2: float = 300.0
    # occluding rims: a measured rim cell whose radius falls into a small hole by more than this ×
    # the grid step (45°: the surface turns away from the centre) is the edge of what hides the
    # hole (a nostril's rim over its cavity), so the patch is not made to continue its falling slope
    # there; holes above occluding_max_mm2 (the chin's underside, seen too obliquely, not hidden)
    # keep every rim. Measured on subjects 1-12 (docs/reconstruction.md); 0 = off
    occluding_slope: float = 1.0
    occluding_max_mm2: float = 300.0


@dataclass
class EditResult:
    grid: SphereGrid
    report: dict[str, object]


def _disk(radius: int) -> NDArray[np.bool_]:
    y, x = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    return np.asarray(x * x + y * y <= radius * radius)


def _edge_differences(unknown: NDArray[np.bool_], domain: NDArray[np.bool_]) -> sp.csr_matrix:
    """Rows r_b − r_a for the 4-neighbour grid edges (a, b) inside ``domain`` touching an unknown cell
    (flat cell indices, shape (edges, H·W))."""
    h, w = unknown.shape
    a_idx, b_idx = [], []
    for dv, du in ((0, 1), (1, 0)):
        touch = unknown[:h - dv, :w - du] | unknown[dv:, du:]
        inside = domain[:h - dv, :w - du] & domain[dv:, du:]
        i, j = np.nonzero(touch & inside)
        a_idx.append(i * w + j)
        b_idx.append((i + dv) * w + (j + du))
    a, b = np.concatenate(a_idx), np.concatenate(b_idx)
    rows = np.arange(len(a))
    return sp.csr_matrix((np.concatenate([-np.ones(len(a)), np.ones(len(b))]),
                          (np.concatenate([rows, rows]), np.concatenate([a, b]))), shape=(len(a), h * w))


def rim_quadrics(radius: F64, unknown: NDArray[np.bool_], soft_radius: F64 | None = None, ring: int = 3,
                 exclude: NDArray[np.bool_] | None = None) -> F64:
    """Per connected region of ``unknown`` cells, the least-squares quadric r(row, col) through the
    known cells within ``ring`` cells of it (but not in ``exclude``; a cell near several regions
    counts for the nearest) and its own cells' finite ``soft_radius`` (weak data), evaluated on the
    region and one ring around it (mm; NaN elsewhere and where fewer than 12 cells determine it).
    The base a patch's tension pulls its slopes towards: a hole on any quadric is then filled
    exactly, however strong the tension."""
    h, w = radius.shape
    base = np.full((h, w), np.nan)
    lab, n = ndimage.label(unknown)
    if n == 0:
        return base
    known = np.isfinite(radius) & ~unknown
    if exclude is not None:
        known &= ~exclude
    vals = np.where(known, radius, np.nan)
    if soft_radius is not None:
        vals = np.where(unknown & np.isfinite(soft_radius), soft_radius, vals)
    # every cell's nearest region, so all regions are fitted at once from per-region sums
    dist, (iv, iu) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    owner = lab[iv, iu]
    fit = np.isfinite(vals) & (dist <= ring)
    zone = dist <= 1
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    cnt = np.bincount(owner[fit], minlength=n + 1).astype(np.float64)
    v0 = np.bincount(owner[fit], vv[fit], minlength=n + 1) / np.maximum(cnt, 1)
    u0 = np.bincount(owner[fit], uu[fit], minlength=n + 1) / np.maximum(cnt, 1)

    def terms(sel: NDArray[np.bool_]) -> F64:
        a, b = vv[sel] - v0[owner[sel]], uu[sel] - u0[owner[sel]]
        return np.stack([np.ones(len(a)), a, b, a * a, a * b, b * b], axis=1)

    t, o, y = terms(fit), owner[fit], vals[fit]
    # per-region sums by bincount: the same sequential order as np.add.at, so the same sums
    tt = (t[:, :, None] * t[:, None, :]).reshape(-1, 36)
    ata = np.stack([np.bincount(o, weights=tt[:, i], minlength=n + 1) for i in range(36)], axis=1).reshape(-1, 6, 6)
    ty = t * y[:, None]
    aty = np.stack([np.bincount(o, weights=ty[:, i], minlength=n + 1) for i in range(6)], axis=1)
    ok = cnt >= 12
    ok[0] = False
    # a relative ridge on each coefficient keeps a degenerate window (a one-cell-wide rim) solvable
    ridge = 1e-10 * np.einsum("kii->ki", ata)[:, :, None] * np.eye(6) + 1e-12 * np.eye(6)
    coef = np.zeros((n + 1, 6))
    coef[ok] = np.linalg.solve(ata[ok] + ridge[ok], aty[ok][..., None])[..., 0]
    ev = zone & ok[owner]
    base[ev] = np.sum(terms(ev) * coef[owner[ev]], axis=1)
    return base


def occluding_rim(radius: F64, unknown: NDArray[np.bool_], min_fall: float, max_cells: int,
                  max_share: float = 0.5) -> NDArray[np.bool_]:
    """Known cells 4-adjacent to a region of ``unknown`` cells of at most ``max_cells`` cells whose
    radius (mm) falls towards it by more than ``min_fall`` mm per cell (measured from the cell
    behind them, on the side away from the region). A region where such cells would be more than
    ``max_share`` of its rim (a pit falling in on every side) keeps its whole rim, so every patch
    stays anchored to measured cells."""
    h, w = radius.shape
    known = np.isfinite(radius) & ~unknown
    out = np.zeros((h, w), dtype=bool)
    if min_fall <= 0:
        return out
    lab, n_lab = ndimage.label(unknown)
    small = unknown & (np.bincount(lab.ravel())[lab] <= max_cells)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        # cell c, its neighbour c + d in the region, c − d behind it (the grid's outer ring is never a rim)
        c = (slice(1, h - 1), slice(1, w - 1))
        ahead = (slice(1 + dv, h - 1 + dv), slice(1 + du, w - 1 + du))
        behind = (slice(1 - dv, h - 1 - dv), slice(1 - du, w - 1 - du))
        fall = radius[behind] - radius[c]
        out[c] |= known[c] & small[ahead] & np.isfinite(fall) & (fall > min_fall)
    # every region's rim (the known cells 4-adjacent to it) as sorted (region, cell) keys, at once
    keys = []
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        src = (slice(max(dv, 0), h + min(dv, 0)), slice(max(du, 0), w + min(du, 0)))
        dst = (slice(max(-dv, 0), h + min(-dv, 0)), slice(max(-du, 0), w + min(-du, 0)))
        i, j = np.nonzero((lab[src] > 0) & known[dst])
        keys.append(lab[src][i, j].astype(np.int64) * (h * w) + (i + max(-dv, 0)) * w + (j + max(-du, 0)))
    key = np.sort(np.concatenate(keys))
    key = key[np.append(True, key[1:] != key[:-1])]
    region, cell = np.divmod(key, h * w)
    bounds = np.searchsorted(region, np.arange(1, n_lab + 2))
    flat = out.ravel()
    # in label order, as each region's decision sees the rims earlier regions gave back
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None or not small[sl].any():
            continue
        rim = cell[bounds[k - 1]:bounds[k]]
        if flat[rim].sum() > max_share * len(rim):
            flat[rim] = False
    return out


def fair_fill(radius: F64, unknown: NDArray[np.bool_], order: int = 2, soft_radius: F64 | None = None,
              soft_weight: F64 | None = None, tension: float = 0.0, fit_exclude: NDArray[np.bool_] | None = None
              ) -> F64:
    """Fill ``unknown`` cells of ``radius`` (mm) minimising the discrete fairing energy with all other
    finite cells fixed: order 2 = Σ(Δr)² (thin plate, 5-point Laplacian), order 3 = Σ|∇Δr|² (a patch
    whose curvature also continues the rim's), plus ``tension`` · Σ|∇(r − q)|² over the grid edges
    that touch an unknown cell, q the hole's rim quadric (``rim_quadrics``; a membrane term, in
    cells: 1/√tension is its length in cells; known cells in ``fit_exclude`` are left out of the
    quadric). Unknown cells with a finite ``soft_radius`` add soft_weight · (r − soft_radius)²
    (weak measurements the patch leans on). Returns a copy; unknown cells with no finite neighbourhood stay NaN."""
    out = radius.copy()
    if not unknown.any():
        return out
    h, w = radius.shape
    known = np.isfinite(radius) & ~unknown
    domain = unknown | known
    cross = ndimage.generate_binary_structure(2, 1)
    # Laplacian rows at cells whose whole stencil lies in the domain, near enough to an unknown
    centres = ndimage.binary_dilation(unknown, structure=cross, iterations=order - 1) & domain
    centres[0, :] = centres[-1, :] = False
    centres[:, 0] = centres[:, -1] = False
    offs = [(0, 0, -4.0), (-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0)]
    cv, cu = np.nonzero(centres)
    ok = np.ones(len(cv), dtype=bool)
    for dv, du, _ in offs:
        ok &= domain[cv + dv, cu + du]
    cv, cu = cv[ok], cu[ok]
    lap = sp.csr_matrix((np.concatenate([np.full(len(cv), c) for _, _, c in offs]),
                         (np.tile(np.arange(len(cv)), len(offs)),
                          np.concatenate([(cv + dv) * w + (cu + du) for dv, du, _ in offs]))),
                        shape=(len(cv), h * w))
    if order == 2:
        E = lap
    elif order == 3:
        row_of = -np.ones(h * w, dtype=np.int64)
        row_of[cv * w + cu] = np.arange(len(cv))
        pairs = []
        for dv, du in ((0, 1), (1, 0)):
            nv, nu = cv + dv, cu + du
            inside = (nv < h) & (nu < w)
            other = np.where(inside, row_of[np.clip(nv, 0, h - 1) * w + np.clip(nu, 0, w - 1)], -1)
            sel = other >= 0
            pairs.append((np.arange(len(cv))[sel], other[sel]))
        a = np.concatenate([p[0] for p in pairs])
        b = np.concatenate([p[1] for p in pairs])
        D = sp.csr_matrix((np.concatenate([-np.ones(len(a)), np.ones(len(b))]),
                           (np.tile(np.arange(len(a)), 2), np.concatenate([a, b]))), shape=(len(a), len(cv)))
        E = (D @ lap).tocsr()
    else:
        raise ValueError(f"fairing order must be 2 or 3, got {order}")
    target = np.zeros(E.shape[0])
    if tension > 0:
        # the membrane acts on the departure from the rim's quadric, so it damps the rim's noise and
        # slope far into a hole without flattening the curvature the rim shows
        D = _edge_differences(unknown, domain)
        base = rim_quadrics(radius, unknown, soft_radius, exclude=fit_exclude).ravel()
        both = (abs(D) @ np.isfinite(base).astype(np.float64)) == 2
        E = sp.vstack([E, np.sqrt(tension) * D]).tocsr()
        target = np.concatenate([target, np.sqrt(tension) * np.where(both, D @ np.nan_to_num(base), 0.0)])
    uflat = np.flatnonzero(unknown)
    Eu = E[:, uflat]
    rhs = target - E @ np.where(known, radius, 0.0).ravel()
    b = Eu.T @ rhs
    diag = np.full(len(uflat), 1e-9)
    if soft_radius is not None and soft_weight is not None:
        m = soft_radius.ravel()[uflat]
        has = np.isfinite(m)
        ws = np.where(has, soft_weight.ravel()[uflat], 0.0)
        diag += ws
        b = b + ws * np.where(has, m, 0.0)
    A = (Eu.T @ Eu).tocsc() + sp.diags(diag, format="csc")
    out.ravel()[uflat] = spsolve(A, b)
    return out


def edit_grid(grid: SphereGrid, spacing_mm: float, config: EditConfig) -> EditResult:
    """Stage 5. ``spacing_mm``: the grid step on the surface (MergeConfig.spacing_mm)."""
    cell_mm2 = spacing_mm * spacing_mm
    valid = np.isfinite(grid.radius)
    lab, n = ndimage.label(valid, structure=np.ones((3, 3)))
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[0] = 0
    keep_lab = sizes * cell_mm2 >= config.min_island_mm2
    if n:
        keep_lab[int(np.argmax(sizes))] = True
    keep_lab[0] = False
    kept = keep_lab[lab]
    islands = int(n - (keep_lab[1:]).sum())
    r = np.where(kept, grid.radius, np.nan)
    gap = max(1, int(round(config.gap_mm / spacing_mm)))
    closed = ndimage.binary_closing(kept, structure=_disk(gap), border_value=0) | kept
    full = ndimage.binary_fill_holes(closed)
    new = full & ~kept
    hole_lab, n_holes = ndimage.label(new)
    hole_sizes = np.bincount(hole_lab.ravel())[1:] * cell_mm2 if n_holes else np.zeros(0)
    border = np.zeros_like(new)
    if config.weak_border and config.weak_data_weight > 0 and grid.weak_radius is not None:
        # weak cells at the outer border are faired with the patches (so the border stays where the
        # views end) as far as they connect to the surface; they stay measured, not filled
        border = np.isfinite(grid.weak_radius) & ~full
        lab_b, _ = ndimage.label(full | border, structure=np.ones((3, 3)))
        touching = np.zeros(int(lab_b.max()) + 1, dtype=bool)
        touching[lab_b[kept]] = True
        touching[0] = False
        border &= touching[lab_b]
    soft_r = grid.weak_radius
    soft_w = None if grid.weak_radius is None else config.weak_data_weight * grid.weight
    use = np.zeros_like(new)
    if grid.doubtful_radius is not None and grid.doubtful_weight is not None and config.doubtful_data_weight > 0:
        small_hole = np.concatenate([[False], hole_sizes <= config.doubtful_max_mm2])[hole_lab]
        use = small_hole & np.isfinite(grid.doubtful_radius)
        soft_r = np.where(use, grid.doubtful_radius, np.nan if soft_r is None else soft_r)
        soft_w = np.where(use, config.doubtful_data_weight * grid.doubtful_weight,
                          0.0 if soft_w is None else soft_w)
    tension = (spacing_mm / config.tension_mm) ** 2 if config.tension_mm > 0 else 0.0
    occluding = occluding_rim(r, new | border, config.occluding_slope * spacing_mm,
                              int(config.occluding_max_mm2 / cell_mm2))
    # the occluding rim cells stay as measured but take no part in the fairing, nor does the slope
    # behind them in the rim quadric the tension pulls towards
    behind = ndimage.binary_dilation(occluding, iterations=3)
    r = np.where(occluding, r, fair_fill(np.where(occluding, np.nan, r), new | border, config.fair_order,
                                         soft_r, soft_w, tension, behind))
    new &= np.isfinite(r)
    out = replace(grid, radius=r, filled=grid.filled | new)
    # the paper's check: a grown triangle must not overlap its neighbours. In the (φ, ψ) domain grid
    # triangles cannot; in 3-D a fold shows as a triangle facing the centre, which grid_mesh would drop.
    # (grid_mesh's triangles at 90°, of which only those touching a filled cell are looked at)
    tris = grid_triangles(np.isfinite(out.radius))
    tris = tris[out.filled.ravel()[tris].any(axis=1)]
    P = out.points().reshape(-1, 3)
    tris = tris[triangle_cosines(P, tris, grid.centre) > np.cos(np.radians(90.0))]
    pa, pb, pc = P[tris[:, 0]], P[tris[:, 1]], P[tris[:, 2]]
    n3 = np.cross(pb - pa, pc - pa)
    radial = np.stack([pa, pb, pc], axis=1).mean(axis=1) - grid.centre
    folded = int((np.sum(n3 * radial, axis=1) <= 0).sum())
    n_new = len(tris)
    report: dict[str, object] = {"islands_removed": islands, "gap_cells_bridged": int((closed & ~kept).sum()),
              "weak_border_cells_faired": int((border & np.isfinite(r)).sum()),
              "occluding_rim_cells": int(occluding.sum()), "cells_on_doubtful_data": int(use.sum()),
              "holes_filled": int(n_holes), "cells_filled": int(new.sum()),
              "largest_hole_mm2": float(hole_sizes.max()) if len(hole_sizes) else 0.0,
              "holes_over_limit": int((hole_sizes > config.max_hole_mm2).sum()),
              "new_triangles": n_new, "new_triangles_folded": folded}
    return EditResult(grid=out, report=report)


def boundary_edges(faces: NDArray[np.int64]) -> NDArray[np.int64]:
    """Edges (K, 2) used by exactly one triangle, in their faces' direction."""
    e, key = _edge_keys(np.ascontiguousarray(faces, dtype=np.int64))
    order = np.argsort(key, kind="stable")
    ks = key[order]
    first = np.ones(len(ks), dtype=bool)
    first[1:] = ks[1:] != ks[:-1]
    start = np.flatnonzero(first)
    counts = np.diff(np.append(start, len(ks)))
    single = order[start[counts == 1]]
    return e[np.sort(single)]


@kernels.export("Tuple((int64[:, ::1], int64[::1]))(int64[:, ::1])")
def _edge_keys(faces: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every face's edges (3M, 2): all (v0, v1), then all (v1, v2), then all (v2, v0); and each edge's
    direction-free key min·n + max (n = the largest vertex index + 1)."""
    m = faces.shape[0]
    e = np.empty((3 * m, 2), dtype=np.int64)
    for k in range(3):
        for i in range(m):
            e[k * m + i, 0] = faces[i, k]
            e[k * m + i, 1] = faces[i, (k + 1) % 3]
    n = e.max() + 1 if m else 1
    key = np.empty(3 * m, dtype=np.int64)
    for i in range(3 * m):
        key[i] = min(e[i, 0], e[i, 1]) * n + max(e[i, 0], e[i, 1])
    return e, key


def boundary_components(faces: NDArray[np.int64], n_vertices: int) -> list[NDArray[np.int64]]:
    """Connected sets of boundary vertices (one per border or hole), largest first."""
    bnd = boundary_edges(faces)
    if len(bnd) == 0:
        return []
    g = sp.coo_matrix((np.ones(len(bnd)), (bnd[:, 0], bnd[:, 1])), shape=(n_vertices, n_vertices))
    _, lab = connected_components(g, directed=False)
    verts = np.unique(bnd)
    comps = [verts[lab[verts] == k] for k in np.unique(lab[verts])]
    comps.sort(key=len, reverse=True)
    return comps


def area_normals(vertices: F64, faces: NDArray[np.int64]) -> F64:
    """(N, 3) per vertex, the sum of its triangles' area-weighted normals (mm², not unit length)."""
    return _area_normals(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64))


@kernels.export("float64[:, ::1](float64[:, ::1], int64[:, ::1])")
def _area_normals(vertices: F64, faces: NDArray[np.int64]) -> F64:
    """`area_normals`: NumPy's cross product, then the sums in np.add.at's order (corner 0 of every
    face, then corner 1, then 2), so the same numbers."""
    m = faces.shape[0]
    fn = np.empty((m, 3))
    for i in range(m):
        a, b, c = faces[i, 0], faces[i, 1], faces[i, 2]
        a0, a1, a2 = vertices[b, 0] - vertices[a, 0], vertices[b, 1] - vertices[a, 1], vertices[b, 2] - vertices[a, 2]
        b0, b1, b2 = vertices[c, 0] - vertices[a, 0], vertices[c, 1] - vertices[a, 1], vertices[c, 2] - vertices[a, 2]
        fn[i, 0] = a1 * b2 - a2 * b1
        fn[i, 1] = a2 * b0 - a0 * b2
        fn[i, 2] = a0 * b1 - a1 * b0
    vn = np.zeros(vertices.shape)
    for k in range(3):
        for i in range(m):
            v = faces[i, k]
            vn[v, 0] += fn[i, 0]
            vn[v, 1] += fn[i, 1]
            vn[v, 2] += fn[i, 2]
    return vn


def boundary_loops(faces: NDArray[np.int64], vertices: F64 | None = None,
                   normals: F64 | None = None) -> list[NDArray[np.int64]]:
    """Boundary loops as ordered vertex cycles (following each face's edge direction), longest first.
    A vertex where two loops touch is walked once per loop. With ``vertices`` (mm), the walk leaves
    such a vertex by the edge that turns least counter-clockwise (about the surface normal,
    ``normals`` or `area_normals`) from the edge it came by, so each loop keeps to one hole; without,
    by the first edge found."""
    bnd = boundary_edges(faces).tolist()  # Python ints: the walk below is scalar code
    nxt: dict[int, list[int]] = {}
    for a, b in bnd:
        nxt.setdefault(a, []).append(b)
    vn = None if vertices is None else normals if normals is not None else area_normals(vertices, faces)

    def turn(u: int, v: int, w: int) -> float:
        """Counter-clockwise angle (rad, [0, 2π)) about v's normal from v→u to v→w."""
        assert vertices is not None and vn is not None
        n = vn[v] / max(float(np.linalg.norm(vn[v])), 1e-12)
        a, b = vertices[u] - vertices[v], vertices[w] - vertices[v]
        a, b = a - n * (a @ n), b - n * (b @ n)
        return float(np.arctan2(np.cross(a, b) @ n, a @ b)) % (2.0 * np.pi)

    used: set[tuple[int, int]] = set()
    loops: list[NDArray[np.int64]] = []
    for a0, b0 in bnd:
        e0 = (a0, b0)
        if e0 in used:
            continue
        loop = [e0[0]]
        e = e0
        while e not in used:
            used.add(e)
            loop.append(e[1])
            cands = [c for c in nxt.get(e[1], []) if (e[1], c) not in used]
            if not cands:
                break
            pick = cands[0] if len(cands) == 1 or vn is None else min(cands, key=lambda c: turn(e[0], e[1], c))
            e = (e[1], pick)
        loops.append(np.array(loop[:-1] if loop[-1] == loop[0] else loop, dtype=np.int64))
    loops.sort(key=len, reverse=True)
    return loops


def drop_small_components(vertices: F64, faces: NDArray[np.int64], min_area_mm2: float
                          ) -> tuple[F64, NDArray[np.int64], NDArray[np.int64], int]:
    """Remove the mesh's connected components (by shared vertices) smaller than ``min_area_mm2``, the
    largest always kept. The grid's island test (8-connected cells) cannot see pieces that only the
    triangulation separates (one diagonal per cell, steep triangles left out), so it is repeated on
    the mesh. Returns vertices, faces, the kept input vertex of each output vertex, and the number of
    components removed. vertices (N, 3) mm, faces (M, 3)."""
    nv = len(vertices)
    # two of each face's edges join its three vertices (the labels depend only on the partition)
    e = np.concatenate([faces[:, :2], faces[:, 1:]])
    n, lab = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv)),
                                  directed=False)
    tri_lab = lab[faces[:, 0]]
    area = np.bincount(tri_lab, weights=triangle_areas(vertices, faces), minlength=n)
    keep_lab = area >= min_area_mm2
    keep_lab[int(np.argmax(area))] = True
    used = np.bincount(tri_lab, minlength=n) > 0
    keep_f = keep_lab[tri_lab]
    mask = np.zeros(nv, dtype=bool)
    if keep_f.all():
        mask[faces] = True
        if mask.all():  # nothing dropped (the usual case): no remapping
            return vertices.copy(), faces.astype(np.int64), np.arange(nv, dtype=np.int64), int((used & ~keep_lab).sum())
    else:
        mask[faces[keep_f]] = True
    kept_v = np.flatnonzero(mask)
    remap = np.full(nv, -1, dtype=np.int64)
    remap[kept_v] = np.arange(len(kept_v))
    return vertices[kept_v], remap[faces[keep_f]], kept_v.astype(np.int64), int((used & ~keep_lab).sum())


def simple_cycles(loop: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """A closed vertex cycle (last joins first) split at every vertex it passes twice into simple
    cycles of ≥ 3 vertices, each in the input's direction."""
    stack: list[int] = []
    at: dict[int, int] = {}
    out: list[list[int]] = []
    for v in (int(x) for x in loop):
        if v in at:
            i = at[v]
            out.append(stack[i:])
            for u in stack[i + 1:]:
                del at[u]
            del stack[i + 1:]
        else:
            at[v] = len(stack)
            stack.append(v)
    out.append(stack)
    return [np.array(c, dtype=np.int64) for c in out if len(c) >= 3]


def ear_clip(poly: F64) -> list[tuple[int, int, int]] | None:
    """Triangles (index triples, counter-clockwise) of a simple counter-clockwise polygon (N, 2) by
    ear clipping: each cut-off triangle is convex and holds no other polygon vertex, so no two
    triangles overlap. None if the polygon is not simple (no ear is left)."""
    idx = list(range(len(poly)))
    out: list[tuple[int, int, int]] = []

    def cross(o: int, a: int, b: int) -> float:
        return float((poly[a, 0] - poly[o, 0]) * (poly[b, 1] - poly[o, 1])
                     - (poly[a, 1] - poly[o, 1]) * (poly[b, 0] - poly[o, 0]))

    while len(idx) > 3:
        for k in range(len(idx)):
            a, b, c = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            if cross(a, b, c) <= 0.0:
                continue
            if any(cross(a, b, q) >= 0.0 and cross(b, c, q) >= 0.0 and cross(c, a, q) >= 0.0
                   for q in idx if q not in (a, b, c)):
                continue
            out.append((a, b, c))
            del idx[k]
            break
        else:
            return None
    if cross(idx[0], idx[1], idx[2]) <= 0.0:
        return None
    out.append((idx[0], idx[1], idx[2]))
    return out


def close_small_loops(vertices: F64, faces: NDArray[np.int64], max_vertices: int = 80
                      ) -> tuple[F64, NDArray[np.int64], int, int]:
    """Mesh growth for the small holes the grid triangulation leaves where covered cells touch only
    diagonally: each boundary loop but the outer (longest) one, up to ``max_vertices`` long, is
    closed, oriented like the surrounding faces, by ear clipping in the plane across the faces
    around it, so that no new triangle overlaps another or folds back over the surface (a fan from the
    centroid of a loop that bends in that plane did); by a fan around its centroid where the loop is
    not a simple polygon in that plane (a slit whose two sides cross there). Returns the new mesh,
    the number of loops closed and how many of them by a fan."""
    vn = area_normals(vertices, faces)
    loops = boundary_loops(faces, vertices, vn)
    new_v = [vertices]
    new_f = [faces]
    n = len(vertices)
    closed = fanned = 0
    # a loop through a vertex twice (two holes touching at a corner) is closed as its simple cycles:
    # one fan over it would put that vertex's fan edge in four triangles
    for loop in (c for lp in loops[1:] for c in simple_cycles(lp)):
        if len(loop) > max_vertices:
            continue
        closed += 1
        # boundary edge a→b belongs to a face with that direction, so the patch runs the loop backwards
        ring = loop[::-1]
        normal = vn[ring].sum(axis=0)
        normal /= max(float(np.linalg.norm(normal)), 1e-12)
        e1 = vertices[ring[1]] - vertices[ring[0]]
        e1 -= normal * (e1 @ normal)
        e1 /= max(float(np.linalg.norm(e1)), 1e-12)
        e2 = np.cross(normal, e1)  # (e1, e2, normal) right-handed: the patch's side is counter-clockwise
        p = vertices[ring] - vertices[ring].mean(axis=0)
        tris = ear_clip(np.stack([p @ e1, p @ e2], axis=1)) if np.linalg.norm(e2) > 0.5 else None
        if tris is not None:
            new_f.append(ring[np.array(tris, dtype=np.int64)])
            continue
        new_v.append(vertices[loop].mean(axis=0)[None])
        new_f.append(np.stack([np.roll(loop, -1), loop, np.full(len(loop), n)], axis=1))
        n += 1
        fanned += 1
    return np.concatenate(new_v), np.concatenate(new_f).astype(np.int64), closed, fanned
