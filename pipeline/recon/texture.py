"""Stage 7: texture atlas and one texture blended from all views.

Atlas: the fused surface is a height field over directions (φ, ψ) from the grid centre, so its
(φ, ψ) rectangle is a seamless single-chart atlas: every vertex keeps one texture coordinate (no
vertex is split, so the mesh the animation builds springs on is the mesh that is textured). Texel
stretch is reported. Each texel is placed on the final mesh by rendering the mesh into the atlas
(pipeline.render), then coloured from every view that sees it:

- visibility: per texel, a one-sided depth test against the final mesh rendered from that view's
  camera (hidden only by a nearer surface; the tolerance grows with the texel's obliqueness), so
  texels at a silhouette, the mesh border or on triangles smaller than a pixel count as seen;
- weight: cos(viewing angle)^p × a ramp on the distance to depth discontinuities in that render;
- exposure: per-view, per-channel gains matched to the reference view on texels both see well;
- de-lighting: each view's image is divided by the Lambertian shading of the capture lights (fixed
  to the scanner, so they light every view differently); what is blended is then the surface
  colour, and views agree where they overlap instead of carrying their own shading into the blend.

Triangles that hold no texel centre are read through the texel nearest their UV centroid; at the
chart's border that texel is sampled at the triangle's centroid. A triangle none of whose texels
any view sees may still show in a view's render elsewhere on it (a wall facing sideways, which the
atlas squeezes into a texel or two whose centres are hidden): its unseen texels take the colour of
the pixels that show it. Texels on the mesh that no view sees (back-facing to every camera or
hidden in all views) are inpainted by a harmonic fill on the surface from the seen texels around
them; the triangles with none of their texels seen are reported as ``inpainted`` with their count
and area. The margin off the chart is padded with the nearest texel's colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve

from pipeline.geometry import Intrinsics, apply, invert, project_points, vertex_normals
from pipeline.recon.merge import SphereGrid, rasterize_on_grid, to_sphere
from pipeline.render import Renderer

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TextureConfig:
    """texel_mm: texel size on the surface at the median radius; max_size: longest texture side;
    angle_power: exponent on cos(viewing angle); edge_ramp_px: RGB pixels from a depth discontinuity
    to full weight; depth_tol_mm: visibility tolerance before the slope term (see ``occluded``);
    min_cos: views more oblique only fill in texels no better view sees."""

    texel_mm: float = 0.5
    max_size: int = 2048
    angle_power: float = 3.0
    edge_ramp_px: float = 12.0
    depth_tol_mm: float = 1.5
    min_cos: float = 0.15
    reference: str = "front"
    exposure: bool = True
    delight: bool = True
    ambient: float = 0.10
    # the capture lighting fixed to the scanner (flash and room light): direction from the surface
    # towards the light in the scanner frame, and relative intensity. These describe the simulated
    # VIVID-class rig; a real rig is measured once with a white target and set in the config file.
    lights: tuple[tuple[tuple[float, float, float], float], ...] = (((0.0, -0.25, -1.0), 0.50),
                                                                  ((-0.6, -0.8, -0.5), 0.22))


@dataclass
class TextureResult:
    uv: F64  # (N, 2) OBJ convention (v = 0 at the bottom row)
    texture: NDArray[np.uint8]  # (H, W, 3) RGB
    report: dict[str, object]
    inpainted: NDArray[np.bool_]  # (M,) triangles no view sees, coloured by the harmonic fill


@dataclass
class ViewImage:
    name: str
    rgb: NDArray[np.uint8]  # (400, 400, 3)
    T_model_from_scanner: F64


def atlas_uv(vertices: F64, grid: SphereGrid, size: tuple[int, int]) -> tuple[F64, float, float, float]:
    """UV (OBJ convention) of model-frame vertices in the grid's (φ, ψ) rectangle, and the texel
    grid (phi0, psi0, step) of a texture of ``size`` = (H, W)."""
    h, w = grid.shape
    phi_span = grid.step * (w - 1)
    psi_span = grid.step * (h - 1)
    th, tw = size
    tstep = max(phi_span / (tw - 1), psi_span / (th - 1))
    phi, psi, _ = to_sphere(vertices, grid.centre)
    # texel (j, i) centre sits at u = (j + 0.5)/tw, v_img = (i + 0.5)/th
    u = ((phi - grid.phi0) / tstep + 0.5) / tw
    v_img = ((grid.psi0 - psi) / tstep + 0.5) / th
    return np.stack([u, 1.0 - v_img], axis=1), grid.phi0, grid.psi0, tstep


def texture_size(grid: SphereGrid, r_med: float, config: TextureConfig) -> tuple[int, int]:
    h, w = grid.shape
    scale = grid.step * r_med / config.texel_mm
    th, tw = int(np.ceil(h * scale)), int(np.ceil(w * scale))
    f = min(1.0, config.max_size / max(th, tw))
    return max(8, int(th * f)), max(8, int(tw * f))


def bilinear(img: NDArray[np.uint8], uv: F64) -> F64:
    """Bilinear samples (N, 3) of an (H, W, 3) image at pixel coords (N, 2), edges clamped (cv2.remap;
    the points are laid out as rows of 1024 because remap maps are images)."""
    n = len(uv)
    if n == 0:
        return np.zeros((0, 3))
    cols = 1024
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = uv[:, 0], uv[:, 1]
    out = cv2.remap(img.astype(np.float32), mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out.reshape(-1, 3)[:n], dtype=np.float64)


def occluded(zmap: F64, z: F64, cosv: F64, f_px: float, tol_mm: float) -> NDArray[np.bool_]:
    """Depth test of points at camera depth ``z`` (mm) against the depth render ``zmap`` sampled at
    their nearest pixel centres: occluded only where a surface lies nearer than the point. A pixel
    with no surface, or a farther one (the point's surface ends within the pixel: silhouettes, mesh
    border, triangles smaller than a pixel), hides nothing. The tolerance is ``tol_mm`` (range noise
    and mesh-to-surface error) plus the depth change of the point's own surface over the half pixel
    diagonal between its ray and the pixel centre's, at its obliqueness (tan of the viewing angle,
    capped at 5: more oblique texels barely weigh)."""
    tan = np.sqrt(np.clip(1.0 - cosv**2, 0.0, 1.0)) / np.maximum(np.abs(cosv), 0.2)
    tol = tol_mm + 0.71 * z / f_px * tan
    return np.asarray(np.isfinite(zmap) & (zmap < z - tol))


def harmonic_fill(colour: F64, known: NDArray[np.bool_], domain: NDArray[np.bool_], points: F64) -> F64:
    """Inpaint the ``domain & ~known`` texels of ``colour`` (H, W, C) by the discrete harmonic
    interpolation on the surface: each unknown texel is the weighted mean of its 4-neighbours in the
    domain, with weights 1/|ΔP|² from the texels' surface points ``points`` (H, W, 3) mm (the atlas's
    stretch is the surface's metric), while the known texels stay fixed. The fill is smooth and
    follows the colour gradient across a patch instead of copying the nearest texel's colour. A
    patch with no known texel next to it takes the colour of the nearest known one."""
    out = colour.copy()
    unknown = domain & ~known
    n = int(unknown.sum())
    if n == 0 or not known.any():
        return out
    h, w = unknown.shape
    idx = np.full((h, w), -1, dtype=np.int64)
    idx[unknown] = np.arange(n)
    flat = colour.reshape(h * w, -1)
    nearest = flat[nearest_known(known)[unknown.ravel()]]
    rows, cols, vals = [], [], []
    diag = np.zeros(n)
    rhs = np.zeros((n, flat.shape[1]))
    sourced = np.zeros(n, dtype=bool)  # next to a known texel
    ui, uj = np.nonzero(unknown)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        qi, qj = ui + dy, uj + dx
        ok = (qi >= 0) & (qj >= 0) & (qi < h) & (qj < w)
        ok[ok] = domain[qi[ok], qj[ok]]
        ii, jj, qi, qj = ui[ok], uj[ok], qi[ok], qj[ok]
        wt = 1.0 / np.maximum(np.sum((points[ii, jj] - points[qi, qj]) ** 2, axis=1), 1e-6)
        p, q = idx[ii, jj], idx[qi, qj]
        np.add.at(diag, p, wt)
        free = q >= 0
        rows.append(p[free])
        cols.append(q[free])
        vals.append(-wt[free])
        np.add.at(rhs, p[~free], wt[~free, None] * flat[qi[~free] * w + qj[~free]])
        sourced[p[~free]] = True
    # a patch with no known texel next to it has no boundary: it is tied to the nearest known colour
    lab, _ = ndimage.label(unknown)
    has_source = np.zeros(int(lab.max()) + 1, dtype=bool)
    has_source[lab[ui, uj][sourced]] = True
    tether = np.where(has_source[lab[ui, uj]], 0.0, 1e-3 * max(float(diag.mean()), 1e-12))
    A = sparse.csr_matrix((np.concatenate(vals + [diag + tether]),
                           (np.concatenate(rows + [np.arange(n)]), np.concatenate(cols + [np.arange(n)]))),
                          shape=(n, n))
    sol = spsolve(A.tocsc(), rhs + tether[:, None] * nearest)
    out.reshape(h * w, -1)[np.flatnonzero(unknown.ravel())] = np.asarray(sol).reshape(n, -1)
    return out


def nearest_known(known: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Flat index (H·W,) of the nearest ``known`` texel of every texel (itself where known)."""
    _, lab = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    lab = np.asarray(lab, dtype=np.int64)
    order = np.zeros(int(lab.max()) + 1, dtype=np.int64)
    src = np.flatnonzero(known.ravel())
    order[lab.ravel()[src]] = src  # labels number the known texels in scan order
    return order[lab.ravel()]


