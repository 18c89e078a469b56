"""Each reconstruction stage as a pure function on analytic data (planes, spheres, bowls)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from pipeline.face_model import FaceModel
from pipeline.geometry import Intrinsics, apply, homogeneous, rot_y
from pipeline.gltf import build_glb
from pipeline.recon import cache
from pipeline.recon.edit import (
    EditConfig,
    boundary_components,
    boundary_loops,
    close_small_loops,
    drop_small_components,
    edit_grid,
    fair_fill,
    occluding_rim,
    rim_quadrics,
)
from pipeline.recon.freespace import FreeSpaceConfig, free_space_violations, remove_free_space_spikes
from pipeline.recon.merge import MergeConfig, SphereGrid, grid_mesh, merge_views
from pipeline.recon.metrics import MeshDistance
from pipeline.recon.rangemesh import RangeMeshConfig, range_to_mesh
from pipeline.recon.reduce import ReduceConfig, exact_distances, reduce_mesh, reduction_error
from pipeline.recon.register import (
    RegistrationConfig,
    click_jacobian,
    kabsch,
    landmarks_3d,
    powell_landmarks,
    prepare_icp_view,
    rotation_angle_deg,
    rotvec_T,
    sample_grid,
    sample_quadrics,
    solve_landmarks,
)
from pipeline.recon.run import ConfigError, config_from_dict
from pipeline.recon.spikes import SpikeConfig, doubtful_mesh, edge_samples, remove_spikes

K = Intrinsics.for_field_of_view(17.0)


def sphere_depth(radius: float = 90.0, centre_z: float = 1000.0) -> np.ndarray:
    v, u = np.mgrid[0:200, 0:200].astype(float)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, centre_z])
    b = d @ c
    disc = b * b - (c @ c - radius * radius)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(np.where(disc > 0, disc, np.nan))
    return t * d[..., 2]


def test_range_mesh_does_not_bridge_a_depth_jump() -> None:
    z = np.full((200, 200), 900.0)
    z[:, 100:] = 960.0  # a 60 mm step between columns 99 and 100
    z[50:60, 50:60] = np.nan
    m = range_to_mesh(z, K, RangeMeshConfig())
    cols = np.arange(200 * 200).reshape(200, 200) % 200
    fc = cols.ravel()[m.faces]
    assert not np.any((fc.min(1) <= 99) & (fc.max(1) >= 100))
    assert len(m.faces) > 2 * 190 * 190 - 400
    # normals face the scanner, confidence is zero on the hole and grows away from it
    assert np.nanmax(m.normals[:, :95, 2]) < -0.99
    assert m.confidence[55, 55] == 0.0 and m.confidence[55, 49] < m.confidence[55, 40]


def spiked_sphere(rate: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sphere's depth with 0.1 mm noise and spikes as a stripe scanner makes them: 1-4 mm
    towards the scanner along the ray. Returns (true depth, measured depth, spike mask)."""
    rng = np.random.default_rng(seed)
    z = sphere_depth()
    zn = z + rng.normal(0, 0.1, z.shape)
    spikes = (rng.random(z.shape) < rate) & np.isfinite(z)
    zn[spikes] -= rng.uniform(1.0, 4.0, spikes.sum())
    return z, zn, spikes


def test_spikes_removed_on_a_sphere() -> None:
    z, zn, spikes = spiked_sphere(0.01)
    r = remove_spikes(range_to_mesh(zn, K, RangeMeshConfig()), RangeMeshConfig(), SpikeConfig())
    good = np.isfinite(z) & ~spikes
    assert ((r.removed | r.excluded) & spikes).sum() / spikes.sum() >= 0.99
    assert (r.removed & good).sum() / good.sum() < 0.01
    fixed = np.isfinite(r.mesh.points[..., 2]) & spikes & r.removed
    assert np.sqrt(np.mean((r.mesh.points[..., 2][fixed] - z[fixed]) ** 2)) < 0.2  # refilled on the surface
    assert r.refilled + r.deleted == r.removed.sum()


def test_spike_test_is_one_sided() -> None:
    """A sample *behind* its surface is never a spike (a stripe scanner's spikes only come forward),
    while the same displacement forward is."""
    z = sphere_depth()
    zn = z.copy()
    zn[100, 60] += 2.0
    zn[100, 140] -= 2.0
    r = remove_spikes(range_to_mesh(zn, K, RangeMeshConfig()), RangeMeshConfig(), SpikeConfig())
    assert not r.removed[100, 60] and r.removed[100, 140]


def test_spike_runs_and_hole_borders() -> None:
    """Spikes in runs of adjacent samples (as along an edge) do not hide each other, and a spike on
    the border of a hole (one-sided neighbourhood) is found from the side that exists."""
    z = sphere_depth()
    rng = np.random.default_rng(5)
    zn = z + rng.normal(0, 0.1, z.shape)
    zn[80:90, 120:150] = np.nan  # a hole
    run = np.zeros(z.shape, dtype=bool)
    run[110, 70:74] = True  # four adjacent spikes along a row
    run[90, 125:150:4] = True  # spikes on the hole's lower border, one-sided neighbourhoods
    zn[run] -= 1.5
    r = remove_spikes(range_to_mesh(zn, K, RangeMeshConfig()), RangeMeshConfig(), SpikeConfig())
    assert (r.removed | r.excluded)[run].all()
    good = np.isfinite(zn) & ~run
    assert (r.removed & good).sum() / good.sum() < 0.005


