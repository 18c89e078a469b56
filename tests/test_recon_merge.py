"""Stage 4 resampling (pipeline.recon.merge): local quadric fits of a view's depth image and the
merged radius they give, on analytic surfaces where the exact answer is known."""

from __future__ import annotations

import numpy as np

from pipeline.geometry import Intrinsics, homogeneous, range_to_points
from pipeline.recon.edit import fair_fill
from pipeline.recon.merge import MergeConfig, adaptive_quadrics, eval_quadrics, fit_quadrics, merge_views
from pipeline.recon.rangemesh import RangeMeshConfig, mesh_from_points

# a 200×200 range camera with a 1.34 mm pixel pitch at 1000 mm (finer than the simulated scanner's 2.1 mm)
K = Intrinsics(1000.0 / 1.34, 1000.0 / 1.34, 99.5, 99.5)


def quadric_image(c: tuple[float, ...]) -> np.ndarray:
    v, u = np.mgrid[0:40, 0:40].astype(np.float64)
    return c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v


def test_fit_reproduces_a_quadric_and_evaluates_it_between_pixels() -> None:
    c = (1000.0, 0.3, -0.2, 0.02, -0.01, 0.015)
    z = quadric_image(c)
    z[5, 5] = np.nan  # a missing sample: no fit whose window holds it
    for sigma, radius in ((0.5, 1), (1.2, 2)):
        coef, ok, res = fit_quadrics(z, sigma, radius, max_range_mm=50.0)
        assert not ok[4:7, 4:7].any() and ok[20, 20] and not ok[0, 0]
        assert np.max(res[ok]) < 1e-3  # float cancellation only
        # the fit about pixel (20, 20) is the quadric re-centred there
        np.testing.assert_allclose(coef[20, 20, 0], z[20, 20], atol=1e-9)
        np.testing.assert_allclose(coef[20, 20, 3:], c[3:], atol=1e-9)
    coef, ok = adaptive_quadrics(z, MergeConfig())
    rng = np.random.default_rng(0)
    u, v = rng.uniform(10, 30, 200), rng.uniform(10, 30, 200)
    zq, good = eval_quadrics(coef, ok, u, v)
    assert good.all()
    exact = c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v
    np.testing.assert_allclose(zq, exact, atol=1e-6)


def test_fit_is_refused_across_a_depth_jump() -> None:
    z = np.full((20, 20), 1000.0)
    z[:, 10:] = 1010.0
    _, ok, _ = fit_quadrics(z, 1.2, 2, max_range_mm=6.0)
    assert not ok[:, 8:12].any() and ok[2:18, 2:7].all() and ok[2:18, 13:18].all()


def sphere_view(radius_mm: float, noise_mm: float, seed: int = 0) -> np.ndarray:
    """Scanner-frame points of a sphere of ``radius_mm`` centred 1000 mm in front of the scanner."""
    v, u = np.mgrid[0:200, 0:200].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d[..., 2] * 1000.0
    disc = b * b - (1000.0**2 - radius_mm**2)
    t = b - np.sqrt(np.where(disc > 0, disc, np.nan))
    z = t * d[..., 2] + np.random.default_rng(seed).normal(0.0, noise_mm, t.shape)
    return range_to_points(z, K)


def merged_sphere_error(radius_mm: float, noise_mm: float, resample: str) -> np.ndarray:
    mesh = mesh_from_points(sphere_view(radius_mm, noise_mm), RangeMeshConfig())
    # model frame: sphere centre at the origin, the scanner on +Z (the face side)
    T = homogeneous(np.diag([-1.0, 1.0, -1.0]), np.array([0.0, 0.0, 1000.0]))
    mr = merge_views({"front": mesh}, {"front": T}, MergeConfig(resample=resample, centre_back_mm=0.0))
    g = mr.grid
    ok = np.isfinite(g.radius) & (g.weight > 0.7)
    assert ok.sum() > 200
    return np.asarray(np.linalg.norm(g.points()[ok], axis=1) - radius_mm)


