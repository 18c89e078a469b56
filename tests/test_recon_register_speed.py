"""The compiled and vectorised parts of registration (pipeline.recon.register) against the former
NumPy implementations, kept here as references: the same choices and the same numbers.

Landmark sets are built as the pipeline sees them: 12–45 landmarks over a face (mm), the side
view's pose off by head motion, ≈ 1 mm click error, and some gross click errors (outliers); plus
near-collinear and tiny sets at the edges of the consensus rule.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np
import pytest

from pipeline.geometry import apply
from pipeline.recon.errors import LandmarkError
from pipeline.recon.rangemesh import RangeMesh, range_to_mesh
from pipeline.recon.register import (
    _depth_across_hole,
    _focal_rgb,
    click_jacobian,
    consensus_inliers,
    landmarks_3d,
    rgb_to_range_px,
    rotvec_T,
    sample_grid,
)
from pipeline.recon.run import ReconConfig, load_views
from pipeline.recon.spikes import remove_spikes
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session


def _consensus_reference(src: np.ndarray, dst: np.ndarray, tol_mm: float, min_count: int) -> np.ndarray:
    """The former implementation: batched SVD Kabsch of every triplet (NumPy, chunks of 4096)."""
    n = len(src)
    if n <= min_count:
        return np.ones(n, dtype=bool)
    tri = np.array(list(combinations(range(n), 3)), dtype=np.int64)
    best_key: tuple[int, float] = (-1, 0.0)
    best = np.ones(n, dtype=bool)
    for lo in range(0, len(tri), 4096):
        t = tri[lo:lo + 4096]
        S, D = src[t], dst[t]
        cs, cd = S.mean(1, keepdims=True), D.mean(1, keepdims=True)
        sv = np.linalg.svd(D - cd, compute_uv=False)
        ok = (sv[:, 0] > 1e-9) & (sv[:, 1] > 0.1 * sv[:, 0])
        U, _, Vt = np.linalg.svd(np.swapaxes(S - cs, 1, 2) @ (D - cd))
        V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
        sign = np.sign(np.linalg.det(V @ Ut))
        diag = np.stack([np.ones_like(sign), np.ones_like(sign), sign], axis=1)
        R = V @ (diag[:, :, None] * np.eye(3)) @ Ut
        moved = np.einsum("tij,nj->tni", R, src) + (cd - np.einsum("tij,tkj->tki", R, cs))
        e = np.linalg.norm(moved - dst[None], axis=2)
        count = np.where(ok, (e < tol_mm).sum(1), -1)
        sse = np.sum(np.minimum(e, tol_mm) ** 2, axis=1)
        top = count == count.max()
        k = int(np.flatnonzero(top)[np.argmin(sse[top])])
        key = (int(count[k]), -float(sse[k]))
        if count[k] >= 0 and key > best_key:
            best_key, best = key, e[k] < tol_mm
    return best if best.sum() >= min_count else np.ones(n, dtype=bool)


def _landmark_pair(seed: int, outliers: int, click_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """src, dst (N, 3) mm: a face's landmarks, dst off by head motion and click error, ``outliers``
    of them moved 15–30 mm (a landmark on a steep slope seen obliquely)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(12, 46))
    src = rng.normal(0.0, [35.0, 45.0, 20.0], (n, 3)) + np.array([0.0, 0.0, 120.0])
    x = np.concatenate([rng.normal(0.0, np.radians(1.5), 3), rng.normal(0.0, 2.0, 3)])
    dst = apply(rotvec_T(x, src.mean(0)), src) + rng.normal(0.0, click_mm, (n, 3))
    bad = rng.choice(n, outliers, replace=False)
    d = rng.normal(size=(outliers, 3))
    dst[bad] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(15.0, 30.0, (outliers, 1))
    return src, dst


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("outliers", [0, 1, 4])
def test_consensus_matches_the_svd_reference(seed: int, outliers: int) -> None:
    src, dst = _landmark_pair(seed, outliers, click_mm=1.0 + seed % 3)
    got = consensus_inliers(src, dst, 6.0, 3)
    ref = _consensus_reference(src, dst, 6.0, 3)
    np.testing.assert_array_equal(got, ref)
    if outliers and seed % 3 == 0:  # 1 mm clicks: the gross errors are the ones dropped
        assert (~got).sum() >= outliers


@pytest.mark.parametrize("tol_mm", [0.5, 1.5, 3.0])
def test_consensus_matches_at_tight_tolerances(tol_mm: float) -> None:
    """Tolerances near the click error: many triplets tie on the count, the error decides."""
    for seed in range(4):
        src, dst = _landmark_pair(100 + seed, 2)
        np.testing.assert_array_equal(consensus_inliers(src, dst, tol_mm, 3),
                                      _consensus_reference(src, dst, tol_mm, 3))


def test_consensus_near_collinear_and_small_sets() -> None:
    rng = np.random.default_rng(7)
    line = np.outer(np.linspace(-40.0, 40.0, 8), [1.0, 0.2, 0.1]) + rng.normal(0.0, 0.05, (8, 3))
    # all triplets near-collinear: none is tried, every landmark is kept
    assert consensus_inliers(line, line + 1.0, 6.0, 3).all()
    np.testing.assert_array_equal(consensus_inliers(line, line + 1.0, 6.0, 3),
                                  _consensus_reference(line, line + 1.0, 6.0, 3))
    # a line plus two landmarks off it: only triplets with one of those count
    pts = np.vstack([line, [[0.0, 30.0, 5.0], [10.0, -25.0, 0.0]]])
    dst = pts + rng.normal(0.0, 0.5, pts.shape)
    dst[2] += 12.0
    np.testing.assert_array_equal(consensus_inliers(pts, dst, 6.0, 3), _consensus_reference(pts, dst, 6.0, 3))
    assert not consensus_inliers(pts, dst, 6.0, 3)[2]
    # at or below min_count: all kept without a fit
    assert consensus_inliers(pts[:3], dst[:3] + 50.0, 6.0, 3).all()