def smooth_normals(vertices: F64, faces: NDArray[np.int64], uv: F64, tri: NDArray[np.int32],
                   inside: NDArray[np.bool_]) -> F64:
    """Unit normals (H, W, 3) at the texel centres on their triangles ``tri``: the vertex normals
    interpolated with the texel's barycentric coordinates in the atlas (zero off the mesh). Smooth
    across edges, so blending weights and de-lighting have no facets, and a sliver whose own
    orientation is off still takes its neighbours' normal."""
    h, w = tri.shape
    vn = vertex_normals(vertices, faces)
    ii, jj = np.nonzero(inside)
    t = faces[tri[ii, jj]]
    px = np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], axis=1)  # texel-pixel coordinates
    a, b, c = px[t[:, 0]], px[t[:, 1]], px[t[:, 2]]
    x, y = jj + 0.5 - a[:, 0], ii + 0.5 - a[:, 1]
    bx, by, cx, cy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1], c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    den = bx * cy - by * cx
    den = np.where(np.abs(den) > 1e-12, den, 1e-12)
    wb = np.clip((x * cy - y * cx) / den, 0.0, 1.0)
    wc = np.clip((bx * y - by * x) / den, 0.0, 1.0 - wb)
    n = (1.0 - wb - wc)[:, None] * vn[t[:, 0]] + wb[:, None] * vn[t[:, 1]] + wc[:, None] * vn[t[:, 2]]
    out = np.zeros((h, w, 3))
    out[inside] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return out