def test_spikes_in_a_one_pixel_groove_next_to_an_edge() -> None:
    """A spike inside a one-pixel groove (as the lip slit) looks like the surface around it to a 5×5
    fit; along the groove it does not. Next to an edge (here a hole, found from the range image)
    the crease test finds it, and flags no good sample the 5×5 test did not."""
    z = sphere_depth()
    rng = np.random.default_rng(7)
    zn = z + rng.normal(0, 0.05, z.shape)
    zn[60:100, 100] += 2.0  # a groove one column wide, 2 mm deep
    zn[60:100, 110] -= 1.5  # a ridge one column wide, 1.5 mm high (good samples)
    zn[75:90, 101:110] = np.nan  # a hole between them
    edge = edge_samples(zn, SpikeConfig().edge_jump_mm)
    assert edge[80, 100] and edge[80, 110] and not edge[65, 100] and not edge[80, 97]
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[[78, 84, 88], 100] = True  # beside the hole, in the groove
    zn[spikes] -= 1.2
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    plain = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(crease_mm=np.inf))
    assert not (plain.removed | plain.excluded)[spikes].all()  # the 5×5 fit alone misses them
    r = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig())
    assert (r.removed | r.excluded)[spikes].all()
    # the crease test adds no good sample (the ridge itself looks like a run of spikes to the 5×5
    # fit as well, with or without it)
    assert not (r.removed & ~plain.removed & ~spikes).any()


def test_powell_matches_closed_form() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(scale=40.0, size=(9, 3))
    T = homogeneous(rot_y(7.0) @ homogeneous(np.eye(3), np.zeros(3))[:3, :3], np.array([3.0, -2.0, 5.0]))
    dst = apply(T, src) + rng.normal(scale=0.5, size=src.shape)
    M, info = powell_landmarks(src, dst)
    Kb = kabsch(src, dst)
    assert info["converged"]
    assert rotation_angle_deg(M[:3, :3] @ Kb[:3, :3].T) < 1e-3
    assert np.abs(M[:3, 3] - Kb[:3, 3]).max() < 1e-2
    assert rotation_angle_deg(M[:3, :3] @ T[:3, :3].T) < 0.5


def test_click_jacobian_runs_along_an_oblique_surface() -> None:
    """A plane turned 60° about the vertical: a one-pixel click error moves the point 2× further
    along u than a facing plane would, and never off the plane."""
    f_rgb = np.array([2 * K.fx, 2 * K.fy])
    p = np.array([0.0, 0.0, 900.0])
    J0 = click_jacobian(p, np.array([0.0, 0.0, -1.0]), f_rgb)
    np.testing.assert_allclose(np.linalg.norm(J0, axis=0), 900.0 / f_rgb, rtol=1e-9)
    n = np.array([np.sin(np.radians(60.0)), 0.0, -np.cos(np.radians(60.0))])
    J = click_jacobian(p, n, f_rgb)
    np.testing.assert_allclose(n @ J, 0.0, atol=1e-12)
    assert np.linalg.norm(J[:, 0]) == pytest.approx(2.0 * 900.0 / f_rgb[0], rel=1e-9)
    assert np.linalg.norm(J[:, 1]) == pytest.approx(900.0 / f_rgb[1], rel=1e-9)


def test_landmark_prior_and_mahalanobis_weights() -> None:
    """The Mahalanobis form of Eq. 1: a landmark known only across its normal constrains only that
    direction; the turntable prior pulls the solution towards the turntable pose (M = I)."""
    rng = np.random.default_rng(5)
    src = rng.normal(0, 30, (12, 3))
    T_true = rotvec_T(np.array([0.0, 0.01, 0.0, 1.0, 0.0, 0.0]), src.mean(0))
    dst = apply(T_true, src)
    M, _ = powell_landmarks(src, dst, np.repeat(np.eye(3)[None], len(src), 0))
    assert rotation_angle_deg(M[:3, :3] @ T_true[:3, :3].T) < 1e-4
    # a strong prior (σ 0.01°, 0.01 mm) holds the correction at ≈ 0; no prior leaves the landmarks' answer
    strong = np.array([1 / np.radians(0.01) ** 2] * 3 + [1e4] * 3)
    Mp, _ = powell_landmarks(src, dst, np.repeat(np.eye(3)[None], len(src), 0), strong)
    c = src.mean(0)
    assert rotation_angle_deg(Mp[:3, :3]) < 0.05 and np.linalg.norm(apply(Mp, c[None])[0] - c) < 0.05
    # residuals weighted (almost) only along z: an x shift of dst changes nothing
    Wz = np.repeat(np.diag([1e-9, 1e-9, 1.0])[None], len(src), 0)
    Mz, _ = powell_landmarks(src, dst + np.array([5.0, 0.0, 0.0]), Wz)
    Mt, _ = powell_landmarks(src, dst, Wz)
    assert np.allclose(Mz[:3, :3], Mt[:3, :3], atol=1e-3)