def _landmarks_3d_reference(view: str, mesh: RangeMesh, landmarks_rgb: dict[str, tuple[float, float]],
                            skipped: list[str], min_confidence: float, confidence: dict[str, float],
                            hole_fit_px: int, sensitivity: dict[str, float],
                            jacobian: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The former implementation: one landmark at a time (four grid samples each)."""
    out: dict[str, np.ndarray] = {}
    f_rgb = _focal_rgb(mesh.points)
    for name, (u, v) in landmarks_rgb.items():
        uv = rgb_to_range_px(np.array([[u, v]]))
        p, ok = sample_grid(mesh.points, uv)
        c, _ = sample_grid(mesh.confidence[..., None], uv)
        if not ok[0] and hole_fit_px > 0:
            q = _depth_across_hole(mesh.points, uv[0], hole_fit_px)
            if q is not None:
                p, ok, c = q[None], np.array([True]), np.array([[min_confidence]])
        if not ok[0] or c[0, 0] < min_confidence:
            skipped.append(name)
            continue
        out[name] = p[0]
        confidence[name] = float(c[0, 0])
        q, okq = sample_grid(mesh.points, uv + np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]]))
        dq = np.linalg.norm(q[okq] - p[0], axis=1)
        sensitivity[name] = float(np.sqrt(np.mean(dq**2))) if okq.sum() >= 2 else np.inf
        n, okn = sample_grid(mesh.normals, uv)
        if okn[0] and f_rgb is not None:
            jacobian[name] = click_jacobian(p[0], n[0], f_rgb)
    return out


@pytest.fixture(scope="module")
def session_views(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, RangeMesh], dict[str, Any]]:
    """Subject 2's meshes after stage 2 and its clicks, plus clicks over holes, slopes and the border."""
    root = tmp_path_factory.mktemp("reg") / "s2"
    write_simulated_session(root, seed=2, noise_sigma_mm=0.1, landmark_noise_px=1.0, wrinkle_depth_mm=0.3)
    s = read_session(root)
    cfg = ReconConfig()
    views = load_views(s, cfg)
    K = s.calibration.range_intrinsics
    meshes = {v.name: remove_spikes(range_to_mesh(v.range_mm, K, cfg.range_mesh), cfg.range_mesh, cfg.spikes).mesh
              for v in views}
    rng = np.random.default_rng(0)
    lms: dict[str, Any] = {}
    for v in views:
        h, w = meshes[v.name].points.shape[:2]
        extra = {f"r{i}": (float(x), float(y)) for i, (x, y) in
                 enumerate(rng.uniform([-0.5, -0.5], [2 * w - 0.5, 2 * h - 0.5], (60, 2)))}
        extra["corner"] = (-0.5, -0.5)
        extra["far_corner"] = (2 * w - 0.5, 2 * h - 0.5)
        lms[v.name] = {**v.landmarks, **extra}
    return meshes, lms


@pytest.mark.parametrize("hole_fit_px", [0, 4])
@pytest.mark.parametrize("min_confidence", [0.0, 0.1, 0.6])
def test_landmarks_3d_matches_the_per_landmark_version(session_views: tuple[dict[str, RangeMesh], dict[str, Any]],
                                                       hole_fit_px: int, min_confidence: float) -> None:
    meshes, lms = session_views
    for v, mesh in meshes.items():
        got: tuple[list[str], dict[str, float], dict[str, float], dict[str, np.ndarray]] = ([], {}, {}, {})
        ref: tuple[list[str], dict[str, float], dict[str, float], dict[str, np.ndarray]] = ([], {}, {}, {})
        out = landmarks_3d(v, mesh, lms[v], got[0], min_confidence, got[1], hole_fit_px, got[2], got[3])
        exp = _landmarks_3d_reference(v, mesh, lms[v], ref[0], min_confidence, ref[1], hole_fit_px, ref[2], ref[3])
        assert list(out) == list(exp) and got[0] == ref[0] and ref[0]  # some landmarks do get skipped
        for k in exp:
            np.testing.assert_array_equal(out[k], exp[k])
        assert got[1] == ref[1] and got[2] == ref[2] and list(got[3]) == list(ref[3])
        for k in ref[3]:
            np.testing.assert_array_equal(got[3][k], ref[3][k])
        # without the optional outputs the points are the same
        assert list(landmarks_3d(v, mesh, lms[v], None, min_confidence, None, hole_fit_px)) == list(exp)


def test_landmarks_3d_outside_the_image_names_the_first(session_views: tuple[dict[str, RangeMesh],
                                                                             dict[str, Any]]) -> None:
    meshes, lms = session_views
    mesh = meshes["front"]
    bad = {**lms["front"], "off": (-3.0, 10.0), "nan": (float("nan"), 5.0)}
    with pytest.raises(LandmarkError, match="landmark off at RGB pixel"):
        landmarks_3d("front", mesh, bad)
    assert landmarks_3d("front", mesh, {}) == {}
