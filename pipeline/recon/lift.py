"""Landmarks of the finished model: every landmark the operator clicked in any view, in the model frame.

A landmark whose RGB pixel has a range sample is lifted by that sample (bilinear on the range grid).
Dark or hidden places have none — pupils (no laser return), the menton under the chin, a tragus at
the border of the scan — so their pixel's ray (through the calibrated RGB intrinsics,
docs/frames.md) is cast from the registered view pose into the final model-frame surface: the
surface is rendered from that view (``pipeline.render``, triangle ids), and the ray is intersected
exactly with the triangles seen around the pixel.

Each view that clicked a landmark gives one candidate. How far a candidate moves when the click
moves by one pixel (its *click sensitivity*, mm/px, from the same lift at ±1 px) is what makes it
trustworthy: small where the surface faces the camera, large at grazing incidence, at a silhouette
or where the ray slips off the surface. The candidates are averaged with inverse-variance weights
1 / sensitivity²; if they still disagree by more than ``agree_mm``, the least sensitive one is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from pipeline.geometry import Intrinsics, apply, invert, pixel_rays, project_points
from pipeline.recon.metrics import MeshDistance
from pipeline.recon.rangemesh import RangeMesh
from pipeline.recon.register import rgb_to_range_px, sample_grid
from pipeline.render import GpuMesh, Renderer

F64 = NDArray[np.float64]

OFFSETS_PX = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


@dataclass(frozen=True)
class LiftConfig:
    """window_px: half-width (RGB px) of the rendered neighbourhood whose triangles a ray is tested
    against; near_mm: a ray that misses the surface by less than this takes the surface point nearest
    to it (a pixel just beyond the border); agree_mm: candidates further than this from their
    weighted mean are not averaged, the least click-sensitive one is taken; min_sensitivity_mm:
    floor of the click sensitivity (the noise of a range sample or of the surface itself)."""

    window_px: int = 4
    near_mm: float = 3.0
    agree_mm: float = 3.0
    min_sensitivity_mm: float = 0.1


@dataclass
class Candidate:
    view: str
    method: str  # "range", "ray" (hit the surface) or "ray_nearest" (passed within near_mm of it)
    point: F64  # model frame, mm
    sensitivity_mm: float  # RMS move of the lifted point per pixel of click error


def intersect_rays(origin: F64, dirs: F64, tri: F64) -> tuple[F64, NDArray[np.int64]]:
    """First hits of rays origin + t·dirs (dirs (N, 3) unit) with triangles tri (M, 3, 3), both sides
    (Möller–Trumbore, all pairs). Returns t (N,) mm, inf where none, and the triangle row (N,), -1."""
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(dirs[:, None, :], e2[None])  # (N, M, 3)
    det = np.einsum("mk,nmk->nm", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a  # (M, 3)
    u = np.einsum("mk,nmk->nm", s, p) * inv
    q = np.cross(s, e1)  # (M, 3)
    w = (dirs @ q.T) * inv
    t = (q * e2).sum(1)[None] * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
    t = np.where(hit, t, np.inf)
    k = np.argmin(t, axis=1)
    t_best = t[np.arange(len(dirs)), k]
    return t_best, np.where(np.isfinite(t_best), k, -1)


def _nearest_on_ray(origin: F64, d: F64, pts: F64) -> tuple[int, float]:
    """Index of the point nearest to the ray origin + t·d (t > 0) and its distance (mm)."""
    rel = pts - origin
    al = rel @ d
    perp = np.linalg.norm(rel - al[:, None] * d, axis=1) + np.where(al > 0, 0.0, np.inf)
    k = int(np.argmin(perp))
    return k, float(perp[k])


class ViewCaster:
    """Rays of one view's RGB pixels into a model-frame mesh, through a render of the mesh from that view."""

    def __init__(self, renderer: Renderer, mesh: GpuMesh, vertices: F64, faces: NDArray[np.int64],
                 vertex_faces: sparse.csr_array, T_model_from_scanner: F64, K: Intrinsics, config: LiftConfig) -> None:
        self.v, self.f, self.vf, self.cfg = vertices, faces, vertex_faces, config
        self.T = T_model_from_scanner
        self.K_rgb = K.rgb()
        # the renderer is a pure pinhole: render without distortion, rays below carry it exactly
        self.K_pin = Intrinsics(self.K_rgb.fx, self.K_rgb.fy, self.K_rgb.cx, self.K_rgb.cy)
        r = renderer.draw(mesh, self.K_pin, T_cam_from_mesh=invert(T_model_from_scanner), outputs=("tri_id",))
        assert r.tri_id is not None
        self.tri_id = r.tri_id

    def cast(self, uv_rgb: F64) -> tuple[F64, str, float]:
        """Model-frame points of the rays through RGB pixels uv_rgb (N, 2) of one landmark and its offsets.

        Returns (points (N, 3), NaN where lost; method; miss distance of the centre ray, mm)."""
        rays = pixel_rays(uv_rgb, self.K_rgb)
        R, o = self.T[:3, :3], self.T[:3, 3]
        d = rays @ R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = project_points(rays, self.K_pin)
        h, w = self.tri_id.shape
        r = self.cfg.window_px
        u0, v0 = np.floor(c.min(0)).astype(int) - r, np.floor(c.max(0)).astype(int) + r + 1
        win = self.tri_id[max(u0[1], 0):min(v0[1] + 1, h), max(u0[0], 0):min(v0[0] + 1, w)]
        seen = np.unique(win[win >= 0])
        out = np.full((len(d), 3), np.nan)
        if not len(seen):
            return out, "lost", np.inf
        # triangles smaller than a pixel cover no pixel centre: add every triangle touching a seen one
        tris = np.unique(self.vf[np.unique(self.f[seen])].indices)
        t, k = intersect_rays(o, d, self.v[self.f[tris]])
        hit = k >= 0
        out[hit] = o + t[hit, None] * d[hit]
        if hit[0]:
            return out, "ray", 0.0
        # just beyond the surface's border (or through a gap): the nearest surface vertex to the ray
        pts = self.v[np.unique(self.f[tris])]
        j, miss = _nearest_on_ray(o, d[0], pts)
        if miss > self.cfg.near_mm:
            return out, "lost", miss
        out[0] = pts[j]
        return out, "ray_nearest", miss


