"""Accuracy of a reconstruction against a known reference (a simulated subject's true mesh and
poses). Pure functions of arrays: the pipeline never imports the simulator; tests and benchmarks
pass the truth in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import Intrinsics, apply, invert
from pipeline.recon.metrics import MeshDistance, summary
from pipeline.recon.register import rotation_angle_deg
from pipeline.render import Renderer

F64 = NDArray[np.float64]


def pose_errors(T_est: dict[str, F64], T_true: dict[str, F64], reference: str, at_point: F64
                ) -> dict[str, dict[str, float]]:
    """Error of each view's pose relative to the reference view (model_from_scanner, 4×4 each).

    Rotation error in degrees; translation error in mm as the displacement of ``at_point``
    (scanner frame of the view, e.g. the face centre) by the relative-pose error.
    """
    out = {}
    for v in T_est:
        if v == reference:
            continue
        rel_est = invert(T_est[reference]) @ T_est[v]
        rel_true = invert(T_true[reference]) @ T_true[v]
        D = rel_est @ invert(rel_true)  # in the reference scanner frame
        p = apply(rel_true, at_point[None])
        out[v] = {"rotation_deg": rotation_angle_deg(D[:3, :3]),
                  "translation_mm": float(np.linalg.norm(apply(D, p) - p))}
    return out


def to_true_model(T_est_ref: F64, T_true_ref: F64) -> F64:
    """Transform taking the reconstruction's model frame onto the true model frame, through the
    reference view (the reconstruction fixes its model frame by that view's turntable pose)."""
    return T_true_ref @ invert(T_est_ref)


def surface_errors(vertices: F64, truth_v: F64, truth_f: NDArray[np.integer]) -> F64:
    """Unsigned distances (mm) from vertices to the truth mesh (same frame)."""
    return MeshDistance(truth_v, truth_f).distance(vertices)


def signed_offsets(vertices: F64, truth_v: F64, truth_f: NDArray[np.integer]) -> F64:
    """Signed distances (mm), positive outside the truth surface (along its face normals)."""
    q, d, t = MeshDistance(truth_v, truth_f).closest(vertices)
    tri = np.asarray(truth_f)[t]
    n = np.cross(truth_v[tri[:, 1]] - truth_v[tri[:, 0]], truth_v[tri[:, 2]] - truth_v[tri[:, 0]])
    s = np.sign(np.sum((vertices - q) * n, axis=1))
    return d * np.where(s == 0, 1.0, s)


def psnr(a: NDArray[np.uint8], b: NDArray[np.uint8], mask: NDArray[np.bool_]) -> float:
    """PSNR (dB) of two RGB images over ``mask``."""
    d = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    mse = float(np.mean(d * d))
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def render_textured(vertices: F64, faces: NDArray[np.integer], uv_obj: F64, texture: NDArray[np.uint8],
                    K: Intrinsics, T_cam_from_model: F64, size: int = 400
                    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Unlit render of a textured mesh (uv in OBJ convention) and its coverage mask."""
    ren = Renderer(size, size)
    try:
        r = ren.render(vertices, faces, K, T_cam_from_mesh=T_cam_from_model,
                       uv=np.stack([uv_obj[:, 0], 1.0 - uv_obj[:, 1]], axis=1), texture=texture,
                       outputs=("color", "tri_id"))
    finally:
        ren.release()
    assert r.color is not None and r.tri_id is not None
    return r.color, r.tri_id >= 0


__all__ = ["pose_errors", "psnr", "render_textured", "signed_offsets", "summary", "surface_errors", "to_true_model"]