def sample_view(view: ViewImage, depth: F64, pts: F64, nrm: F64, K: Intrinsics, config: TextureConfig
                ) -> tuple[F64, F64, F64]:
    """Colour (N, 3; de-lit if ``config.delight``), weight (N,) and Lambertian shading (N,) of
    model-frame points ``pts`` with unit normals ``nrm`` in one view, ``depth`` (400×400, mm) the
    final mesh rendered from its camera (intrinsics K)."""
    T_s_from_m = invert(view.T_model_from_scanner)
    ps = apply(T_s_from_m, pts)
    uvp = project_points(ps, K)
    ui, vi = np.rint(uvp[:, 0]).astype(int), np.rint(uvp[:, 1]).astype(int)
    inimg = (ui >= 0) & (vi >= 0) & (ui < 400) & (vi < 400)
    zmap = depth[np.clip(vi, 0, 399), np.clip(ui, 0, 399)]
    ray = ps / np.linalg.norm(ps, axis=1, keepdims=True)
    cosv = -np.sum((nrm @ T_s_from_m[:3, :3].T) * ray, axis=1)
    visible = inimg & ~occluded(zmap, ps[:, 2], cosv, K.fx, config.depth_tol_mm)
    # distance (RGB px) to a depth discontinuity or the silhouette in the render
    dz = np.nan_to_num(depth, nan=1e6)
    gy, gx = np.abs(np.diff(dz, axis=0, prepend=dz[:1])), np.abs(np.diff(dz, axis=1, prepend=dz[:, :1]))
    edge = (np.maximum(gx, gy) > 4.0) | ~np.isfinite(depth)
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
    ramp = np.clip(dist[np.clip(vi, 0, 399), np.clip(ui, 0, 399)] / config.edge_ramp_px, 0.0, 1.0)
    # oblique or edge points get a tiny weight, not zero, so a point any view sees is textured
    w = np.where(visible & (cosv > 0), np.where(cosv > config.min_cos, 1.0, 1e-3)
                 * np.clip(cosv, 1e-3, 1) ** config.angle_power * np.maximum(ramp, 1e-2), 0.0)
    c = np.zeros((len(pts), 3))
    seen = w > 0
    c[seen] = bilinear(view.rgb, uvp[seen])
    n_cam = nrm @ T_s_from_m[:3, :3].T
    shade = np.full(len(n_cam), config.ambient)
    for ldir, inten in config.lights:
        ld = np.asarray(ldir, dtype=np.float64)
        shade += inten * np.clip(n_cam @ (ld / np.linalg.norm(ld)), 0.0, None)
    if config.delight:
        c = c / np.maximum(shade, 0.05)[:, None]
    return c, w, shade