def _sensitivity(pts: F64, floor: float) -> float:
    """RMS move (mm/px) of the offset lifts from the centre one; an offset that was lost counts as 10 mm."""
    dd = np.linalg.norm(pts[1:] - pts[0], axis=1)
    dd = np.where(np.isfinite(dd), dd, 10.0)
    return float(max(np.sqrt(np.mean(dd**2)), floor))


def view_candidates(view: str, mesh: RangeMesh, landmarks_rgb: dict[str, tuple[float, float]],
                    caster: ViewCaster, config: LiftConfig) -> dict[str, Candidate]:
    """One candidate per landmark clicked in ``view``: its range sample, else its RGB ray cast into the surface."""
    out: dict[str, Candidate] = {}
    for name, (u, v) in sorted(landmarks_rgb.items()):
        uv = np.array([u, v]) + OFFSETS_PX
        p_s, ok = sample_grid(mesh.points, rgb_to_range_px(uv))
        pts = np.where(ok[:, None], apply(caster.T, np.where(ok[:, None], p_s, 0.0)), np.nan)
        method = "range"
        if not ok.all():
            rays, how, _ = caster.cast(uv)
            pts = np.where(ok[:, None], pts, rays)
            if not ok[0]:
                method = how
        if method == "lost" or not np.all(np.isfinite(pts[0])):
            continue
        out[name] = Candidate(view, method, pts[0], _sensitivity(pts, config.min_sensitivity_mm))
    return out


def combine(cands: list[Candidate], config: LiftConfig) -> tuple[F64, str, list[Candidate]]:
    """One point from the views' candidates: inverse-variance (1/sensitivity²) mean, or the least
    sensitive candidate if they disagree by more than agree_mm."""
    P = np.array([c.point for c in cands])
    w = np.array([1.0 / c.sensitivity_mm**2 for c in cands])
    mean = (w[:, None] * P).sum(0) / w.sum()
    if len(cands) == 1:
        return mean, "single", cands
    if np.max(np.linalg.norm(P - mean, axis=1)) > config.agree_mm:
        best = min(cands, key=lambda c: c.sensitivity_mm)
        return best.point.copy(), "least_sensitive", [best]
    return mean, "weighted_mean", cands


def lift_landmarks(meshes: dict[str, RangeMesh], landmarks_rgb: dict[str, dict[str, tuple[float, float]]],
                   T_model_from_scanner: dict[str, F64], K: Intrinsics, vertices: F64, faces: NDArray[np.int64],
                   snap_vertices: F64, snap_faces: NDArray[np.int64],
                   config: LiftConfig | None = None) -> tuple[dict[str, F64], dict[str, object]]:
    """Every landmark clicked in any view, in the model frame (mm), on the surface ``snap_*``.

    meshes: the views' range meshes (scanner frame); K: range intrinsics; vertices/faces: the
    surface rays are cast into (the edited full-resolution mesh, model frame); snap_vertices/
    snap_faces: the output mesh the points are finally projected onto. Returns the points and,
    per landmark, how it was lifted (method per view, click sensitivity, views used) for report.json.
    """
    cfg = config or LiftConfig()
    size = 2 * meshes[next(iter(meshes))].points.shape[1]
    # vertex → incident faces (CSR rows)
    m = len(faces)
    vertex_faces = sparse.csr_array((np.ones(3 * m), (faces.ravel(), np.repeat(np.arange(m), 3))),
                                    shape=(len(vertices), m))
    ren = Renderer(size, size)
    try:
        gpu = ren.upload_mesh(vertices, faces)
        per_view = {v: view_candidates(v, meshes[v], landmarks_rgb.get(v, {}),
                                       ViewCaster(ren, gpu, vertices, faces, vertex_faces, T_model_from_scanner[v],
                                                  K, cfg), cfg)
                    for v in meshes if landmarks_rgb.get(v)}
    finally:
        ren.release()
    names = sorted({n for d in landmarks_rgb.values() for n in d})
    points: dict[str, F64] = {}
    report: dict[str, dict[str, object]] = {}
    for n in names:
        cands = [d[n] for d in per_view.values() if n in d]
        if not cands:
            continue
        p, how, used = combine(cands, cfg)
        points[n] = p
        report[n] = {"combined": how, "used": [c.view for c in used],
                     "views": {c.view: {"method": c.method, "click_sensitivity_mm_per_px": round(c.sensitivity_mm, 3)}
                               for c in cands}}
    if points:
        snapped, moved, _ = MeshDistance(snap_vertices, snap_faces, k=64).closest(np.array(list(points.values())))
        for n, q, m in zip(list(points), snapped, moved, strict=True):
            points[n] = q
            report[n]["snapped_mm"] = round(float(m), 3)
    methods = [c["method"] for r in report.values() for c in r["views"].values()]  # type: ignore[attr-defined]
    return points, {"landmarks": report, "not_lifted": [n for n in names if n not in points],
                    "methods": {m: methods.count(m) for m in ("range", "ray", "ray_nearest")}}