def test_a_landmark_off_by_more_than_its_covariance_loses_its_weight() -> None:
    """Landmarks uncertain by 1 mm along the surface (x, y) and 0.1 mm across it (z), one of them
    3 mm off across the surface: inside the 6 mm consensus, so only the Mahalanobis reweighting
    (Tukey on each landmark's Mahalanobis distance) can discount it."""
    rng = np.random.default_rng(11)
    n = 30
    src = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.normal(0, 10, n)]) + [0.0, 0.0, 900.0]
    T_true = rotvec_T(np.array([0.004, -0.006, 0.002, 0.5, -0.3, 0.2]), src.mean(0))
    cov = np.diag([1.0, 1.0, 0.01])
    dst = apply(T_true, src) + rng.multivariate_normal(np.zeros(3), cov, n)
    dst[0, 2] += 3.0  # 30 σ across the surface
    W = np.repeat(np.linalg.inv(cov)[None], n, 0)
    keep = np.ones(n, dtype=bool)
    # the answer without the bad landmark, which the reweighting should come back to
    M_without = solve_landmarks(src[1:], dst[1:], W[1:], RegistrationConfig(landmark_loss="none"), keep[1:],
                                prior_on=False)[0]
    off = {}
    for loss in ("none", "tukey"):
        M, info, _, _, _, robust = solve_landmarks(src, dst, W, RegistrationConfig(landmark_loss=loss), keep,
                                                   prior_on=False)
        assert info["converged"]
        off[loss] = rotation_angle_deg(M[:3, :3] @ M_without[:3, :3].T)
        if loss == "tukey":
            assert robust[0] == 0.0 and robust[1:].min() > 0.3, robust
        else:
            assert np.all(robust == 1.0)
    # the inliers keep Tukey weights of 0.3-1, so not the same answer, but near it
    assert off["none"] > 0.1 and off["tukey"] < 0.25 * off["none"], off


def test_the_reweighting_keeps_no_set_that_leaves_the_rotation_undetermined() -> None:
    """Six landmarks on a line fit exactly; four more, off it, are 4 mm (40 σ) off across the
    surface in a pattern no rigid motion follows. Tukey would keep only the line, about which the
    rotation is free, so the reweighting stops at the unweighted answer."""
    line = np.array([[x, 0.0, 900.0] for x in (0.0, 12.0, 24.0, 36.0, 48.0, 60.0)])
    others = np.array([[10.0, 40.0, 905.0], [50.0, -40.0, 895.0], [20.0, -30.0, 890.0], [40.0, 30.0, 900.0]])
    src = np.vstack([line, others])
    dst = src.copy()
    dst[6:, 2] += [4.0, 4.0, -4.0, -4.0]
    W = np.repeat(np.linalg.inv(np.diag([1.0, 1.0, 0.01]))[None], len(src), 0)
    keep = np.ones(len(src), dtype=bool)
    M0 = solve_landmarks(src, dst, W, RegistrationConfig(landmark_loss="none"), keep, prior_on=False)[0]
    r = apply(M0, src) - dst
    assert np.all(np.sqrt(np.einsum("ni,nij,nj->n", r, W, r))[6:] > RegistrationConfig().landmark_loss_c)
    M, info, _, _, _, robust = solve_landmarks(src, dst, W, RegistrationConfig(), keep, prior_on=False)
    assert info["converged"] and np.all(robust == 1.0)
    np.testing.assert_allclose(M, M0, atol=1e-9)


def test_the_median_witness_keeps_to_its_side_of_a_depth_step() -> None:
    """The 3×3 median the spike gates compare with takes only neighbours within ``edge_jump_mm`` of
    the sample: a spike 1 mm in front of a far surface, in a one-pixel gap of a nearer one (a
    silhouette), stands in front of its own surface's median, not 9 mm behind the nearer one's."""
    from pipeline.recon.spikes import _median3

    z = np.full((7, 7), 1000.0)
    z[:, 2] = z[:, 4] = 990.0  # the nearer surface on both sides of column 3
    z[3, 3] = 999.0  # the spike on the far one
    med = _median3(z, z, SpikeConfig().edge_jump_mm)
    assert med[3, 3] == 1000.0 and med[3, 2] == 990.0
    assert _median3(z, z, np.inf)[3, 3] == 990.0  # all neighbours: the nearer surface's
    flat = np.full((5, 5), 1000.0)
    assert np.array_equal(_median3(flat, flat, 3.0), flat)


def test_doubtful_samples_are_the_confirmed_removals_beside_a_hole() -> None:
    """A removed sample the re-scan agrees with is doubtful where the fits that judged it extrapolate
    (beside a missing sample): out of the surface, but kept as the surface it would make. Away from
    a hole, or with no re-scan, no removal is doubtful."""
    z = sphere_depth()
    zn = z + np.random.default_rng(3).normal(0, 0.05, z.shape)
    zn[80:90, 120:150] = np.nan
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[90, 125:150:4] = True  # on the hole's lower border
    spikes[120, 60:90:6] = True  # far from any hole
    zn[spikes] -= 1.5
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    r = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), confirmed=np.isfinite(zn),
                      leaning=np.zeros(z.shape, dtype=bool))
    assert r.removed[spikes].all()
    assert r.doubtful[90, 125:150:4].all() and not r.doubtful[120].any()
    assert not (r.doubtful & ~r.removed).any()
    assert not remove_spikes(mesh, RangeMeshConfig(), SpikeConfig()).doubtful.any()
    d = doubtful_mesh(r.mesh, mesh.points, r.doubtful, RangeMeshConfig())
    assert len(d.faces) and r.doubtful.ravel()[d.faces].any(axis=1).all()
    assert np.array_equal(d.points[r.doubtful], mesh.points[r.doubtful])


