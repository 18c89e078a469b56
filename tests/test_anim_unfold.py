"""skin.unfold_surface opens folds of the surface itself that no smoothing can open.

The seed 3 reconstruction's face.obj holds one at a nostril: where two small holes touched at a
vertex, the recon's hole filling walked both rims as one loop and fanned it from one centroid, so
four triangles share an edge and the fan turns back on itself (the decimation keeps it). Here the
same defect is made on a small dome: smoothing alone (no re-mesh) must still refuse it, and
unfold_surface must re-mesh it into an oriented surface whose tissue is valid, without moving the
open border or the surface away from the patch, and mirror-symmetrically on a symmetric mesh.
The seed 2 face.obj holds a fold of the other kind, kept here as data: a fan lying back on the
surface, an oriented surface that smoothing does not open either; the re-mesh must.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.anim import skin
from pipeline.anim.errors import AnimationError
from pipeline.anim.skin import (
    CORNER_QUALITY,
    SkinParams,
    build_skin,
    corner_quality,
    surface_folds,
    unfold_surface,
    unique_edges,
)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
N = 15          # grid vertices per side (1 mm apart)
POCKET = Path(__file__).parent / "data" / "fold_pocket_seed2.json"


def _dome() -> tuple[F64, I64, I64]:
    """A gentle dome (z = −0.02 (x² + y²) mm) on a 1 mm grid, counter-clockwise from +z, its
    triangulation mirror symmetric in x; and the grid index (N, N) of each vertex (x index, y index)."""
    xs = np.arange(N, dtype=np.float64) - N // 2
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[X.ravel(), Y.ravel(), -0.02 * (X**2 + Y**2).ravel()]
    idx = np.arange(N * N).reshape(N, N)
    mirror = idx[::-1].ravel()
    left = []
    for i in range(N // 2):
        for j in range(N - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            left += [[a, b, c], [a, c, d]]
    fl = np.array(left, dtype=np.int64)
    return v, np.concatenate([fl, mirror[fl][:, [0, 2, 1]]]), idx


def _fan_over_touching_holes(v: F64, f: I64, pairs: list[tuple[int, int]]) -> tuple[F64, I64]:
    """For each pair (a, b) of vertices whose stars share one rim vertex p, the two stars replaced as
    the recon's hole filling did at seed 3's nostril: both rims walked as one loop through p and
    fanned from one vertex (``a``, moved to the loop's centroid); ``b`` is dropped."""
    x, faces, dropped = v.copy(), f, []
    for a, b in pairs:
        rims = []
        for c in (a, b):
            nxt = {}
            for t in faces[(faces == c).any(1)]:
                k = list(t).index(c)
                nxt[int(t[(k + 1) % 3])] = int(t[(k + 2) % 3])
            rims.append(nxt)
        shared = set(rims[0]) & set(rims[1])
        assert len(shared) == 1
        p = shared.pop()
        loop: list[int] = []
        for nxt in rims:
            q = p
            while True:
                loop.append(q)
                q = nxt[q]
                if q == p:
                    break
        fan = np.array([[s, t, a] for s, t in zip(loop, loop[1:] + loop[:1], strict=True)], dtype=np.int64)
        faces = np.concatenate([faces[~((faces == a) | (faces == b)).any(1)], fan])
        x[a] = v[loop].mean(0)
        dropped.append(b)
    keep = np.ones(len(v), dtype=bool)
    keep[dropped] = False
    return x[keep], (np.cumsum(keep) - 1)[faces]


def _defect(mirrored: bool) -> tuple[F64, I64]:
    """The dome with the seed 3 defect on its left (and its mirror image on the right)."""
    v, f, idx = _dome()
    pairs = [(int(idx[2, 5]), int(idx[4, 7]))]
    if mirrored:
        pairs.append((int(idx[N - 3, 5]), int(idx[N - 5, 7])))
    return _fan_over_touching_holes(v, f, pairs)


def _border(f: I64) -> NDArray[np.bool_]:
    edges, border_e = unique_edges(f)
    out = np.zeros(int(f.max()) + 1, dtype=bool)
    out[edges[border_e].ravel()] = True
    return out


def test_smoothing_alone_cannot_open_a_fan_over_two_touching_holes(monkeypatch: pytest.MonkeyPatch) -> None:
    x, g = _defect(False)
    _, counts = np.unique(np.sort(np.concatenate([g[:, [0, 1]], g[:, [1, 2]], g[:, [2, 0]]]), axis=1),
                          axis=0, return_counts=True)
    assert counts.max() == 4                      # the seed 3 defect: four triangles on one edge
    assert surface_folds(x, g, 0.0).any()
    monkeypatch.setattr(skin, "UNFOLD_REMESHES", 0)
    with pytest.raises(AnimationError, match="fold over"):
        unfold_surface(x, g)


@pytest.mark.parametrize("mirrored", [False, True])
def test_unfold_re_meshes_the_fan_into_valid_tissue_and_keeps_the_rest(mirrored: bool) -> None:
    x, g = _defect(mirrored)
    border = _border(g)
    near = np.linalg.norm(x[:, :2] - np.array([-4.0, 0.0]), axis=1) < 4.0
    near |= np.linalg.norm(x[:, :2] - np.array([4.0, 0.0]), axis=1) < 4.0
    out, faces, index = unfold_surface(x, g)
    assert not surface_folds(out, faces, 0.0).any()
    de = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len(np.unique(de, axis=0)) == len(de)              # an oriented surface: each edge once each way
    n = np.cross(out[faces[:, 1]] - out[faces[:, 0]], out[faces[:, 2]] - out[faces[:, 0]])
    assert (n[:, 2] > 0).all()                                # every triangle faces out of the dome
    # the open border is the same loop at the same place, and the surface away from the patch stays
    assert np.array_equal(out[index[border]], x[border])
    assert _border(faces).sum() == border.sum()
    kept = index >= 0
    assert near[~kept].all() and (~kept).any()                # the re-mesh removed fan vertices only
    assert np.array_equal(out[index[~near]], x[~near])
    assert np.linalg.norm(out[index[kept]] - x[kept], axis=1).max() < 3.0
    skin_ = build_skin(out, faces, lambda p, nrm: np.full(len(p), 6.0), SkinParams())
    assert corner_quality(skin_.rest, skin_.surface_faces).min() > CORNER_QUALITY
    if mirrored:
        d, _ = cKDTree(out).query(out * np.array([-1.0, 1.0, 1.0]))
        assert d.max() < 1e-6


def test_a_fan_lying_back_on_the_surface_is_re_meshed_where_smoothing_stalls(monkeypatch: pytest.MonkeyPatch) -> None:
    doc = json.loads(POCKET.read_text())
    x, g = np.array(doc["vertices_mm"]), np.array(doc["faces"], dtype=np.int64)
    de = np.concatenate([g[:, [0, 1]], g[:, [1, 2]], g[:, [2, 0]]])
    assert len(np.unique(de, axis=0)) == len(de)              # no defect of the mesh: a fold of its shape
    assert surface_folds(x, g, 0.0).any()
    border = _border(g)
    out, faces, index = unfold_surface(x, g)
    assert not surface_folds(out, faces, 0.0).any()
    assert np.array_equal(out[index[border]], x[border])
    assert _border(faces).sum() == border.sum()
    monkeypatch.setattr(skin, "UNFOLD_REMESHES", 0)
    with pytest.raises(AnimationError, match="fold over"):
        unfold_surface(x, g)
