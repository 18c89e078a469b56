"""The compiled Powell minimiser (pipeline.recon.powell) against scipy's Powell and the closed form.

Inputs are built as the pipeline builds them: 12–45 landmarks spread over a face (mm), the side
view's pose off by head motion (≈ 1.5°, 2 mm), ≈ 1 mm of click error along the surface, and the
Mahalanobis weights of `landmark_covariance` (click Jacobians along random tangent planes) or
scalar weights, with and without the turntable prior.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import apply, homogeneous
from pipeline.recon.powell import landmark_energy, powell_landmark_energy
from pipeline.recon.register import (
    RegistrationConfig,
    kabsch,
    landmark_covariance,
    powell_landmarks,
    rotvec_T,
    turntable_prior,
)
from tests.powell_reference import scipy_powell_landmarks

ROT_TOL_RAD = 1e-7
MM_TOL = 1e-6


def _landmark_set(seed: int, anisotropic: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """src, dst (N, 3) mm and weights: (N, 3, 3) inverse covariances or (N,) scalars."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(12, 46))
    src = rng.normal(0.0, [35.0, 45.0, 20.0], (n, 3)) + np.array([0.0, 0.0, 120.0])
    x_true = np.concatenate([rng.normal(0.0, np.radians(1.5), 3), rng.normal(0.0, 2.0, 3)])
    dst = apply(rotvec_T(x_true, src.mean(0)), src)
    cfg = RegistrationConfig()
    if anisotropic:
        covs = []
        for _ in range(n):
            c = np.zeros((3, 3))
            for _view in range(2):  # both views' click errors
                nrm = rng.normal(size=3)
                t = np.linalg.svd(nrm[None])[2][1:].T  # (3, 2) tangents of a random surface
                jac = t * rng.uniform(0.9, 2.5, 2)  # mm per RGB px, stretched on slopes
                c += landmark_covariance(jac, np.eye(4), cfg)
            covs.append(c)
        cov = np.array(covs)
        dst += np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
        return src, dst, np.linalg.inv(cov)
    dst += rng.normal(0.0, 1.0, (n, 3))
    return src, dst, rng.uniform(0.2, 2.0, n)


def _scipy_powell(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None,
                  prior: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """The former implementation (tests/powell_reference.py): M and whether it converged."""
    M, info = scipy_powell_landmarks(src, dst, w, prior)
    return M, bool(info["converged"])


def _differences(M: np.ndarray, N: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """Rotation angle between M and N (rad) and how far apart they move the point c (mm)."""
    # not arccos of the trace: it loses precision near 0
    rot = float(Rotation.from_matrix(M[:3, :3] @ N[:3, :3].T).magnitude())
    return rot, float(np.linalg.norm(apply(M, c[None]) - apply(N, c[None])))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("anisotropic", [True, False])
@pytest.mark.parametrize("with_prior", [True, False])
def test_matches_scipy_powell(seed: int, anisotropic: bool, with_prior: bool) -> None:
    src, dst, w = _landmark_set(100 * seed + 7 * anisotropic, anisotropic)
    prior = turntable_prior(RegistrationConfig()) if with_prior else None
    M, info = powell_landmarks(src, dst, w, prior)
    M_ref, ok_ref = _scipy_powell(src, dst, w, prior)
    assert info["converged"] and ok_ref
    rot, mm = _differences(M, M_ref, src.mean(0))
    assert rot < ROT_TOL_RAD and mm < MM_TOL, (rot, mm)
    # the reported energy is that of the returned pose
    c = src.mean(0)
    W = w[:, None, None] * np.eye(3) if w.ndim == 1 else w
    R = M[:3, :3]
    x = np.concatenate([Rotation.from_matrix(R).as_rotvec(), M[:3, 3] - c + R @ c])
    e = landmark_energy(x, src - c, c, dst, W, np.zeros(6) if prior is None else prior)
    assert e == pytest.approx(info["energy_mm2"], rel=1e-9)
    assert 100 < info["evaluations"] < 20000


@pytest.mark.parametrize("seed", range(4))
def test_unweighted_without_prior_is_the_closed_form(seed: int) -> None:
    src, dst, _ = _landmark_set(seed + 50, anisotropic=False)
    M, info = powell_landmarks(src, dst)
    rot, mm = _differences(M, kabsch(src, dst), src.mean(0))
    assert info["converged"]
    assert rot < ROT_TOL_RAD and mm < MM_TOL, (rot, mm)


def test_collinear_landmarks_give_a_finite_fit() -> None:
    """Rotation about the landmarks' line is undetermined (a flat valley): the answer is finite,
    converged, and fits the landmarks exactly, as scipy's does."""
    rng = np.random.default_rng(4)
    src = rng.normal(0.0, 30.0, (10, 1)) * np.array([[1.0, 2.0, 0.5]]) + np.array([5.0, 0.0, 100.0])
    dst = apply(homogeneous(np.eye(3), np.array([1.0, 2.0, 3.0])), src)
    M, info = powell_landmarks(src, dst)
    M_ref, ok_ref = _scipy_powell(src, dst, None, None)
    assert info["converged"] and ok_ref and np.all(np.isfinite(M))
    assert np.abs(apply(M, src) - dst).max() < MM_TOL
    assert np.abs(apply(M_ref, src) - dst).max() < MM_TOL


def test_nan_landmark_is_not_converged() -> None:
    src, dst, w = _landmark_set(3, anisotropic=True)
    dst[2, 1] = np.nan
    _, info = powell_landmarks(src, dst, w)
    assert not info["converged"]
    assert not _scipy_powell(src, dst, w, None)[1]


def test_energy_unbounded_below_is_not_converged() -> None:
    """Weights that are not positive semi-definite: the energy has no minimum. (scipy's Powell
    reports success there, at an energy of −inf.)"""
    src, dst, _ = _landmark_set(5, anisotropic=False)
    W = np.repeat(np.diag([-1.0, 1.0, 1.0])[None], len(src), 0)
    _, info = powell_landmarks(src, dst, W)
    assert not info["converged"]
    assert not np.isfinite(info["energy_mm2"]) or info["energy_mm2"] < -1e6


def test_evaluation_budget_is_kept() -> None:
    src, dst, w = _landmark_set(8, anisotropic=True)
    c = src.mean(0)
    args = (src - c, c, dst, w, np.zeros(6))
    f0 = landmark_energy(np.zeros(6), *args)
    x, f, nfev, ok = powell_landmark_energy(np.zeros(6), *args, 1e-6, 1e-12, 60)
    assert nfev == 60 and not ok
    assert f < f0 and f == pytest.approx(landmark_energy(x, *args), rel=1e-12)
    _, f_full, nfev_full, ok_full = powell_landmark_energy(np.zeros(6), *args, 1e-6, 1e-12, 20000)
    assert ok_full and 60 < nfev_full < 20000 and f_full < f