def test_a_patch_leans_on_doubtful_data_in_a_hole_but_never_grows_past_the_border() -> None:
    """Doubtful data (a 2 mm bump the rim cannot predict) shapes a small interior hole's patch,
    softly; with its weight 0 the patch is the fairing's alone; in a hole larger than
    ``doubtful_max_mm2`` it is not used; beyond the measured border it adds no cell."""
    y, x = np.mgrid[-40:41, -40:41].astype(float)
    truth = 100.0 + 0.01 * (x * x + y * y) + 2.0 * np.exp(-(x * x + y * y) / 20.0)
    outside = np.abs(x) > 35

    def edited(hole: np.ndarray, config: EditConfig) -> np.ndarray:
        rad = np.where(hole | outside, np.nan, truth)
        dr = np.where(hole | outside, truth, np.nan)
        g = SphereGrid(np.zeros(3), -0.4, 0.4, 0.01, rad, np.where(np.isfinite(rad), 1.0, 0.0),
                       np.zeros(rad.shape, bool), doubtful_radius=dr,
                       doubtful_weight=np.where(np.isfinite(dr), 0.2, 0.0))
        e = edit_grid(g, 1.0, config).grid
        assert e.filled[hole].all() and np.isnan(e.radius[outside]).all()
        return np.asarray(e.radius)

    hole = x * x + y * y < 8**2  # 197 cells of 1 mm²
    err = {w: float(np.sqrt(np.mean((edited(hole, EditConfig(doubtful_data_weight=w))[hole] - truth[hole]) ** 2)))
           for w in (100.0, 0.0)}
    assert err[100.0] < 0.1 < 0.5 < err[0.0], err
    large = x * x + y * y < 11**2  # 373 cells
    assert np.array_equal(edited(large, EditConfig()), edited(large, EditConfig(doubtful_data_weight=0.0)),
                          equal_nan=True)
    assert not np.array_equal(edited(large, EditConfig(doubtful_max_mm2=400.0)), edited(large, EditConfig()),
                              equal_nan=True)


def test_fair_fill_follows_curvature() -> None:
    y, x = np.mgrid[-40:41, -40:41].astype(float)
    r = 100.0 + 0.01 * (x * x + 2 * y * y)  # a curved bowl, radius in mm
    hole = x * x + y * y < 12**2
    filled = fair_fill(np.where(hole, np.nan, r), hole)
    assert np.abs(filled[hole] - r[hole]).max() < 0.05


def test_fair_fill_tension_keeps_quadrics_and_damps_rim_noise() -> None:
    """The membrane term acts relative to the rim's quadric: a hole in a curved bowl is still filled
    exactly, while the slope noise of a noisy rim (σ 0.1 mm) is carried less far into the hole."""
    y, x = np.mgrid[-40:41, -40:41].astype(float)
    r = 100.0 + 0.01 * (x * x + 2 * y * y)
    hole = x * x + y * y < 15**2
    tension = 1.0 / 9.0  # EditConfig.tension_mm = 3 at a 1 mm grid
    assert np.abs(fair_fill(np.where(hole, np.nan, r), hole, tension=tension)[hole] - r[hole]).max() < 1e-3
    # a plain membrane would flatten the bowl by millimetres: the quadric base is what keeps it
    assert np.abs(rim_quadrics(np.where(hole, np.nan, r), hole)[hole] - r[hole]).max() < 1e-6
    err: dict[float, list[float]] = {0.0: [], tension: []}
    for seed in range(5):
        noisy = r + np.random.default_rng(seed).normal(0.0, 0.1, r.shape)
        for t in err:
            f = fair_fill(np.where(hole, np.nan, noisy), hole, tension=t)
            err[t].append(float(np.sqrt(np.mean((f[hole] - r[hole]) ** 2))))
    assert np.mean(err[tension]) < 0.85 * np.mean(err[0.0]), err


def test_occluding_rim_lets_a_cavity_patch_drop() -> None:
    """A small hole below a rim that falls steeply into it (1.5 mm per cell, the nose's underside
    over a nostril) is filled at the level of its other sides (the cavity floor), not by continuing
    the falling slope; a larger hole, and a rim falling gently, keep every rim cell."""
    i = np.arange(40, dtype=float)[:, None] * np.ones((1, 40))
    r = np.where(i < 10, 100.0 + 1.5 * (10 - i), 100.0)
    hole = np.zeros_like(r, dtype=bool)
    hole[10:14, 10:30] = True
    cut = np.where(hole, np.nan, r)
    rim = occluding_rim(cut, hole, 1.0, 300)
    assert rim[9, 10:30].all() and rim.sum() == 20  # only the falling rim above the hole
    assert not occluding_rim(cut, hole, 1.0, 79).any()  # the hole has 80 cells
    assert not occluding_rim(cut, hole, 2.0, 300).any()  # a fall of 1.5 mm per cell is below 2
    plain = fair_fill(cut, hole, tension=1 / 9)
    released = np.where(rim, r, fair_fill(np.where(rim, np.nan, cut), hole, tension=1 / 9,
                                          fit_exclude=ndimage.binary_dilation(rim, iterations=3)))
    # away from the corners (where the truth itself has a crease) the patch lies on the floor; the
    # thin plate carries the fall 0.58 mm into the hole
    inner = (slice(10, 14), slice(12, 28))
    assert np.abs(released[inner] - 100.0).max() < 0.15 < 0.5 < np.abs(plain[inner] - 100.0).max()
    assert np.sqrt(np.mean((released[hole] - 100.0) ** 2)) < 0.75 * np.sqrt(np.mean((plain[hole] - 100.0) ** 2))
    assert np.array_equal(released[~hole], r[~hole])
    # a pit whose rim falls into it on every side keeps its whole rim (the patch stays anchored)
    y, x = np.mgrid[-20:21, -20:21].astype(float)
    cone = 100.0 + 1.5 * np.maximum(np.abs(x), np.abs(y))
    pit = np.maximum(np.abs(x), np.abs(y)) <= 3
    assert not occluding_rim(np.where(pit, np.nan, cone), pit, 1.0, 300).any()