def test_quadric_resampling_follows_curvature_between_samples() -> None:
    # noise-free sphere of 15 mm radius (a nose tip) seen from a grid centre that is not its own:
    # interpolating the radius linearly between samples 1.34 mm apart misses the surface
    lin = merged_sphere_error(15.0, 0.0, "linear")
    quad = merged_sphere_error(15.0, 0.0, "quadric")
    assert np.sqrt(np.mean(lin**2)) > 0.02
    assert np.sqrt(np.mean(quad**2)) < 0.4 * np.sqrt(np.mean(lin**2))


def test_quadric_resampling_averages_noise_on_a_smooth_surface() -> None:
    lin = merged_sphere_error(60.0, 0.1, "linear")
    quad = merged_sphere_error(60.0, 0.1, "quadric")
    assert np.sqrt(np.mean(quad**2)) < 0.8 * np.sqrt(np.mean(lin**2))
    assert abs(quad.mean()) < 0.01


def test_fairing_orders_reproduce_what_they_should() -> None:
    # thin-plate (order 2) and order 3 both reproduce a quadratic radius field across a hole
    i, j = np.mgrid[0:30, 0:30].astype(np.float64)
    r = 100.0 + 0.1 * i - 0.05 * j + 0.01 * (i - 15) ** 2 + 0.004 * (i - 15) * (j - 15)
    hole = (i - 15) ** 2 + (j - 15) ** 2 < 36
    for order in (2, 3):
        filled = fair_fill(np.where(hole, np.nan, r), hole, order)
        np.testing.assert_allclose(filled[hole], r[hole], atol=1e-5)


def test_fill_leans_on_weak_measurements() -> None:
    i, j = np.mgrid[0:30, 0:30].astype(np.float64)
    r = 100.0 + 0.5 * np.exp(-((i - 15) ** 2 + (j - 15) ** 2) / 20.0)  # a bump the ring cannot predict
    hole = (i - 15) ** 2 + (j - 15) ** 2 < 36
    weak = np.where(hole & ((i + j) % 2 == 0), r, np.nan)  # weak data on half the hole's cells
    plain = fair_fill(np.where(hole, np.nan, r), hole)
    soft = fair_fill(np.where(hole, np.nan, r), hole, 2, weak, np.full(r.shape, 3.0))
    err_plain = np.sqrt(np.mean((plain[hole] - r[hole]) ** 2))
    err_soft = np.sqrt(np.mean((soft[hole] - r[hole]) ** 2))
    assert err_soft < 0.3 * err_plain
    np.testing.assert_allclose(fair_fill(np.where(hole, np.nan, r), hole, 2, weak, np.zeros(r.shape))[hole],
                               plain[hole], atol=1e-6)


def test_partly_measured_windows_fit_where_the_quadric_is_determined() -> None:
    # next to a missing sample (a lip or lid rim, a view's border) the fit uses the samples it has
    c = (1000.0, 0.3, -0.2, 0.02, -0.01, 0.015)
    z = quadric_image(c)
    z[5, 5] = np.nan
    z[20, :] = np.nan  # a missing row: a 3×3 window beside it spans two rows, so dv² is undetermined
    for sigma, radius in ((0.5, 1), (1.2, 2)):
        coef, ok, res = fit_quadrics(z, sigma, radius, max_range_mm=50.0, min_fraction=0.6)
        assert ok[4:7, 4:7].sum() == 8 and not ok[5, 5]  # every measured neighbour of the gap
        np.testing.assert_allclose(coef[4, 4, 0], z[4, 4], atol=1e-6)
        np.testing.assert_allclose(coef[4, 4, 3:], c[3:], atol=1e-6)
        assert np.max(res[ok]) < 1e-3
    _, ok, _ = fit_quadrics(z, 0.5, 1, max_range_mm=50.0, min_fraction=0.6)
    assert not ok[19, 5:35].any() and not ok[21, 5:35].any() and ok[18, 5:35].all()
    # evaluated from the fits it has, between pixels beside the gap, the quadric is exact
    coef, ok = adaptive_quadrics(z, MergeConfig(fit_min_fraction=0.6))
    u, v = np.array([4.3, 5.6, 5.5]), np.array([5.4, 4.2, 5.5])
    zq, good = eval_quadrics(coef, ok, u, v, partial=True)
    assert good.all()
    np.testing.assert_allclose(zq, c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v,
                               atol=1e-6)
    assert not eval_quadrics(coef, ok, u, v)[1].all()  # all four fits needed without ``partial``
