"""Assembly of the physically based face: skin lattice, fitted skull, muscles, bone attachment.

``build_face(vertices, faces, landmarks, config)`` is the one entry point; everything is in the model
frame (docs/frames.md), mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.anim.face_frame import FaceFrame
from pipeline.anim.lipcut import LipCut, cut_chain, lip_chain, side_of_slit
from pipeline.anim.muscles import MuscleField, build_muscles
from pipeline.anim.skin import (
    Skin,
    SkinParams,
    build_skin,
    smooth_normals,
    unfold_surface,
    unique_edges,
    vertex_normals,
    weld_vertices,
)
from pipeline.anim.skull import Skull, fit_skull
from pipeline.anim.tissue_depth import depth_points, interpolate_depth

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
BOOL = NDArray[np.bool_]
I8 = NDArray[np.int8]
LIP_BAND_MM = 15.0      # how far above and below the lip slit the lips' jaw blending reaches


@dataclass(frozen=True)
class FaceConfig:
    """Tunable parameters (sources and meaning in docs/animation.md)."""

    skin: SkinParams = field(default_factory=SkinParams)
    skull_override: dict[str, Any] = field(default_factory=dict)
    attach_kpa_per_mm: float = 0.08     # tangential tether over bone, per hypodermal area (areolar tissue)
    slide_kpa_per_mm: float = 0.01      # tangential tether elsewhere (deep fat, buccal pad)
    support_kpa_per_mm: float = 1.0     # normal support of the hypodermis by deep structures
    mobile_support_kpa_per_mm: float = 0.2   # normal support under the lids (the lips rest on the teeth)
    attach_gap_mm: float = 6.0          # hypodermal nodes within this of bone are tethered
    volume_factor: float = 3.0          # κ / E per slab: bulk-like term of a nearly incompressible tissue
    nasal_kpa_per_mm: float = 1.0       # tether of the nasal base to the nasal spine / piriform rim
    lip_kpa_per_mm: float = 0.5         # tether of the lips to the maxilla / mandible (mucosa, frenula)
    nasal_base_mm: float = 13.0         # radius of the nasal base around the subnasale (alar bases: 0.8×)


@dataclass
class Face:
    """The assembled model; node arrays follow ``skin`` numbering (3 layers × nv)."""

    skin: Skin
    skull: Skull
    frame: FaceFrame
    muscles: MuscleField
    kinematic: BOOL          # (n,) nodes that follow the skull (mesh border)
    jaw_weight: F64          # (n,) 0..1: how much of the jaw rotation a node's anchor follows
    attach_node: I64         # (A,) hypodermal nodes tethered to the deep structures
    attach_k: F64            # (A,) tangential tether stiffness, mN/mm
    attach_kn: F64           # (A,) normal tether stiffness, mN/mm
    attach_normal: F64       # (A, 3) outward normal at rest
    over_bone: BOOL          # (A,) held to the skull (else sliding on deep tissue)
    lip_cut: LipCut          # the welded input cut along the lip line (skin vertices = lip_cut.vertices)
    slit_side: I8            # (M,) surface triangle on the upper lip +1, the lower lip -1, elsewhere 0
    landmark_names: tuple[str, ...]
    landmark_tri: I64        # (L,) triangle of ``skin.surface_faces``
    landmark_bary: F64       # (L, 3)
    volume_kpa: F64          # (3,) κ of the slab whose inner node layer is the index (1 cutis, 2 subcutis)
    skull_shrink: F64        # per-bone factor each ellipsoid was shrunk by to lie under the tissue

    def point_sides(self, points: F64) -> I8:
        """Side of the lip slit (+1 above, -1 below, 0 elsewhere) of model-frame points (N, 3) mm, by
        the rule that sorted the simulation vertices (:func:`pipeline.anim.lipcut.side_of_slit`)."""
        line = self.frame.to_local(self.skin.rest[self.lip_cut.chain])[:, :2]
        return side_of_slit(self.frame.to_local(np.asarray(points).reshape(-1, 3)), line, LIP_BAND_MM)

    def inverted(self, x: F64) -> int:
        """Inverted tissue elements at ``x``, border elements included: the solver's definition and
        guarded set (:func:`pipeline.anim.dynamics.inverted_elements`, ``guarded_elements``); the one
        count of tests, benchmarks and ``station animate``."""
        from pipeline.anim.dynamics import inverted_elements

        return int(inverted_elements(self, x).sum())

    def prescribed_elements(self) -> BOOL:
        """(2, M) prismatic elements touching a kinematic node (the border the bone moves); guarded
        like the rest, and also reported on their own (:meth:`inverted_prescribed`)."""
        m = len(self.skin.surface_faces)
        out: BOOL = np.asarray(self.kinematic[self.skin.tets].any(1).reshape(2, 6, m).any(1), dtype=bool)
        return out

    def inverted_prescribed(self, x: F64) -> int:
        """The border part of :meth:`inverted`: inverted guarded elements among :meth:`prescribed_elements`."""
        from pipeline.anim.dynamics import inverted_elements

        return int((inverted_elements(self, x) & self.prescribed_elements()).sum())

    @property
    def n(self) -> int:
        return 3 * self.skin.nv

    def landmark_positions(self, x: F64) -> F64:
        """Landmarks (L, 3) mm on the epidermis of node positions ``x``."""
        tri = self.skin.surface_faces[self.landmark_tri]
        return np.einsum("lk,lkj->lj", self.landmark_bary, x[tri])

    def _carry(self, p: F64, w: F64, jaw_deg: float) -> F64:
        moving = w > 0
        out = p.copy()
        if jaw_deg != 0.0 and moving.any():
            for wk in np.unique(w[moving]):
                sel = w == wk
                out[sel] = self.skull.jaw_transform(p[sel], jaw_deg * wk)
        return out

    def kinematic_targets(self, jaw_deg: float) -> F64:
        """Positions (n, 3) of the kinematic nodes (others: rest) with the jaw at ``jaw_deg``."""
        return self._carry(self.skin.rest, self.jaw_weight, jaw_deg)

    def attach_targets(self, jaw_deg: float) -> tuple[F64, F64]:
        """Tether anchor points (A, 3) mm and their normals (A, 3) with the jaw at ``jaw_deg``."""
        p = self.skin.rest[self.attach_node]
        w = self.jaw_weight[self.attach_node]
        t = self._carry(p, w, jaw_deg)
        n = self._carry(p + self.attach_normal, w, jaw_deg) - t
        return t, n / np.linalg.norm(n, axis=1)[:, None]


def build_face(vertices: F64, faces: I64, landmarks: dict[str, F64],
               config: FaceConfig | None = None) -> Face:
    """Build the physically based face from a surface mesh (model mm) and its landmarks.

    The welded mesh is cut along the lip line first (pipeline.anim.lipcut), so the skin's vertices
    are the welded input's followed by the lower copies of the slit's interior vertices."""
    cfg = config or FaceConfig()
    lm = {k: np.asarray(v, dtype=np.float64) for k, v in landmarks.items()}
    frame = FaceFrame.from_landmarks(lm)
    skull = fit_skull(lm, cfg.skull_override)
    pts, deps = depth_points(lm, frame)
    wv, weld = weld_vertices(vertices)
    wf = weld[np.asarray(faces, dtype=np.int64)]
    wf = wf[(wf[:, 0] != wf[:, 1]) & (wf[:, 1] != wf[:, 2]) & (wf[:, 2] != wf[:, 0])]
    # a fold of the surface itself would leave tissue no inner layer can make valid (and unguarded)
    unfolded, wf, kept = unfold_surface(wv, wf)
    gone = kept < 0
    kept[gone] = cKDTree(unfolded).query(wv[gone])[1]      # a vertex re-meshed away: its nearest
    wv, weld = unfolded, kept[weld]
    edges_w, border_e = unique_edges(wf)
    n_w = smooth_normals(vertex_normals(wv, wf)[0], edges_w)
    table = interpolate_depth(wv, pts, deps)
    shrink = skull.fit_under(wv - n_w * table[:, None])
    bone = skull.bone_depth(wv, n_w, max_mm=float(table.max()) + cfg.attach_gap_mm)
    depth = np.minimum(table, np.where(np.isfinite(bone), bone - 0.5, np.inf))

    # Lip line: the mesh is cut topologically (the copies below the slit keep their source's depth and
    # bone distance), so no tissue joins the lips and the mouth opens.
    lm_local = {k: frame.to_local(p) for k, p in lm.items()}
    border_w = np.zeros(len(wv), dtype=bool)
    border_w[edges_w[border_e].ravel()] = True
    stomion = 0.5 * (lm_local["upper_lip_mid"] + lm_local["lower_lip_mid"])
    chain = lip_chain(frame.to_local(wv), wf, lm_local["right_mouth_corner"], stomion,
                      lm_local["left_mouth_corner"], border_w)
    cut = cut_chain(wv, wf, chain)
    src = cut.source
    bone = bone[src]

    def depth_fn(v: F64, n: F64) -> F64:
        return depth[src]

    skin = build_skin(cut.vertices, cut.faces, depth_fn, cfg.skin, merge=False)
    shrink = shrink * skull.fit_under(skin.rest)        # no rest node inside the bone
    # input vertex -> vertex (the upper copy on the slit; one the unfolding re-meshed away: the nearest)
    skin.weld = weld
    nv = skin.nv
    # the slit is a cut, not the mesh border: its vertices (corners included) move freely
    slit_v = cut.is_copy.copy()
    slit_v[chain] = True
    skin.boundary = skin.boundary & ~slit_v
    local = frame.to_local(skin.rest[:nv])

    # Mobile zones: lips and lids.
    mouth_c = 0.25 * (lm_local["right_mouth_corner"] + lm_local["left_mouth_corner"]
                      + lm_local["upper_lip_mid"] + lm_local["lower_lip_mid"])
    mw = 0.5 * (lm_local["left_mouth_corner"][0] - lm_local["right_mouth_corner"][0])
    rel = local - mouth_c
    in_mouth = (rel[:, 0] / (1.25 * mw)) ** 2 + (rel[:, 1] / (0.75 * mw)) ** 2 < 1.0
    in_lids = np.zeros(nv, dtype=bool)
    for side in ("right", "left"):
        e = (lm_local[f"{side}_eye_outer"] + lm_local[f"{side}_eye_inner"]) / 2
        ew = 0.5 * abs(lm_local[f"{side}_eye_outer"][0] - lm_local[f"{side}_eye_inner"][0])
        in_lids |= ((local[:, 0] - e[0]) / (1.1 * ew)) ** 2 + ((local[:, 1] - e[1]) / (0.6 * ew)) ** 2 < 1.0
    over_bone = np.isfinite(bone) & (bone <= skin.depth + cfg.attach_gap_mm)
    mobile = in_mouth | in_lids

    # Jaw weight: 1 below the lip line, blending to 0 over 15 mm above it (quantised to 1/8 so the
    # rotation is evaluated once per level), only in front of the condyles; the corners follow halfway.
    lip = side_of_slit(local, local[chain, :2], LIP_BAND_MM)
    lip[chain[1:-1]], lip[cut.is_copy] = 1, -1
    in_w, above_line = lip != 0, lip > 0
    stomion_y = 0.5 * (lm_local["upper_lip_mid"][1] + lm_local["lower_lip_mid"][1])
    corner_y = 0.5 * (lm_local["right_mouth_corner"][1] + lm_local["left_mouth_corner"][1])
    line_y = np.where(in_w, stomion_y, corner_y)
    ramp = np.clip((line_y + 4.0 * frame.scale - local[:, 1]) / (15.0 * frame.scale), 0.0, 1.0)
    ramp = np.where(in_w & ~above_line, 1.0, np.where(in_w, 0.0, ramp))
    ramp *= np.clip((local[:, 2] - (lm_local["right_tragus"][2] + 15.0)) / 20.0, 0.0, 1.0)
    d_corner = np.minimum(np.linalg.norm(local[:, :2] - lm_local["right_mouth_corner"][:2], axis=1),
                          np.linalg.norm(local[:, :2] - lm_local["left_mouth_corner"][:2], axis=1))
    ramp *= 1.0 - 0.5 * np.exp(-((d_corner / (10.0 * frame.scale)) ** 2))
    w_v = np.round(ramp * 8.0) / 8.0
    jaw_weight = np.tile(w_v, 3)

    # Kinematic nodes follow the bone (the jaw where it carries them): the mesh border only. Tight
    # folds (nostrils, lip corners) were repaired in the inner layers (skin.repair_folds) and move
    # freely, so no region a muscle pulls on is held.
    fixed_v = skin.boundary.copy()
    kinematic = np.tile(fixed_v, 3)

    # Every free hypodermal node is tethered: held to bone where bone is near, the lips between the
    # corners firmly (lip_kpa) to the maxilla and the mandible through the labial mucosa and frenula
    # (the lower lip's anchors turn with the jaw, so the mouth opens; the upper lip, free at the cut,
    # is not lifted into the philtrum), sliding on deep tissue elsewhere, always supported along the
    # normal.
    lips = in_mouth & in_w
    held = (over_bone & ~mobile) | (in_mouth & (w_v > 0)) | lips
    # The nasal base (columella, alar bases) sits on the septal and alar cartilages, which are fixed
    # to the anterior nasal spine and the piriform rim: held firmly, the upper lip hangs from it.
    r_nose = cfg.nasal_base_mm * frame.scale
    nasal = np.linalg.norm(local - lm_local["subnasale"], axis=1) < r_nose
    for side in ("right", "left"):
        nasal |= np.linalg.norm(local - lm_local[f"{side}_alar"], axis=1) < 0.8 * r_nose
    tv = np.nonzero(~fixed_v)[0]
    area = skin.vertex_area[tv]
    attach_k = np.where(held[tv], cfg.attach_kpa_per_mm, cfg.slide_kpa_per_mm) * area
    attach_k = np.where(nasal[tv], cfg.nasal_kpa_per_mm * area, attach_k)
    attach_k = np.where(lips[tv], cfg.lip_kpa_per_mm * area, attach_k)
    held |= nasal
    attach_kn = np.where(in_lids[tv], cfg.mobile_support_kpa_per_mm, cfg.support_kpa_per_mm) * area
    attach_kn = np.maximum(attach_kn, attach_k)
    attach_node = tv + 2 * nv

    # Triangles by lip: those touching the slit by the cut's topology, the others near it by the
    # side rule at their centroid (what the render mesh and the landmarks are bound by).
    sf = skin.surface_faces
    tri_side = np.where(cut.side != 0, cut.side, side_of_slit(local[sf].mean(1), local[chain, :2], LIP_BAND_MM))

    muscles = build_muscles(lm, frame, skin.rest[:nv], n_w[src], nv)
    names = tuple(sorted(lm))
    q = np.array([lm[k] for k in names])
    tri, bary = surface_barycentric(skin.rest[:nv], sf, q,
                                    side_of_slit(frame.to_local(q), local[chain, :2], LIP_BAND_MM), tri_side)
    return Face(skin, skull, frame, muscles, kinematic, jaw_weight, attach_node, attach_k, attach_kn,
                skin.normals[tv], held[tv], cut, tri_side.astype(np.int8),
                names, tri, bary,
                np.array([0.0, cfg.volume_factor * cfg.skin.e_cutis_kpa,
                          cfg.volume_factor * cfg.skin.e_subcutis_kpa]), shrink)


def surface_barycentric(v: F64, f: I64, q: F64, q_side: I8, f_side: I8) -> tuple[I64, F64]:
    """Triangle (L,) and barycentric coordinates (L, 3) of the surface point nearest each q (L, 3) mm,
    on a triangle of the point's side of the lip slit (``q_side`` (L,), ``f_side`` (M,): +1 above,
    -1 below, 0 either)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e0, e1 = b - a, c - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-12)
    tris, barys = [], []
    for p, sp in zip(q, q_side, strict=True):
        r = p - a
        d20, d21 = (r * e0).sum(1), (r * e1).sum(1)
        w1 = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
        bc = np.clip(np.stack([1 - w1 - w2, w1, w2], 1), 0.0, 1.0)
        bc /= bc.sum(1, keepdims=True)
        pts = bc[:, :1] * a + bc[:, 1:2] * b + bc[:, 2:] * c
        k = int(np.argmin(np.where(sp * f_side < 0, np.inf, ((pts - p) ** 2).sum(1))))
        tris.append(k)
        barys.append(bc[k])
    return np.array(tris, dtype=np.int64), np.array(barys)