def test_grid_mesh_and_small_loops() -> None:
    rad = np.full((40, 60), 100.0)
    rad[20, 30] = np.nan
    g = SphereGrid(np.zeros(3), -0.3, 0.2, 0.01, rad, np.ones_like(rad), np.zeros(rad.shape, bool))
    v, f, _ = grid_mesh(g)
    assert len(boundary_components(f, len(v))) == 2
    v2, f2, n, fanned = close_small_loops(v, f)
    assert n == 1 and fanned == 0 and len(boundary_components(f2, len(v2))) == 1
    # new triangles face outwards like the rest
    nrm = np.cross(v2[f2[:, 1]] - v2[f2[:, 0]], v2[f2[:, 2]] - v2[f2[:, 0]])
    assert np.all(np.sum(nrm * v2[f2].mean(1), axis=1) > 0)


def test_small_loops_through_a_shared_corner_stay_manifold() -> None:
    """Two holes touching at one vertex (one boundary walk passes it twice) close as two fans: every
    edge in at most two triangles, every directed edge once (seed 3's nostril gave four on one edge)."""
    n = 9
    y, x = np.mgrid[0:n, 0:n].astype(float)
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    drop = {(idx[3, 3], idx[3, 4], idx[4, 4]), (idx[4, 4], idx[5, 5], idx[5, 4])}  # share only (4, 4)
    f = np.array([t for t in tris.tolist() if tuple(t) not in drop], dtype=np.int64)
    assert len(f) == len(tris) - 2
    for order in (f, f[::-1]):  # either walk order at the shared corner
        # the walk turns at the corner so each loop keeps to one hole (without the turn rule one
        # order walked both as one six-vertex loop)
        assert sorted(len(lp) for lp in boundary_loops(order, v)[1:]) == [3, 3]
        v2, f2, closed, fanned = close_small_loops(v, order)
        assert closed == 2 and fanned == 0
        und = np.sort(np.concatenate([f2[:, [0, 1]], f2[:, [1, 2]], f2[:, [2, 0]]]), axis=1)
        assert np.unique(und, axis=0, return_counts=True)[1].max() == 2
        directed = np.concatenate([f2[:, [0, 1]], f2[:, [1, 2]], f2[:, [2, 0]]])
        assert np.unique(directed, axis=0, return_counts=True)[1].max() == 1
        assert len(boundary_components(f2, len(v2))) == 1


def test_merge_two_views_of_a_sphere_is_one_layer() -> None:
    rng = np.random.default_rng(1)
    cfg = RangeMeshConfig()
    z = sphere_depth()
    meshes, poses = {}, {}
    for name, ang in (("front", 0.0), ("right45", 30.0)):
        # the same sphere seen from a rotated scanner: sphere centred on the axis at 1000 mm
        meshes[name] = range_to_mesh(z + rng.normal(0, 0.05, z.shape), K, cfg)
        T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
            rot_y(ang), np.zeros(3))
        poses[name] = np.linalg.inv(T_s_m)
    mr = merge_views(meshes, poses, MergeConfig(centre_back_mm=70.0))
    v, f, _ = grid_mesh(mr.grid)
    d = np.abs(np.linalg.norm(v, axis=1) - 90.0)
    assert np.sqrt(np.mean(d**2)) < 0.05 and d.max() < 0.5
    assert mr.report["cells_by_view_count"]["2"] > 1000


def test_merge_keeps_doubtful_data_apart_where_no_view_measured() -> None:
    """A view's doubtful samples become the grid's doubtful data only in cells no view measured, on
    the surface they sample; the measured grid is the same with or without them."""
    cfg = RangeMeshConfig()
    z = sphere_depth()
    hole = np.zeros(z.shape, dtype=bool)
    hole[95:105, 95:105] = True
    full = range_to_mesh(z, K, cfg)
    cut = range_to_mesh(np.where(hole, np.nan, z), K, cfg)
    poses = {"front": np.linalg.inv(homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])))}
    plain = merge_views({"front": cut}, poses, MergeConfig(centre_back_mm=70.0)).grid
    mr = merge_views({"front": cut}, poses, MergeConfig(centre_back_mm=70.0),
                     {"front": doubtful_mesh(cut, full.points, hole, cfg)})
    g = mr.grid
    assert g.doubtful_radius is not None and g.doubtful_weight is not None
    has = np.isfinite(g.doubtful_radius)
    assert has.sum() > 50 and not (has & np.isfinite(g.radius)).any() and (g.doubtful_weight[has] > 0).all()
    assert np.array_equal(g.radius, plain.radius, equal_nan=True)
    p = g.centre + g.doubtful_radius[has][:, None] * g.directions()[has]
    assert np.abs(np.linalg.norm(p, axis=1) - 90.0).max() < 0.1
    assert mr.report["cells_with_doubtful_data"] == int(has.sum())


