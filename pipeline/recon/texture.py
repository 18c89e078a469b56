"""Stage 7: texture atlas and one texture blended from all views.

Atlas: the fused surface is a height field over directions (φ, ψ) from the grid centre, so its
(φ, ψ) rectangle is a seamless single-chart atlas: every vertex keeps one texture coordinate (no
vertex is split, so the mesh the animation builds springs on is the mesh that is textured). Texel
stretch is reported. Each texel is placed on the final mesh by rendering the mesh into the atlas
(pipeline.render), then coloured from every view that sees it:

- visibility: depth test against the final mesh rendered from that view's camera;
- weight: cos(viewing angle)^p × a ramp on the distance to depth discontinuities in that render;
- exposure: per-view, per-channel gains matched to the reference view on texels both see well;
- de-lighting: each view's image is divided by the Lambertian shading of the capture lights (fixed
  to the scanner, so they light every view differently); what is blended is then the surface
  colour, and views agree where they overlap instead of carrying their own shading into the blend.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import Intrinsics, apply, invert, project_points
from pipeline.recon.merge import SphereGrid, rasterize_on_grid, to_sphere
from pipeline.render import Renderer

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TextureConfig:
    """texel_mm: texel size on the surface at the median radius; max_size: longest texture side;
    angle_power: exponent on cos(viewing angle); edge_ramp_px: RGB pixels from a depth discontinuity
    to full weight; depth_tol_mm: visibility tolerance; min_cos: views more oblique only fill in
    texels no better view sees."""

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
    untextured: NDArray[np.bool_]  # (M,) faces with texels but none seen by any view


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
    P = np.zeros((th, tw, 3))
    Phi = phi0 + tstep * np.arange(tw)[None, :]
    Psi = psi0 - tstep * np.arange(th)[:, None]
    d = np.stack(np.broadcast_arrays(np.cos(Psi) * np.sin(Phi), np.sin(Psi), np.cos(Psi) * np.cos(Phi)), -1)
    P = grid.centre + np.where(inside, radius, r_med)[..., None] * d
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    N = np.where(inside[..., None], fn[np.maximum(tri, 0)], 0.0)
    pts, nrm = P[inside], N[inside]
    K = K_range.rgb()
    cols, wts, shades = [], [], []
    ren = Renderer(400, 400)
    try:
        for view in views:
            T_s_from_m = invert(view.T_model_from_scanner)
            rr = ren.render(vertices, faces, K, T_cam_from_mesh=T_s_from_m, normals=np.zeros_like(vertices),
                            outputs=("depth",))
            assert rr.depth_mm is not None
            depth = rr.depth_mm.astype(np.float64)
            ps = apply(T_s_from_m, pts)
            uvp = project_points(ps, K)
            ui, vi = np.rint(uvp[:, 0]).astype(int), np.rint(uvp[:, 1]).astype(int)
            inimg = (ui >= 0) & (vi >= 0) & (ui < 400) & (vi < 400)
            zmap = depth[np.clip(vi, 0, 399), np.clip(ui, 0, 399)]
            visible = inimg & np.isfinite(zmap) & (np.abs(zmap - ps[:, 2]) < config.depth_tol_mm)
            ray = ps / np.linalg.norm(ps, axis=1, keepdims=True)
            cosv = -np.sum((nrm @ T_s_from_m[:3, :3].T) * ray, axis=1)
            # distance (RGB px) to a depth discontinuity or the silhouette in the render
            dz = np.nan_to_num(depth, nan=1e6)
            gy, gx = np.abs(np.diff(dz, axis=0, prepend=dz[:1])), np.abs(np.diff(dz, axis=1, prepend=dz[:, :1]))
            edge = (np.maximum(gx, gy) > 4.0) | ~np.isfinite(depth)
            dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
            ramp = np.clip(dist[np.clip(vi, 0, 399), np.clip(ui, 0, 399)] / config.edge_ramp_px, 0.0, 1.0)
            # oblique or edge texels get a tiny weight, not zero, so a texel any view sees is textured
            w = np.where(visible & (cosv > 0), np.where(cosv > config.min_cos, 1.0, 1e-3)
                         * np.clip(cosv, 1e-3, 1) ** config.angle_power * np.maximum(ramp, 1e-2), 0.0)
            c = np.zeros((len(uvp), 3))
            seen = w > 0
            c[seen] = bilinear(view.rgb, uvp[seen])
            if config.delight:
                n_cam = nrm @ T_s_from_m[:3, :3].T
                shade = np.full(len(n_cam), config.ambient)
                for ldir, inten in config.lights:
                    ld = np.asarray(ldir, dtype=np.float64)
                    shade += inten * np.clip(n_cam @ (ld / np.linalg.norm(ld)), 0.0, None)
                c = c / np.maximum(shade, 0.05)[:, None]
                shades.append(shade)
            cols.append(c)
            wts.append(w)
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
    tex = np.zeros((th, tw, 3), dtype=np.float64)
    covered = np.zeros((th, tw), dtype=bool)
    idx = np.flatnonzero(inside.ravel())
    tex.reshape(-1, 3)[idx] = C
    covered.ravel()[idx[wsum > 0]] = True
    # texels seen by no view, and the margin outside the chart, take the colour of the nearest seen texel
    tex8 = np.clip(tex, 0, 255).astype(np.uint8)
    hole = (~covered).astype(np.uint8)
    if covered.any():
        _, lab = cv2.distanceTransformWithLabels(hole, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        src = np.flatnonzero(covered.ravel())
        # labels number the zero pixels (covered texels) in scan order
        order = np.zeros(lab.max() + 1, dtype=np.int64)
        zero_lab = lab.ravel()[src]
        order[zero_lab] = src
        tex8 = tex8.reshape(-1, 3)[order[lab.ravel()]].reshape(th, tw, 3)
    # per triangle: is any of its texels seen by a view?
    seen_tri = np.zeros(len(faces), dtype=bool)
    seen_tri[tri[covered & inside]] = True
    rasterised = np.zeros(len(faces), dtype=bool)
    rasterised[tri[inside]] = True
    report = {"texture_size": [th, tw], "texel_mm": float(tstep * r_med),
              "texels_on_mesh": int(inside.sum()), "texels_unseen": int((inside & ~covered).sum()),
              "triangles_untextured": int((rasterised & ~seen_tri).sum()),
              "triangles_below_texel": int((~rasterised).sum()),
              "exposure_gains": gains, "delight_brightness": brightness,
              "texels_by_view": {n: int((w > 0).sum()) for n, w in zip(names, wts, strict=True)}}
    return TextureResult(uv=uv, texture=tex8, report=report, untextured=rasterised & ~seen_tri)
