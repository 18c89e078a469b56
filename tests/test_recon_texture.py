"""Texture stage (pipeline.recon.texture): the per-texel depth test, the harmonic inpainting of
texels no view sees, and the whole stage on an analytic surface whose views are rendered here."""

from __future__ import annotations

import numpy as np

from pipeline.geometry import Intrinsics, homogeneous, invert, rot_y
from pipeline.recon.merge import SphereGrid, grid_mesh
from pipeline.recon.texture import (
    TextureConfig,
    ViewImage,
    build_texture,
    harmonic_fill,
    occluded,
    pixel_points,
)
from pipeline.render import Renderer

K = Intrinsics.for_field_of_view(17.0)


def test_depth_test_is_one_sided_with_a_slope_tolerance() -> None:
    z = np.full(5, 900.0)
    cosv = np.array([1.0, 1.0, 1.0, 1.0, 0.3])
    # a surface 10 mm nearer hides the point; none at the pixel centre (the point's surface ends
    # within the pixel), a farther one (silhouette) or its own surface do not
    zmap = np.array([890.0, np.nan, 950.0, 899.5, 898.0])
    f_px = 2 * K.fx  # RGB pixels: 0.67 mm per pixel at 900 mm
    assert occluded(zmap, z, cosv, f_px, 1.0).tolist() == [True, False, False, False, False]
    # the oblique point's own surface 2 mm nearer at the pixel centre is within the slope term
    # (0.71 px × 0.67 mm/px × tan 72.5° ≈ 1.5 mm, + 1 mm); head-on the same 2 mm is an occluder
    assert occluded(np.array([898.0]), np.array([900.0]), np.array([1.0]), f_px, 1.0).all()


def test_harmonic_fill_follows_the_colour_gradient_on_a_stretched_chart() -> None:
    h, w = 40, 50
    i, j = np.mgrid[0:h, 0:w].astype(float)
    # texel points 1.0 mm apart across, 0.4 mm down: the fill weighs neighbours by the surface metric
    pts = np.stack([1.0 * j, 0.4 * i, 0.05 * j], -1)
    colour = np.stack([2.0 * j + 10.0, 3.0 * i, 100.0 + 0.5 * j - i], -1)
    known = np.ones((h, w), dtype=bool)
    known[10:25, 12:30] = False
    domain = np.ones((h, w), dtype=bool)
    domain[:, 45:] = False  # off the chart: neither source nor fill
    start = np.where(known[..., None], colour, 0.0)
    out = harmonic_fill(start, known, domain, pts)
    # a colour linear on the surface is harmonic: recovered exactly, not copied from the border
    assert np.abs(out - colour)[~known].max() < 1e-6
    assert np.array_equal(out[known], colour[known])
    # a patch with no seen texel next to it keeps a finite colour (the nearest seen one)
    known2 = known.copy()
    known2[:, 40:45] = False
    out2 = harmonic_fill(np.where(known2[..., None], colour, 0.0), known2, domain & (j < 41), pts)
    assert np.all(np.isfinite(out2))


def fin_grid() -> SphereGrid:
    """A sphere cap (r 90 mm) with a 25 mm high fin along ψ at φ = 0: it hides the cap behind it."""
    step = 0.008
    phi = -0.7 + step * np.arange(176)
    psi = 0.5 - step * np.arange(126)
    P, _ = np.meshgrid(phi, psi)
    rad = 90.0 + 25.0 * np.exp(-0.5 * (P / 0.05) ** 2)
    return SphereGrid(np.zeros(3), -0.7, 0.5, step, rad, np.ones_like(rad), np.zeros(rad.shape, dtype=bool))


def pattern(v: np.ndarray) -> np.ndarray:
    """A smooth colour (0-1) of the model-frame position."""
    return np.stack([0.5 + 0.3 * np.sin(v[:, 0] / 9.0), 0.5 + 0.3 * np.cos(v[:, 1] / 7.0),
                     0.4 + 0.2 * np.sin((v[:, 0] + v[:, 1]) / 13.0)], axis=1)


def test_every_triangle_a_view_sees_gets_its_colour_and_the_rest_is_inpainted() -> None:
    g = fin_grid()
    v, f, _ = grid_mesh(g)
    f = f.astype(np.int64)
    cols = pattern(v)
    ren = Renderer(400, 400)
    views, seen_in_render = [], np.zeros(len(f), dtype=bool)
    try:
        # one oblique view only (the scanner 1000 mm out on +Z, turned 55° about the vertical):
        # the cap behind the fin is hidden from it
        T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
            rot_y(55.0), np.zeros(3))
        rr = ren.render(v, f, K.rgb(), T_cam_from_mesh=T_s_m, colors=cols, normals=np.zeros_like(v),
                        outputs=("albedo", "tri_id"))
        assert rr.albedo is not None and rr.tri_id is not None
        seen_in_render[rr.tri_id[rr.tri_id >= 0]] = True
        views.append(ViewImage("front", rr.albedo, invert(T_s_m)))
    finally:
        ren.release()
    cfg = TextureConfig(delight=False, exposure=False)
    tr = build_texture(v, f, g, views, K, cfg)
    # a triangle whose surface covers a pixel centre of the image is seen: it is never inpainted
    assert not np.any(tr.inpainted & seen_in_render)
    # the hidden side of the fin is inpainted, and reported with its area
    assert tr.report["triangles_inpainted"] == int(tr.inpainted.sum()) > 100
    assert float(tr.report["inpainted_area_mm2"]) > 50.0  # type: ignore[arg-type]
    # colours: the seen triangles carry the image's colour, the inpainted ones a smooth fill within
    # the range of the colours around them
    h, w = tr.texture.shape[:2]
    uv = tr.uv[f].mean(axis=1)
    px = tr.texture[np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1),
                    np.clip((uv[:, 0] * w).astype(int), 0, w - 1)].astype(float)
    want = 255.0 * cols[f].mean(axis=1)
    err = np.abs(px - want).max(axis=1)
    good = seen_in_render & ~tr.inpainted
    assert np.median(err[good]) < 4.0
    # the fill is harmonic: no colour beyond those of the seen texels it grows from
    lo, hi = px[~tr.inpainted].min(axis=0), px[~tr.inpainted].max(axis=0)
    assert np.all((px[tr.inpainted] >= lo) & (px[tr.inpainted] <= hi))