def test_reduction_keeps_shape_and_border() -> None:
    y, x = np.mgrid[-50:51, -50:51].astype(float)
    zz = 5.0 * np.exp(-(x * x + y * y) / 200.0)
    v = np.stack([x.ravel(), y.ravel(), zz.ravel()], 1)
    idx = np.arange(101 * 101).reshape(101, 101)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    r = reduce_mesh(v, f, ReduceConfig(reduction=0.7))
    assert abs(r.report["reduction"] - 0.7) < 0.02
    e = reduction_error(v, f, r.vertices, r.faces)
    assert e["rms_mm"] < 0.1 and e["border_moved_max_mm"] == 0.0
    # adaptive: the curved bump keeps smaller triangles than the flat surround
    tri = r.vertices[r.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rc = np.linalg.norm(tri.mean(1)[:, :2], axis=1)
    assert area[rc < 12].mean() < 0.5 * area[(rc > 30) & (rc < 45)].mean()


def grid_surface(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 1 mm grid (101×101) with heights z (mm) as a triangle mesh."""
    y, x = np.mgrid[-50:51, -50:51].astype(float)
    idx = np.arange(101 * 101).reshape(101, 101)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1), f


def test_reduction_repair_holds_the_hausdorff_bound() -> None:
    """Fine ripples on a bump: plain quadric decimation leaves places further than 0.1 mm from the
    full mesh; the repair holds the full triangles there and the whole mesh meets the bound."""
    y, x = np.mgrid[-50:51, -50:51].astype(float)
    v, f = grid_surface(5.0 * np.exp(-(x * x + y * y) / 200.0) + 0.15 * np.sin(1.3 * x) * np.cos(0.9 * y))
    plain = reduce_mesh(v, f, ReduceConfig(max_error_mm=0.0))
    e0 = reduction_error(v, f, plain.vertices, plain.faces)
    assert float(e0["hausdorff_mm"]) > 0.12  # type: ignore[arg-type]
    r = reduce_mesh(v, f, ReduceConfig(max_error_mm=0.1))
    e = reduction_error(v, f, r.vertices, r.faces)
    assert float(e["hausdorff_mm"]) <= 0.1  # type: ignore[arg-type]
    assert abs(r.report["reduction"] - 0.7) < 0.015 and r.report["held_faces"] > 0  # type: ignore[operator]
    assert float(r.report["max_error_mm"]) <= 0.1  # type: ignore[arg-type]
    assert e["border_moved_max_mm"] == 0.0
    # one manifold surface with the input's single border (the held triangles are welded back in)
    assert len(boundary_components(r.faces, len(r.vertices))) == 1
    tri = r.vertices[r.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (n[:, 2] < 0).all()  # no flipped triangle (the grid's normals point to −z)


def test_exact_distance_finds_a_large_triangle_with_a_far_centroid() -> None:
    """Next to many small triangles, the nearest centroids all belong to them; the point lies on a
    large triangle whose centroid is far away. The exact search finds it (brute force agrees)."""
    rng = np.random.default_rng(3)
    big = np.array([[0.0, 0, 0], [60, 0, 0], [0, 60, 0]])
    small = rng.uniform(-8, -1, (200, 1, 3)) * np.array([1.0, 1.0, 0.0]) + rng.normal(0, 0.3, (200, 3, 3))
    v = np.concatenate([big, small.reshape(-1, 3)])
    f = np.arange(len(v)).reshape(-1, 3)
    pts = np.array([[0.5, 0.5, 0.2], [1.0, 3.0, -0.4], [20.0, 20.0, 1.0]])
    md = MeshDistance(v, f, k=4)
    quick = md.distance(pts)
    d, tri = exact_distances(md, pts, quick)
    np.testing.assert_allclose(d, [0.2, 0.4, 1.0], atol=1e-9)
    assert (tri == 0).all() and quick[0] > 1.0  # the quick search alone is far off


def test_mesh_distance_exact_on_a_triangle() -> None:
    md = MeshDistance(np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]]), np.array([[0, 1, 2]]))
    d = md.distance(np.array([[2.0, 2, 3], [-3.0, -4, 0], [6.0, 6, 0]]))
    np.testing.assert_allclose(d, [3.0, 5.0, np.sqrt(2.0)], atol=1e-9)


def test_cache_key_and_round_trip(tmp_path: Path) -> None:
    k1 = cache.stage_key("merge", MergeConfig(), {"registration": "abc"})
    assert k1 == cache.stage_key("merge", MergeConfig(), {"registration": "abc"})
    assert k1 != cache.stage_key("merge", MergeConfig(spacing_mm=0.9), {"registration": "abc"})
    assert k1 != cache.stage_key("merge", MergeConfig(), {"registration": "abd"})
    m = range_to_mesh(sphere_depth(), K, RangeMeshConfig())
    cache.save(tmp_path / "x.npz", m)
    back = cache.load(tmp_path / "x.npz")
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_array_equal(np.isnan(back.points), np.isnan(m.points))


def test_config_errors_name_the_parameter() -> None:
    assert config_from_dict({"reduce": {"reduction": 0.6}}).reduce.reduction == 0.6
    with pytest.raises(ConfigError, match="unknown config section 'reduc'"):
        config_from_dict({"reduc": {}})
    with pytest.raises(ConfigError, match="reduce.reduction must be a float"):
        config_from_dict({"reduce": {"reduction": "lots"}})


def test_glb_is_valid_binary_gltf() -> None:
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    m = FaceModel(v, np.array([[0, 1, 2]]), np.array([[0.0, 0], [1, 0], [0, 1]]), np.zeros((4, 4, 3), np.uint8))
    data = build_glb(m.vertices, m.faces, m.uv, m.texture, {})
    magic, version, total = struct.unpack("<III", data[:12])
    assert magic == 0x46546C67 and version == 2 and total == len(data)
    n, kind = struct.unpack("<II", data[12:20])
    doc = json.loads(data[20:20 + n])
    assert kind == 0x4E4F534A and doc["nodes"][0]["scale"] == [0.001] * 3
    assert doc["images"][0]["mimeType"] == "image/png" and doc["accessors"][0]["count"] == 3


def test_registration_fits_a_landmark_across_a_small_hole_but_not_across_a_depth_step() -> None:
    """A click over a pupil-sized hole on smooth surface gets the depth of a quadratic fitted around it;
    one over a hole at a silhouette (a nose 30 mm in front of the cheek beside the hole) is left out,
    as that fit blends the two surfaces and lands millimetres off both."""
    z = sphere_depth()
    z[96:101, 118:123] = np.nan  # a pupil
    z[60:100, 60:80] -= 30.0  # a near surface, its edge at column 80
    z[76:81, 78:83] = np.nan  # a hole straddling that edge
    mesh = range_to_mesh(z, K, RangeMeshConfig())
    clicks = {"pupil": (2 * 120 + 0.5, 2 * 98 + 0.5), "silhouette": (2 * 80 + 0.5, 2 * 78 + 0.5)}
    cfg = RegistrationConfig()
    blended = landmarks_3d("front", mesh, clicks, [], 0.0, None, cfg.landmark_hole_fit_px)
    skipped: list[str] = []
    pts = landmarks_3d("front", mesh, clicks, skipped, 0.0, None, cfg.landmark_hole_fit_px,
                       hole_fit_rms_mm=cfg.landmark_hole_fit_rms_mm)
    assert "silhouette" in blended and skipped == ["silhouette"] and list(pts) == ["pupil"]
    near, far = sphere_depth()[78, 80] - 30.0, sphere_depth()[78, 80]
    assert min(abs(blended["silhouette"][2] - near), abs(blended["silhouette"][2] - far)) > 3.0
    d = pts["pupil"] / np.linalg.norm(pts["pupil"])
    c = np.array([0.0, 0.0, 1000.0])
    t = d @ c - np.sqrt((d @ c) ** 2 - (c @ c - 90.0**2))  # the ray's analytic hit with the sphere
    assert np.linalg.norm(pts["pupil"] - t * d) < 0.1


def test_landmark_over_a_hole_is_ray_cast_onto_the_surface() -> None:
    import trimesh

    from pipeline.geometry import pixel_rays
    from pipeline.recon.lift import lift_landmarks

    z = sphere_depth()
    z[96:104, 116:124] = np.nan  # a dark patch (a pupil): no range samples
    mesh = range_to_mesh(z, K, RangeMeshConfig())
    sph = trimesh.creation.icosphere(subdivisions=6, radius=90.0)
    verts = np.asarray(sph.vertices) + np.array([0.0, 0.0, 1000.0])  # the model frame is the scanner frame here
    faces = np.asarray(sph.faces, dtype=np.int64)
    clicks = {"front": {"over_hole": (2 * 120 + 0.5, 2 * 100 + 0.5), "on_range": (2 * 80 + 0.5, 2 * 90 + 0.5),
                        "off_the_head": (5.0, 5.0)}}
    pts, rep = lift_landmarks({"front": mesh}, clicks, {"front": np.eye(4)}, K, verts, faces, verts, faces)
    how = rep["landmarks"]
    assert how["over_hole"]["views"]["front"]["method"] == "ray"  # type: ignore[index]
    assert how["on_range"]["views"]["front"]["method"] == "range"  # type: ignore[index]
    assert rep["not_lifted"] == ["off_the_head"] and "off_the_head" not in pts
    # the analytic hit of the click's ray with the sphere
    d = pixel_rays(np.array([clicks["front"]["over_hole"]]), K.rgb())[0]
    d /= np.linalg.norm(d)
    c = np.array([0.0, 0.0, 1000.0])
    t = d @ c - np.sqrt((d @ c) ** 2 - (c @ c - 90.0**2))
    assert np.linalg.norm(pts["over_hole"] - t * d) < 0.05
    assert abs(np.linalg.norm(pts["on_range"] - c) - 90.0) < 0.05


def test_free_space_test_flags_spikes_in_front_of_the_other_view() -> None:
    """Spikes of one view (1-4 mm towards its scanner) lie in the air another view saw through:
    flagged where that view sees the place; dents (pushed away, behind the other view's surface)
    and good samples are not; flagged samples are deleted, or refilled back onto the sphere."""
    rng = np.random.default_rng(5)
    z = sphere_depth()
    meshes, poses = {}, {}
    spikes = (rng.random(z.shape) < 0.02) & np.isfinite(z)
    dents = (rng.random(z.shape) < 0.01) & np.isfinite(z) & ~spikes
    for name, ang in (("front", 0.0), ("right45", 30.0)):
        zn = z + rng.normal(0, 0.1, z.shape)
        if name == "front":
            zn[spikes] -= rng.uniform(1.0, 4.0, spikes.sum())
            zn[dents] += rng.uniform(1.0, 4.0, dents.sum())
        meshes[name] = range_to_mesh(zn, K, RangeMeshConfig())
        T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
            rot_y(ang), np.zeros(3))
        poses[name] = np.linalg.inv(T_s_m)
    # the default tests only samples next to an edge (elsewhere it found almost only good ones)
    edge = edge_samples(meshes["front"].points[..., 2], SpikeConfig().edge_jump_mm)
    assert not free_space_violations(meshes, poses, K, FreeSpaceConfig())["front"][~edge].any()
    cfg = FreeSpaceConfig(edges_only=False)
    flags = free_space_violations(meshes, poses, K, cfg)
    # where the right view sees the true point of a front sample (well inside its image of the sphere)
    pts = np.stack([(np.mgrid[0:200, 0:200][1] - K.cx) / K.fx * z, (np.mgrid[0:200, 0:200][0] - K.cy) / K.fy * z,
                    z], -1)
    pb = apply(np.linalg.inv(poses["right45"]) @ poses["front"], pts.reshape(-1, 3))
    uvf = np.nan_to_num(pb[:, :2] / pb[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy], nan=-1.0)
    uv = np.rint(uvf).astype(int)
    inside = np.all((uv >= 0) & (uv < 200), axis=1)
    seen = np.zeros(len(pb), dtype=bool)
    conf_b = meshes["right45"].confidence
    seen[inside] = conf_b[uv[inside, 1], uv[inside, 0]] > 0.5
    seen = seen.reshape(z.shape)
    f = flags["front"]
    assert (f & spikes & seen).sum() / (spikes & seen).sum() >= 0.95
    assert not (f & dents).any()
    good = np.isfinite(z) & ~spikes & ~dents
    assert (f & good).sum() / good.sum() < 0.005
    # its samples are all on the sphere; only next to a pair of adjacent dents (no scanner makes
    # those) is the front view's fitted surface pulled back far enough to flag one
    assert flags["right45"].sum() / np.isfinite(z).sum() < 0.002
    # deleted by default; with ``refill`` moved back onto the neighbours' fit
    gone = remove_free_space_spikes(meshes, poses, K, RangeMeshConfig(), cfg)
    assert gone.refilled["front"] == 0 and not np.isfinite(gone.meshes["front"].points[f][:, 2]).any()
    fixed = remove_free_space_spikes(meshes, poses, K, RangeMeshConfig(),
                                     FreeSpaceConfig(edges_only=False, refill=True))
    back = fixed.meshes["front"].points[f & np.isfinite(fixed.meshes["front"].points[..., 2])]
    assert fixed.refilled["front"] > 0.8 * f.sum()
    assert np.abs(np.linalg.norm(back - [0.0, 0.0, 1000.0], axis=1) - 90.0).max() < 0.5


def test_quadric_target_follows_the_curvature_between_samples() -> None:
    """ICP's target surface between range samples: the blend of local quadratics stays on a
    noise-free sphere (r 20 mm, the nose's scale) where bilinear interpolation cuts the chord."""
    z = sphere_depth(radius=20.0)
    view = prepare_icp_view(range_to_mesh(z, K, RangeMeshConfig()), RegistrationConfig())
    assert view.quadric is not None
    rng = np.random.default_rng(2)
    uv = rng.uniform(85.0, 114.0, (2000, 2))
    q, ok = sample_quadrics(view.quadric, uv, K)
    lin, ok_lin = sample_grid(view.points, uv)
    ok &= ok_lin
    err_q = np.abs(np.linalg.norm(q[ok] - [0.0, 0.0, 1000.0], axis=1) - 20.0)
    err_lin = np.abs(np.linalg.norm(lin[ok] - [0.0, 0.0, 1000.0], axis=1) - 20.0)
    assert ok.sum() > 1000
    assert np.median(err_lin) > 0.02 and np.median(err_q) < 0.4 * np.median(err_lin)


def test_small_mesh_components_are_dropped() -> None:
    # a 10 x 10 mm square sheet, and a two-triangle 1 mm piece touching it only by being near
    big_v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], dtype=float)
    small_v = big_v / 10.0 + [20.0, 0.0, 0.0]
    v = np.concatenate([small_v, big_v])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    v2, f2, kept, removed = drop_small_components(v, f, min_area_mm2=50.0)
    assert removed == 1 and len(f2) == 2 and len(v2) == 4
    np.testing.assert_array_equal(v2, big_v)
    np.testing.assert_array_equal(v[kept][f2], v[f[2:]])
    # the largest component stays whatever the threshold
    assert drop_small_components(v, f, min_area_mm2=1e9)[3] == 1
