"""Face meshes for the animation tests, cut from the simulator's parametric head.

The reconstruction hands the animation an open face mesh (front of the head only), so the tests
cut the same from ``simulator.head``: triangles in front of the ear canals and above the neck.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from simulator.head import build_head, sample_identity, symmetric

F64 = NDArray[np.float64]


def crop_face(vertices: F64, faces: NDArray[np.integer], landmarks: dict[str, F64]
              ) -> tuple[F64, NDArray[np.int64], NDArray[np.int64]]:
    """Front of the head: triangles whose vertices lie in front of the tragi and between menton and
    the hairline. Returns compacted vertices, faces and the kept input-vertex indices."""
    trag_z = 0.5 * (landmarks["left_tragus"][2] + landmarks["right_tragus"][2])
    y_lo = landmarks["menton"][1] - 12.0
    y_hi = landmarks["glabella"][1] + 70.0
    ok = (vertices[:, 2] > trag_z + 15.0) & (vertices[:, 1] > y_lo) & (vertices[:, 1] < y_hi)
    f = np.asarray(faces, dtype=np.int64)
    f = f[ok[f].all(1)]
    keep = np.unique(f)
    remap = -np.ones(len(vertices), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    return vertices[keep], remap[f], keep


@lru_cache(maxsize=4)
def face_mesh(seed: int = 3, mirror: bool = False) -> tuple[F64, NDArray[np.int64], dict[str, F64], NDArray[np.int64]]:
    """(vertices, faces, landmarks, mirror_index) of a cropped simulator face (head frame mm).

    ``mirror_index`` maps each kept vertex to its mirror (exact only for ``mirror=True``)."""
    ident = sample_identity(seed)
    head = build_head(symmetric(ident) if mirror else ident)
    v, f, keep = crop_face(head.vertices, head.faces, head.landmarks)
    remap = -np.ones(len(head.vertices), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    mi = remap[head.mirror_index[keep]]
    return v, f, dict(head.landmarks), mi


def test_cropped_face_is_open_and_holds_the_landmarks() -> None:
    v, f, lm, mi = face_mesh(mirror=True)
    assert 3000 < len(f) < 30000
    assert (mi >= 0).all()
    assert np.allclose(v[mi] * [-1, 1, 1], v, atol=1e-6)
    d = np.linalg.norm(v[None, :, :] - lm["nose_tip"][None, None, :], axis=2).min()
    assert d < 5.0


def decimate(v: F64, f: NDArray[np.int64], target: int) -> tuple[F64, NDArray[np.int64]]:
    """Quadric decimation to about ``target`` triangles, open borders kept (pyfqmr)."""
    import pyfqmr

    s = pyfqmr.Simplify()
    s.setMesh(v, f.astype(np.int32))
    s.simplify_mesh(target_count=target, aggressiveness=5.0, preserve_border=True, verbose=False)
    vv, ff, _ = s.getMesh()
    return np.asarray(vv, dtype=np.float64), np.asarray(ff, dtype=np.int64)


def symmetric_decimate(v: F64, f: NDArray[np.int64], target: int
                       ) -> tuple[F64, NDArray[np.int64], NDArray[np.int64]]:
    """Decimate the left half (x ≥ 0, midline kept as border) and mirror it: an exactly symmetric
    mesh of about ``target`` triangles and its vertex mirror map."""
    left = f[(v[f][:, :, 0] >= -1e-9).all(1)]
    keep = np.unique(left)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    hv, hf = decimate(v[keep], remap[left], target // 2)
    mid = np.abs(hv[:, 0]) < 1e-6
    hv[mid, 0] = 0.0
    n = len(hv)
    mv = hv * [-1.0, 1.0, 1.0]
    # mirrored vertices: midline ones are shared
    idx = np.where(mid, np.arange(n), n + np.cumsum(~mid) - 1)
    allv = np.concatenate([hv, mv[~mid]])
    mf = idx[hf][:, [0, 2, 1]]                   # mirroring flips the winding
    faces = np.concatenate([hf, mf])
    mirror = np.empty(len(allv), dtype=np.int64)
    mirror[np.arange(n)] = idx
    mirror[idx] = np.arange(n)
    return allv, faces, mirror


@lru_cache(maxsize=4)
def small_face(mirror: bool = True, target: int = 4000) -> tuple[F64, NDArray[np.int64], dict[str, F64],
                                                                 NDArray[np.int64]]:
    """A face of about ``target`` triangles: the closed head is decimated first (no open border to
    preserve, so no slivers), then the face is cut out. With ``mirror`` the left half is decimated and
    mirrored, so the mesh is exactly symmetric; returns (vertices, faces, landmarks, mirror map)."""
    ident = sample_identity(3)
    head = build_head(symmetric(ident) if mirror else ident)
    hv, hf = head.vertices, np.asarray(head.faces, dtype=np.int64)
    _, full_f, _ = crop_face(hv, hf, head.landmarks)
    head_target = int(target * len(hf) / len(full_f))
    for _ in range(2):              # the decimation spends triangles unevenly: correct once
        if mirror:
            v, f, _ = symmetric_decimate(hv, hf, head_target)
        else:
            v, f = decimate(hv, hf, head_target)
        cv, cf, _ = crop_face(v, f, head.landmarks)
        head_target = int(head_target * target / len(cf))
    if mirror:
        mi = np.array([int(np.argmin(np.abs(cv - p * [-1.0, 1.0, 1.0]).sum(1))) for p in cv])
        assert np.allclose(cv[mi] * [-1.0, 1.0, 1.0], cv, atol=1e-6)
    else:
        mi = np.arange(len(cv))
    return cv, cf, dict(head.landmarks), mi


def save_test_model(out_dir: object, target: int = 2000, mirror: bool = False) -> object:
    """Write a reconstruction-style face model folder (textured, landmarks) cut from the simulator head."""
    from pathlib import Path

    from pipeline.face_model import FaceModel, save_face_model

    v, f, lm, _ = small_face(mirror, target)
    # planar texture coordinates over the face bounds, a skin-coloured texture with darker lips/brows
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    uv = (v[:, :2] - lo) / (hi - lo)
    tex = np.full((128, 128, 3), (205, 160, 140), np.uint8)
    tex[::16] = (150, 110, 100)
    save_face_model(Path(str(out_dir)), FaceModel(v, f, uv, tex, lm))
    return out_dir