def test_texel_normals_are_smooth_across_triangle_edges() -> None:
    from pipeline.recon.merge import rasterize_on_grid
    from pipeline.recon.texture import atlas_uv, smooth_normals

    step = 0.03  # coarse triangles (2.7 mm) on a sphere of 90 mm: facets of up to 1.2°
    rad = np.full((30, 40), 90.0)
    g = SphereGrid(np.zeros(3), -0.6, 0.45, step, rad, np.ones_like(rad), np.zeros(rad.shape, dtype=bool))
    v, f, _ = grid_mesh(g)
    f = f.astype(np.int64)
    size = (120, 160)
    uv, phi0, psi0, tstep = atlas_uv(v, g, size)
    ren = Renderer(size[1], size[0])
    try:
        _, _, tri = rasterize_on_grid(ren, v, f, np.zeros(len(v)), g.centre, phi0, psi0, tstep, 150.0)
    finally:
        ren.release()
    inside = tri >= 0
    n = smooth_normals(v, f, uv, tri, inside)
    # the true normal at a texel is radial: texel direction from the sphere's centre
    Phi = phi0 + tstep * np.arange(size[1])[None, :]
    Psi = psi0 - tstep * np.arange(size[0])[:, None]
    d = np.stack(np.broadcast_arrays(np.cos(Psi) * np.sin(Phi), np.sin(Psi), np.cos(Psi) * np.cos(Phi)), -1)
    ang = np.degrees(np.arccos(np.clip(np.sum(n * d, -1)[inside], -1.0, 1.0)))
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    ang_face = np.degrees(np.arccos(np.clip(np.sum(fn[tri[inside]] * d[inside], -1), -1.0, 1.0)))
    assert inside.sum() > 10000
    # facets of 0.7° (median) gone; what remains is at the border, where vertex normals are one-sided
    assert np.median(ang) < 0.05 and np.percentile(ang, 90) < 0.3
    assert np.median(ang_face) > 0.5


def test_pixel_points_lie_on_the_triangles_a_render_shows_at_those_pixels() -> None:
    """The points a view's pixel centres show on chosen triangles (how a triangle none of whose texels
    is seen gets its colour): on each triangle's plane, inside it, projecting back to a pixel centre."""
    g = fin_grid()
    v, f, _ = grid_mesh(g)
    f = f.astype(np.int64)
    T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
        rot_y(55.0), np.zeros(3))
    ren = Renderer(400, 400)
    try:
        rr = ren.render(v, f, K.rgb(), T_cam_from_mesh=T_s_m, normals=np.zeros_like(v), outputs=("tri_id",))
    finally:
        ren.release()
    assert rr.tri_id is not None
    shown = np.unique(rr.tri_id[rr.tri_id >= 0])
    wanted = np.zeros(len(f), dtype=bool)
    wanted[shown[::7]] = True
    q, t = pixel_points(rr.tri_id, wanted, v, f, invert(T_s_m), K.rgb())
    assert len(q) > 100 and wanted[t].all() and set(t.tolist()) == set(shown[::7].tolist())
    a, b, c = v[f[t, 0]], v[f[t, 1]], v[f[t, 2]]
    n = np.cross(b - a, c - a)
    assert np.abs(np.sum((q - a) * n, axis=1) / np.linalg.norm(n, axis=1)).max() < 1e-6
    # barycentric coordinates within the triangle (a pixel centre it covers)
    m = np.stack([b - a, c - a], axis=2)
    mt = np.transpose(m, (0, 2, 1))
    w = np.linalg.solve(mt @ m, (mt @ (q - a)[:, :, None]))[..., 0]
    assert w.min() > -0.01 and w.sum(axis=1).max() < 1.01  # the rasteriser rounds at edges
    ps = q @ T_s_m[:3, :3].T + T_s_m[:3, 3]
    K2 = K.rgb()
    uv = np.stack([K2.fx * ps[:, 0] / ps[:, 2] + K2.cx, K2.fy * ps[:, 1] / ps[:, 2] + K2.cy], axis=1)
    assert np.abs(uv - np.rint(uv)).max() < 1e-6
