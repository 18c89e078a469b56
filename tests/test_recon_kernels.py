"""The compiled kernels of the merge and edit stages give the very numbers of the NumPy forms they
replaced (same operations in the same order; a compiler contracting a multiply-add would break it)."""

from __future__ import annotations

import numpy as np

from pipeline.recon.edit import area_normals, boundary_edges
from pipeline.recon.merge import _range_coordinates, eval_quadrics, triangle_areas, triangle_cosines

RNG = np.random.default_rng(7)
POINTS = RNG.normal(size=(500, 3)) * 40.0 + np.array([0.0, 0.0, 120.0])
TRIS = RNG.integers(0, 500, size=(3000, 3))


def test_triangle_cosines_and_areas_equal_numpy() -> None:
    centre = np.array([1.5, -2.0, 30.0])
    pa, pb, pc = POINTS[TRIS[:, 0]], POINTS[TRIS[:, 1]], POINTS[TRIS[:, 2]]
    n = np.cross(pb - pa, pc - pa)
    radial = (pa + pb + pc) / 3.0 - centre
    cos = np.sum(n * radial, 1) / (np.linalg.norm(n, axis=1) * np.linalg.norm(radial, axis=1) + 1e-300)
    assert np.array_equal(triangle_cosines(POINTS, TRIS, centre), cos)
    assert np.array_equal(triangle_areas(POINTS, TRIS), 0.5 * np.linalg.norm(n, axis=1))


def test_area_normals_equal_add_at() -> None:
    fn = np.cross(POINTS[TRIS[:, 1]] - POINTS[TRIS[:, 0]], POINTS[TRIS[:, 2]] - POINTS[TRIS[:, 0]])
    vn = np.zeros_like(POINTS)
    for k in range(3):
        np.add.at(vn, TRIS[:, k], fn)
    assert np.array_equal(area_normals(POINTS, TRIS), vn)


def numpy_eval_quadrics(coef: np.ndarray, ok: np.ndarray, u: np.ndarray, v: np.ndarray, partial: bool
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The NumPy form of eval_quadrics."""
    h, w = ok.shape
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    out, wsum, good = np.zeros(len(u)), np.zeros(len(u)), np.ones(len(u), dtype=bool)
    for du0 in (0, 1):
        for dv0 in (0, 1):
            uu, vv = np.clip(u0 + du0, 0, w - 1), np.clip(v0 + dv0, 0, h - 1)
            wgt = (1.0 - np.abs(u - uu)).clip(0, 1) * (1.0 - np.abs(v - vv)).clip(0, 1)
            x, y = u - uu, v - vv
            c, okc = coef[vv, uu], ok[vv, uu]
            wgt = np.where(okc, wgt, 0.0) if partial else wgt
            out += wgt * (c[:, 0] + c[:, 1] * x + c[:, 2] * y + c[:, 3] * x * x + c[:, 4] * x * y + c[:, 5] * y * y)
            wsum += wgt
            good &= okc
    if not partial:
        return out, good
    return out / np.maximum(wsum, 1e-12), wsum >= 0.5


def test_eval_quadrics_equals_numpy() -> None:
    coef = RNG.normal(size=(30, 40, 6)) * np.array([100.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    ok = RNG.random((30, 40)) > 0.2
    u, v = RNG.uniform(-0.5, 39.5, 5000), RNG.uniform(-0.5, 29.5, 5000)  # some beyond the border
    for partial in (False, True):
        got, want = eval_quadrics(coef, ok, u, v, partial), numpy_eval_quadrics(coef, ok, u, v, partial)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_range_coordinates_equal_numpy() -> None:
    w, W, phi0, psi0, step = 50, 20, -0.6, 0.5, 0.02
    phi, psi = RNG.uniform(-0.6, 0.4, 400), RNG.uniform(-0.3, 0.5, 400)
    faces = RNG.integers(0, 400, size=(2000, 3))
    faces[:10, 2] = faces[:10, 1]  # degenerate triangles
    cells = RNG.integers(0, 40 * w, 2000)
    row, col = np.divmod(cells, w)
    P, S = phi0 + col * step, psi0 - row * step
    f = faces
    x1, y1 = phi[f[:, 1]] - phi[f[:, 0]], psi[f[:, 1]] - psi[f[:, 0]]
    x2, y2 = phi[f[:, 2]] - phi[f[:, 0]], psi[f[:, 2]] - psi[f[:, 0]]
    px, py = P - phi[f[:, 0]], S - psi[f[:, 0]]
    det = x1 * y2 - x2 * y1
    det = np.where(np.abs(det) > 1e-18, det, 1e-18)
    b1, b2 = (px * y2 - x2 * py) / det, (x1 * py - px * y1) / det
    B = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    fv, fu = np.divmod(f, W)
    u, v, inside = _range_coordinates(phi, psi, faces, cells, w, W, phi0, psi0, step)
    assert np.array_equal(u, np.sum(B * fu, 1)) and np.array_equal(v, np.sum(B * fv, 1))
    assert np.array_equal(inside, np.all((B > -0.05) & (B < 1.05), axis=1))


def test_boundary_edges_equal_numpy() -> None:
    for faces in (TRIS, TRIS[:1], np.zeros((0, 3), dtype=np.int64)):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
        n = int(e.max()) + 1 if len(e) else 1
        key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
        _, idx, counts = np.unique(key, return_index=True, return_counts=True)
        assert np.array_equal(boundary_edges(faces), e[np.sort(idx[counts == 1])])
