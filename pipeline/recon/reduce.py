"""Stage 6: adaptive mesh reduction by quadric error decimation (pyfqmr), border vertices held.

Quadric error metrics remove vertices where the surface is flat (cheeks, forehead) first and keep
them where curvature is high (eyes, nose, mouth), which is the adaptive sampling the paper asks
for; pyfqmr's C++ implementation does 100k triangles in well under a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyfqmr
from numpy.typing import NDArray

from pipeline.recon.edit import boundary_edges
from pipeline.recon.metrics import MeshDistance, summary

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ReduceConfig:
    """reduction: fraction of vertices to remove; aggressiveness: pyfqmr's threshold growth."""

    reduction: float = 0.70
    aggressiveness: float = 5.0
    max_iterations: int = 200


@dataclass
class ReduceResult:
    vertices: F64
    faces: NDArray[np.int64]
    report: dict[str, object]


def _clean(v: F64, f: NDArray[np.int64]) -> tuple[F64, NDArray[np.int64]]:
    """Drop degenerate faces and unused vertices (keeps vertex order)."""
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def reduce_mesh(vertices: F64, faces: NDArray[np.int64], config: ReduceConfig) -> ReduceResult:
    """Stage 6. vertices (N, 3) model frame mm, faces (M, 3). A disk-like mesh has ≈ 2 faces per
    vertex, so the face target is set from the wanted vertex count and corrected once."""
    n_target = int(round(len(vertices) * (1.0 - config.reduction)))
    simp = pyfqmr.Simplify()
    target_faces = 2 * n_target
    v_out, f_out = vertices, faces
    for _ in range(3):
        simp.setMesh(vertices, faces)
        simp.simplify_mesh(target_count=target_faces, aggressiveness=config.aggressiveness,
                           max_iterations=config.max_iterations, preserve_border=True, verbose=False)
        vo, fo, _ = simp.getMesh()
        v_out, f_out = _clean(np.asarray(vo, np.float64), np.asarray(fo, np.int64))
        if abs(len(v_out) - n_target) <= 0.015 * n_target:
            break
        target_faces = int(target_faces * n_target / max(len(v_out), 1))
    return ReduceResult(vertices=v_out, faces=f_out,
                        report={"vertices_in": int(len(vertices)), "vertices_out": int(len(v_out)),
                                "faces_in": int(len(faces)), "faces_out": int(len(f_out)),
                                "reduction": float(1.0 - len(v_out) / len(vertices))})


def reduction_error(full_v: F64, full_f: NDArray[np.int64], red_v: F64, red_f: NDArray[np.int64],
                    stride: int = 1, k: int = 8) -> dict[str, object]:
    """Reduced vs full mesh: RMS and symmetric Hausdorff distance, and border displacement (mm).

    stride > 1 checks every stride-th vertex only; k: candidate triangles (nearest centroids) per
    point. k = 8 is the quick figure of the report and an upper bound: next to the decimated mesh's
    large triangles the closest one's centroid can be further than 8 others, so the distance is
    overestimated there. The benchmark uses all vertices and k = 64 (the same figures as k = 256)."""
    d_fr = MeshDistance(red_v, red_f, k=k).distance(full_v[::stride])
    d_rf = MeshDistance(full_v, full_f, k=k).distance(red_v[::stride])
    fb = np.unique(boundary_edges(full_f))
    rb_e = boundary_edges(red_f)
    # border vertices of the full mesh against the reduced border polyline (as thin triangles)
    seg = np.concatenate([rb_e, rb_e[:, :1]], axis=1)
    d_border = MeshDistance(red_v, seg, k=8).distance(full_v[fb]) if len(seg) else np.zeros(0)
    return {"full_to_reduced": summary(d_fr), "reduced_to_full": summary(d_rf),
            "rms_mm": float(np.sqrt(np.mean(d_fr**2))),
            "hausdorff_mm": float(max(d_fr.max(), d_rf.max())),
            "border_moved_max_mm": float(d_border.max()) if len(d_border) else 0.0, "stride": stride}