def pixel_points(tri_id: NDArray[np.int32], wanted: NDArray[np.bool_], vertices: F64, faces: NDArray[np.int64],
                 T_model_from_scanner: F64, K: Intrinsics) -> tuple[F64, NDArray[np.int64]]:
    """Model-frame points (N, 3) where the pixel centres' rays of a ``tri_id`` render (400×400, −1 off
    the mesh) meet the ``wanted`` (M,) triangles they show, and those triangles' indices (N,)."""
    vi, ui = np.nonzero(tri_id >= 0)
    t = tri_id[vi, ui].astype(np.int64)
    keep = wanted[t]
    vi, ui, t = vi[keep], ui[keep], t[keep]
    T_s_from_m = invert(T_model_from_scanner)
    a, b, c = (apply(T_s_from_m, vertices[faces[t, k]]) for k in range(3))
    n = np.cross(b - a, c - a)
    ray = np.stack([(ui - K.cx) / K.fx, (vi - K.cy) / K.fy, np.ones(len(ui))], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sum(n * a, axis=1) / np.sum(n * ray, axis=1)
    ok = np.isfinite(s) & (s > 0)
    return apply(T_model_from_scanner, ray[ok] * s[ok, None]), t[ok]


def build_texture(vertices: F64, faces: NDArray[np.int64], grid: SphereGrid, views: list[ViewImage],
                  K_range: Intrinsics, config: TextureConfig) -> TextureResult:
    """Stage 7. vertices/faces: final mesh, model frame; views: RGB images with their final poses."""
    r_med = float(np.nanmedian(grid.radius))
    th, tw = texture_size(grid, r_med, config)
    uv, phi0, psi0, tstep = atlas_uv(vertices, grid, (th, tw))
    # the texel centre (j, i) is at φ = phi0 + j·tstep; rasterize_on_grid takes pixel centres at integers
    r_max = float(np.nanmax(grid.radius)) + 50.0
    ren = Renderer(tw, th)
    try:
        radius, _, tri = rasterize_on_grid(ren, vertices, faces, np.zeros(len(vertices)), grid.centre,
                                           phi0, psi0, tstep, r_max)
    finally:
        ren.release()
    inside = tri >= 0
    Phi = phi0 + tstep * np.arange(tw)[None, :]
    Psi = psi0 - tstep * np.arange(th)[:, None]
    d = np.stack(np.broadcast_arrays(np.cos(Psi) * np.sin(Phi), np.sin(Psi), np.cos(Psi) * np.cos(Phi)), -1)
    P = grid.centre + np.where(inside, radius, r_med)[..., None] * d
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    fn = cross / np.maximum(2.0 * area, 1e-12)[:, None]
    N = smooth_normals(vertices, faces, uv, tri, inside)
    # conservative sampling of the triangles that hold no texel centre: each is read through the
    # texel nearest its UV centroid. Inside the chart that texel lies on a neighbour at most ~0.7
    # texel away and is sampled anyway; off the chart (at the border) it is sampled at the
    # triangle's centroid, so border slivers show their own colour, not the padding's.
    rasterised = np.zeros(len(faces), dtype=bool)
    rasterised[tri[inside]] = True
    small = np.flatnonzero(~rasterised)
    cuv = uv[faces[small]].mean(axis=1)
    small_texel = (np.clip(np.floor((1.0 - cuv[:, 1]) * th), 0, th - 1).astype(np.int64) * tw
                   + np.clip(np.floor(cuv[:, 0] * tw), 0, tw - 1).astype(np.int64))
    off_chart = ~inside.ravel()[small_texel]
    margin_texel, first = np.unique(small_texel[off_chart], return_index=True)
    margin_tri = small[off_chart][first]
    sample_texel = np.concatenate([np.flatnonzero(inside.ravel()), margin_texel])
    pts = np.concatenate([P[inside], vertices[faces[margin_tri]].mean(axis=1)])
    nrm = np.concatenate([N[inside], fn[margin_tri]])
    K = K_range.rgb()
    cols, wts, shades, renders = [], [], [], []
    ren = Renderer(400, 400)
    try:
        for view in views:
            rr = ren.render(vertices, faces, K, T_cam_from_mesh=invert(view.T_model_from_scanner),
                            normals=np.zeros_like(vertices), outputs=("depth", "tri_id"))
            assert rr.depth_mm is not None and rr.tri_id is not None
            renders.append((rr.depth_mm.astype(np.float64), rr.tri_id))
            c, w, shade = sample_view(view, renders[-1][0], pts, nrm, K, config)
            cols.append(c)
            wts.append(w)
            shades.append(shade)
    finally:
        ren.release()
    names = [v.name for v in views]
    gains = {n: [1.0, 1.0, 1.0] for n in names}
    if config.exposure and config.reference in names:
        ri = names.index(config.reference)
        for k, n in enumerate(names):
            if k == ri:
                continue
            both = (wts[k] > 0.2) & (wts[ri] > 0.2)
            if both.sum() > 200:
                g = np.median(cols[ri][both], axis=0) / np.maximum(np.median(cols[k][both], axis=0), 1.0)
                cols[k] = cols[k] * g
                gains[n] = [float(x) for x in g]
    W = np.stack(wts)
    wsum = W.sum(0)
    brightness = 1.0
    if config.delight and shades:
        # back to display range: the reference view's typical shading, so the texture is as bright
        # as that view's image where it is lit head-on
        ri = names.index(config.reference) if config.reference in names else 0
        seen = wts[ri] > 0.2
        brightness = float(np.median(shades[ri][seen])) if seen.any() else 1.0
    C = brightness * np.einsum("kn,knc->nc", W, np.stack(cols)) / np.maximum(wsum, 1e-12)[:, None]
    tex = np.zeros((th * tw, 3))
    covered = np.zeros(th * tw, dtype=bool)
    tex[sample_texel] = C
    covered[sample_texel[wsum > 0]] = True
    # a triangle none of whose texels a view sees can still show in a view elsewhere (a wall that the
    # atlas squeezes into a texel or two, their centres hidden): its unseen texels take the colour of
    # the pixels where the views show it
    tri_of = np.where(inside, tri, -1).ravel()
    unseen = np.ones(len(faces), dtype=bool)
    unseen[tri_of[covered & (tri_of >= 0)]] = False
    unseen[small] &= ~covered[small_texel]
    hits = [pixel_points(tid, unseen, vertices, faces, v.T_model_from_scanner, K)
            for v, (_, tid) in zip(views, renders, strict=True)]
    Q, tq = np.concatenate([h[0] for h in hits]), np.concatenate([h[1] for h in hits])
    rescued = np.zeros(len(faces), dtype=bool)
    if len(Q):
        acc, wq = np.zeros((len(faces), 3)), np.zeros(len(faces))
        for k, view in enumerate(views):
            c, w, _ = sample_view(view, renders[k][0], Q, fn[tq], K, config)
            acc += np.stack([np.bincount(tq, w * c[:, j] * gains[names[k]][j], len(faces)) for j in range(3)], axis=1)
            wq += np.bincount(tq, w, len(faces))
        rescued = wq > 0
        colour = brightness * acc / np.maximum(wq, 1e-12)[:, None]
        texels = np.flatnonzero(~covered & (tri_of >= 0) & rescued[np.maximum(tri_of, 0)])
        tex[texels] = colour[tri_of[texels]]
        covered[texels] = True
        sm = rescued[small] & ~covered[small_texel]
        tex[small_texel[sm]] = colour[small[sm]]
        covered[small_texel[sm]] = True
    # texels on the mesh that no view sees are inpainted from the seen ones around them; the
    # margin off the chart is padded with the nearest colour
    tex2 = harmonic_fill(tex.reshape(th, tw, 3), covered.reshape(th, tw), inside, P)
    tex2 = tex2.reshape(-1, 3)[nearest_known(covered.reshape(th, tw) | inside)].reshape(th, tw, 3)
    tex8 = np.clip(np.rint(tex2), 0, 255).astype(np.uint8)
    # a triangle is seen when a view coloured one of its texels, or (no texel of its own) the one it reads
    seen_tri = np.zeros(len(faces), dtype=bool)
    seen_tri[tri.ravel()[covered & inside.ravel()]] = True
    seen_tri[small] = covered[small_texel]
    inpainted = ~seen_tri
    report = {"texture_size": [th, tw], "texel_mm": float(tstep * r_med),
              "texels_on_mesh": int(inside.sum()), "texels_inpainted": int((inside.ravel() & ~covered).sum()),
              "triangles_inpainted": int(inpainted.sum()), "inpainted_area_mm2": float(area[inpainted].sum()),
              "triangles_below_texel": int(len(small)), "border_triangles_sampled": int(len(margin_tri)),
              "triangles_coloured_from_pixels": int(rescued.sum()),
              "exposure_gains": gains, "delight_brightness": brightness,
              "texels_by_view": {n: int((w > 0).sum()) for n, w in zip(names, wts, strict=True)}}
    return TextureResult(uv=uv, texture=tex8, report=report, inpainted=inpainted)
