"""Every tissue element is valid at rest, so the inversion guard covers all of them (issue 7: no
activation may give an element inversion).

The fold and quality repair (skin.repair_folds) must leave every corner tetrahedron of every prism
above the guard's floor (skin.CORNER_QUALITY) without moving the epidermis and keeping mirror
symmetry; on the seed 1 reconstruction at the default simulation size every element is then valid and
guarded (but those on a fold of the scanned surface itself, which no inner layer can make valid), and
random activations in [0, 1]^23 and the six basic expressions end with no corner tetrahedron of any
of them whose volume changed sign from rest."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from pipeline.anim.animate import SIM_ELEMENTS, prepare_simulation
from pipeline.anim.dynamics import Springs, guarded_elements
from pipeline.anim.face import Face
from pipeline.anim.facs import BASIC_EXPRESSIONS, controls_from_aus
from pipeline.anim.simulate import run_to_equilibrium
from pipeline.anim.skin import (
    CORNER_QUALITY,
    FOLD_REACH_MM,
    SkinParams,
    _layers,
    build_skin,
    corner_quality,
    corner_tets,
    safe_depth,
    surface_folds,
    tet_volumes,
    unique_edges,
)
from pipeline.face_model import load_face_model
from pipeline.recon.run import reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
MAX_STEPS = 45


def _ridge(n: int = 21) -> tuple[F64, I64, I64]:
    """A sharp convex ridge along y (z = −2.5 √(x² + 0.3) + 0.6 cos(y/2), 1 mm grid, n odd), its mesh
    mirror symmetric in x (each triangle's mirror image in the mirrored vertex order, so the prisms'
    tetrahedral splits mirror too), and the vertex mirror map x → −x."""
    xs = np.arange(n, dtype=np.float64) - n // 2
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[X.ravel(), Y.ravel(), (-2.5 * np.sqrt(X**2 + 0.3) + 0.6 * np.cos(Y / 2.0)).ravel()]
    idx = np.arange(n * n).reshape(n, n)
    mirror = idx[::-1].ravel()
    left = []
    for i in range(n // 2):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            left += [[a, b, c], [a, c, d]] if j < n // 2 else [[a, b, d], [b, c, d]]
    fl = np.array(left, dtype=np.int64)
    return v, np.concatenate([fl, mirror[fl][:, [0, 2, 1]]]), mirror


def test_the_repair_lifts_every_corner_of_a_sharp_ridge_and_keeps_it_symmetric() -> None:
    v, f, mirror = _ridge()
    # thick tissue under the ridge, thin beside it, and stripes of extra depth: plain tracing folds
    depth = np.where(np.abs(v[:, 0]) < 3, 10.0, 4.0) + 2.0 * (np.sin(v[:, 1]) > 0.5)
    skin = build_skin(v, f, lambda p, n: depth, SkinParams())
    plain = _layers(v, skin.normals, np.maximum(safe_depth(v, skin.normals, unique_edges(f)[0], depth), 1.0), 2.0)
    assert (corner_quality(plain, f) <= CORNER_QUALITY).any(axis=(0, 1)).sum() >= 20, "the case must need repair"
    assert corner_quality(skin.rest, skin.surface_faces).min() > CORNER_QUALITY
    assert np.array_equal(skin.rest[:skin.nv], v)                 # the epidermis does not move
    assert skin.fold.any()
    nv = skin.nv
    for layer in (1, 2):
        off = skin.rest[layer * nv:(layer + 1) * nv] - v
        off_m = off[mirror] * np.array([-1.0, 1.0, 1.0])
        assert np.abs(off - off_m).max() < 1e-6


def test_surface_folds_are_only_where_the_epidermis_folds_over() -> None:
    v, f, _ = _ridge()
    assert not surface_folds(v, f).any()
    flat = v * np.array([1.0, 1.0, 0.0])
    assert not surface_folds(flat, f).any()
    # the centre vertex moved past its neighbour: its triangles on that side now face down
    k = 10 * 21 + 10
    flat[k, 0] += 1.6
    folded = surface_folds(flat, f)
    assert folded[(f == k).any(1)].all()
    near = np.nonzero(np.linalg.norm(flat - flat[k], axis=1) < FOLD_REACH_MM + 3.0)[0]
    assert not folded[~np.isin(f, near).any(1)].any()
    assert folded.sum() < 0.25 * len(f)


@pytest.fixture(scope="module")
def face(tmp_path_factory: pytest.TempPathFactory) -> Face:
    root = tmp_path_factory.mktemp("anim-guard")
    write_simulated_session(root / "session", seed=1)
    reconstruct(read_session(root / "session"), root / "model")
    return prepare_simulation(load_face_model(root / "model")).face


def _signs(face: Face, x: F64) -> NDArray[np.float64]:
    return np.sign(tet_volumes(x, corner_tets(face.skin.surface_faces, face.skin.nv).reshape(-1, 4)))


def _folds(face: Face) -> NDArray[np.bool_]:
    """(M,) triangles on or next to a fold of the scanned surface itself (skin.surface_folds)."""
    return surface_folds(face.skin.rest[:face.skin.nv], face.skin.surface_faces)


@pytest.mark.slow
def test_every_element_of_a_reconstruction_is_valid_and_guarded(face: Face) -> None:
    """All but the elements on a fold of the scanned surface itself, which no inner layer can make
    valid (the seed 1 reconstruction of 14 Dec, 03:00, holds one: an isolated closed four-triangle
    bubble in the simulation mesh); they must stay that rare."""
    m = len(face.skin.surface_faces)
    assert abs(m - SIM_ELEMENTS) <= 0.05 * SIM_ELEMENTS
    folds = _folds(face)
    assert folds.sum() <= 0.001 * m
    valid = guarded_elements(face)
    assert (valid | folds).all()
    quality = corner_quality(face.skin.rest, face.skin.surface_faces).min(axis=(0, 1))
    assert quality[~folds].min() > CORNER_QUALITY
    assert len(Springs(face).corners) == 6 * int(valid.sum())    # the solver guards all 6 corners of each
    signs = _signs(face, face.skin.rest).reshape(2, 6, m)
    assert (signs[:, :, ~folds] > 0).all()


@pytest.mark.slow
def test_no_corner_of_any_element_changes_sign(face: Face) -> None:
    """Six expressions, two random activation vectors in [0, 1]^23 and full activation with the jaw
    open: no corner tetrahedron of any element (but the surface-fold ones) changes sign."""
    rng = np.random.default_rng(23)
    cases = [controls_from_aus(aus) for aus in BASIC_EXPRESSIONS.values()]
    cases += [(rng.uniform(0.0, 1.0, 23), float(rng.uniform())) for _ in range(2)] + [(np.ones(23), 1.0)]
    m = len(face.skin.surface_faces)
    keep = ~_folds(face)                 # the surface-fold elements: see the test above
    for act, jaw in cases:
        res = run_to_equilibrium(face, act, jaw, max_steps=MAX_STEPS)
        assert np.all(np.isfinite(res.x))
        signs = _signs(face, res.x).reshape(2, 6, m)
        assert (signs[:, :, keep] > 0).all(), "a corner tetrahedron changed sign"
        assert res.inverted == 0
