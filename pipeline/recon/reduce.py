"""Stage 6: adaptive mesh reduction by quadric error decimation (pyfqmr), border vertices held,
with a Hausdorff-bounded repair.

Quadric error metrics remove vertices where the surface is flat (cheeks, forehead) first and keep
them where curvature is high (eyes, nose, mouth), which is the adaptive sampling the paper asks
for; pyfqmr's C++ implementation does 100k triangles in well under a second.

Quadrics bound the *squared plane distances summed* over a vertex's planes, not the largest
distance, so a few places can still end up far from the full mesh: a low-valence vertex of a hole
patch beside an ear, a narrow fold. After decimating, both directions of the distance (every full
vertex to the reduced surface, every reduced vertex to the full surface) are checked against
``max_error_mm``; the full mesh's triangles around every vertex beyond it are *held* and the mesh is
decimated again. A held triangle is cut loose from its neighbours (its own vertex copies), so its
vertices are border vertices, which pyfqmr keeps in place exactly; the copies are welded back
afterwards by their (bit-identical) coordinates. The held triangles are the full mesh's own, so
triangle quality there is the full mesh's.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pyfqmr
from numpy.typing import NDArray

from pipeline.recon.edit import boundary_edges
from pipeline.recon.metrics import MeshDistance, closest_among, summary

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
# candidate triangles (nearest centroids) per point of the quick pass, an upper bound of the distance
QUICK_K = 4


@dataclass(frozen=True)
class ReduceConfig:
    """reduction: fraction of vertices to remove; aggressiveness, max_iterations: pyfqmr's threshold
    growth and iteration cap; max_error_mm: the Hausdorff bound of the repair (0 = no repair), half
    of the issue's 0.2 mm so that unseen subjects keep a margin; repair_passes: decimations after the
    first one that may add held triangles."""

    reduction: float = 0.70
    aggressiveness: float = 5.0
    max_iterations: int = 200
    max_error_mm: float = 0.1
    repair_passes: int = 3


@dataclass
class ReduceResult:
    vertices: F64
    faces: I64
    report: dict[str, object]


def _clean(v: F64, f: I64) -> tuple[F64, I64]:
    """Drop degenerate faces and unused vertices (keeps vertex order)."""
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def _decimate(vertices: F64, faces: I64, held: NDArray[np.bool_], target_faces: int,
              config: ReduceConfig) -> tuple[F64, I64]:
    """One pyfqmr run with the faces ``held`` cut loose (kept exactly), then welded back."""
    v, f = vertices, faces
    if held.any():
        # each held face gets its own three vertices: all of them border vertices, which pyfqmr keeps
        copies = vertices[faces[held].ravel()]
        f = faces.copy()
        f[held] = len(vertices) + np.arange(3 * int(held.sum())).reshape(-1, 3)
        v = np.concatenate([vertices, copies])
    simp = pyfqmr.Simplify()
    simp.setMesh(v, f)
    simp.simplify_mesh(target_count=target_faces, aggressiveness=config.aggressiveness,
                       max_iterations=config.max_iterations, preserve_border=True, verbose=False)
    vo, fo, _ = simp.getMesh()
    vo, fo = np.asarray(vo, np.float64), np.asarray(fo, np.int64)
    if held.any():
        # held vertices did not move, so a copy and its original are bit-identical: weld them
        vo, inv = np.unique(vo, axis=0, return_inverse=True)
        fo = inv.reshape(-1)[fo]
    return _clean(vo, fo)


def _decimate_to_count(vertices: F64, faces: I64, held: NDArray[np.bool_], n_target: int,
                       config: ReduceConfig) -> tuple[F64, I64]:
    """Decimate to ≈ n_target vertices. Edge collapses keep the Euler characteristic χ = V − E + F
    and pyfqmr keeps the B border edges, so (with E = (3F + B) / 2) F = 2 (V − χ) − B gives the face
    target; it is corrected (at most twice) if pyfqmr stops elsewhere."""
    n_border = len(boundary_edges(faces))
    chi = len(vertices) - (3 * len(faces) + n_border) // 2 + len(faces)  # edges E = (3F + B) / 2
    target_faces = max(2 * (n_target - chi) - n_border, 1)
    v_out, f_out = vertices, faces
    for _ in range(3):
        v_out, f_out = _decimate(vertices, faces, held, target_faces, config)
        if abs(len(v_out) - n_target) <= 0.015 * n_target:
            break
        target_faces = int(target_faces * n_target / max(len(v_out), 1))
    return v_out, f_out


def exact_distances(mesh: MeshDistance, points: F64, upper: F64) -> tuple[F64, I64]:
    """Exact distance (mm) of each point to ``mesh`` and its nearest triangle, given an upper bound
    ``upper`` of each (e.g. a k-nearest-centroid search). Every triangle whose centroid lies within
    the bound plus the largest centroid-to-vertex radius is tested; a k-nearest-centroid search
    alone misses a large triangle whose centroid is far while its surface is near."""
    tri = mesh.v[mesh.f]
    r_max = float(np.linalg.norm(tri - mesh.centroids[:, None], axis=2).max())
    p = np.ascontiguousarray(points, dtype=np.float64)
    cand = mesh.tree.query_ball_point(p, upper + r_max + 1e-9, workers=-1)
    ptr = np.concatenate([[0], np.cumsum([len(x) for x in cand])]).astype(np.int64)
    idx = np.fromiter(itertools.chain.from_iterable(cand), dtype=np.int64, count=int(ptr[-1]))
    _, d, best = closest_among(p, mesh.v, mesh.f, ptr, idx)
    return d, best


def mesh_distances(src: F64, mesh: MeshDistance, exact_above: float | None = None,
                   exact_fraction: float = 0.01) -> tuple[F64, I64]:
    """Distance (mm) of every src point to ``mesh`` and its nearest triangle: a quick upper bound
    (the mesh's k nearest centroids) everywhere, replaced by the exact distance where it exceeds
    ``exact_above`` (None: for the ``exact_fraction`` largest bounds). So every value is ≥ the true
    one and exact where it matters for a bound."""
    _, d, tri = mesh.closest(src)
    if exact_above is None:
        exact_above = float(np.quantile(d, 1.0 - exact_fraction)) if len(d) else 0.0
    over = d > exact_above
    if over.any():
        d[over], tri[over] = exact_distances(mesh, src[over], d[over])
    return d, tri


def _faces_around(faces: I64, n_vertices: int, vertex_ids: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Faces with a vertex in ``vertex_ids``."""
    mark = np.zeros(n_vertices, dtype=bool)
    mark[vertex_ids] = True
    return np.asarray(mark[faces].any(axis=1))


def reduce_mesh(vertices: F64, faces: I64, config: ReduceConfig) -> ReduceResult:
    """Stage 6. vertices (N, 3) model frame mm, faces (M, 3): ≈ ``reduction`` of the vertices removed,
    border held, and (repair) no point of either mesh further than ``max_error_mm`` from the other
    unless ``repair_passes`` did not suffice (reported)."""
    v_in = np.asarray(vertices, np.float64)
    f_in = np.asarray(faces, np.int64)
    n_target = int(round(len(v_in) * (1.0 - config.reduction)))
    held = np.zeros(len(f_in), dtype=bool)
    passes: list[dict[str, float | int]] = []
    v_out, f_out = _decimate_to_count(v_in, f_in, held, n_target, config)
    full = MeshDistance(v_in, f_in, k=QUICK_K)
    for _ in range(config.repair_passes + 1 if config.max_error_mm > 0 else 0):
        bound = config.max_error_mm
        d_fr, _ = mesh_distances(v_in, MeshDistance(v_out, f_out, k=QUICK_K), bound)
        d_rf, tri_rf = mesh_distances(v_out, full, bound)
        passes.append({"held_faces": int(held.sum()), "max_full_to_reduced_mm": float(d_fr.max()),
                       "max_reduced_to_full_mm": float(d_rf.max())})
        bad_full = np.flatnonzero(d_fr > bound)
        bad_red = d_rf > bound
        if not len(bad_full) and not bad_red.any():
            break
        if len(passes) > config.repair_passes:
            break  # out of passes: the report shows the error that remains
        # hold the full mesh's 1-ring of every full vertex too far from the reduced surface, and of
        # the full triangle nearest to every reduced vertex too far from the full surface
        ids = np.concatenate([bad_full, f_in[tri_rf[bad_red]].ravel()])
        held |= _faces_around(f_in, len(v_in), ids)
        v_out, f_out = _decimate_to_count(v_in, f_in, held, n_target, config)
    last = passes[-1] if passes else {}
    return ReduceResult(vertices=v_out, faces=f_out,
                        report={"vertices_in": int(len(v_in)), "vertices_out": int(len(v_out)),
                                "faces_in": int(len(f_in)), "faces_out": int(len(f_out)),
                                "reduction": float(1.0 - len(v_out) / len(v_in)),
                                "held_faces": int(held.sum()), "repair": passes,
                                "max_error_mm": float(max(last.get("max_full_to_reduced_mm", np.nan),
                                                          last.get("max_reduced_to_full_mm", np.nan)))})


def reduction_error(full_v: F64, full_f: I64, red_v: F64, red_f: I64, stride: int = 1,
                    k: int = 8, exact_fraction: float = 0.01) -> dict[str, object]:
    """Reduced vs full mesh: RMS and symmetric Hausdorff distance, and border displacement (mm).

    stride > 1 checks every stride-th vertex only. Distances come from the k nearest triangle
    centroids (an upper bound: next to large triangles the nearest one's centroid can be further
    than k others) and are made exact for the ``exact_fraction`` largest of them, so the maxima
    (Hausdorff) are exact unless that many points were all overestimated."""

    def dist(src: F64, mesh: MeshDistance) -> F64:
        return mesh_distances(src, mesh, exact_fraction=exact_fraction)[0]

    d_fr = dist(full_v[::stride], MeshDistance(red_v, red_f, k=k))
    d_rf = dist(red_v[::stride], MeshDistance(full_v, full_f, k=k))
    fb = np.unique(boundary_edges(full_f))
    rb_e = boundary_edges(red_f)
    # border vertices of the full mesh against the reduced border polyline (as thin triangles)
    seg = np.concatenate([rb_e, rb_e[:, :1]], axis=1)
    d_border = dist(full_v[fb], MeshDistance(red_v, seg, k=k)) if len(seg) else np.zeros(0)
    return {"full_to_reduced": summary(d_fr), "reduced_to_full": summary(d_rf),
            "rms_mm": float(np.sqrt(np.mean(d_fr**2))),
            "hausdorff_mm": float(max(d_fr.max(), d_rf.max())),
            "border_moved_max_mm": float(d_border.max()) if len(d_border) else 0.0, "stride": stride}
