"""The 23 facial muscles (paper Fig. 10) with attachments defined from facial landmarks.

Three models, after Waters (1987) and Terzopoulos & Waters (1990):
- linear: a fibre from a bony origin O to a skin insertion I; skin within the cone of half-angle Ω
  around O→I and within 1.3 |O−I| of O is pulled towards O, with Waters' angular and radial cosine
  falloffs;
- sheet (frontalis): parallel fibres over a rectangle of the forehead, pulling along the surface
  tangent towards the origin edge, weight falling off across the sheet and away from the insertion edge;
- sphincter (orbicularis oris / oculi): an elliptical ring in the face plane pulling towards the
  centre, weight peaking on the ring of elliptical radius r0.
Weights are normalised per muscle, so the total force of muscle m is ``activation · f_max_mN`` on any
mesh resolution. Forces act on hypodermal nodes (layer 2); the zone is evaluated on the epidermis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.anim.face_frame import FaceFrame

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SIDES = (("right", -1.0), ("left", 1.0))


@dataclass(frozen=True)
class MuscleSpec:
    name: str
    kind: str              # "linear" | "sheet" | "sphincter"
    aus: tuple[int, ...]   # FACS action units it serves
    f_max_mN: float


def _pair(base: str, kind: str, aus: tuple[int, ...], f: float) -> list[MuscleSpec]:
    return [MuscleSpec(f"{base}_{side}", kind, aus, f) for side, _ in SIDES]


MUSCLES: tuple[MuscleSpec, ...] = (
    MuscleSpec("orbicularis_oris", "sphincter", (23, 24), 1500.0),
    MuscleSpec("orbicularis_oculi_right", "sphincter", (6, 7), 1500.0),
    MuscleSpec("orbicularis_oculi_left", "sphincter", (6, 7), 1500.0),
    *_pair("frontalis_inner", "sheet", (1,), 3500.0),
    *_pair("frontalis_outer", "sheet", (2,), 4500.0),
    *_pair("corrugator_supercilii", "linear", (4,), 3500.0),
    *_pair("levator_labii_superioris_alaeque_nasi", "linear", (9,), 1800.0),
    *_pair("levator_labii_superioris", "linear", (10,), 2000.0),
    *_pair("zygomaticus_major", "linear", (12,), 6000.0),
    *_pair("zygomaticus_minor", "linear", (11,), 3500.0),
    *_pair("risorius", "linear", (20,), 4500.0),
    *_pair("depressor_anguli_oris", "linear", (15,), 5000.0),
    *_pair("mentalis", "linear", (17,), 4500.0),
)
MUSCLE_NAMES: tuple[str, ...] = tuple(m.name for m in MUSCLES)
MUSCLE_INDEX: dict[str, int] = {n: i for i, n in enumerate(MUSCLE_NAMES)}
assert len(MUSCLES) == 23


def mirror_muscle(name: str) -> str:
    if name.endswith("_right"):
        return name[:-6] + "_left"
    if name.endswith("_left"):
        return name[:-5] + "_right"
    return name


@dataclass(frozen=True)
class Geometry:
    """Model-frame geometry of one muscle (mm)."""

    kind: str
    a: F64             # linear: origin O; sheet: insertion-edge centre; sphincter: centre
    b: F64             # linear: insertion I; sheet: origin-edge centre; sphincter: (a, b, r0) semi-axes
    width: float = 0.0  # linear: cone half-angle (deg); sheet: half-width (mm)


def muscle_geometry(lm: dict[str, F64], f: FaceFrame) -> dict[str, Geometry]:
    """Attachments of all 23 muscles from the landmarks (offsets in mm of the average face)."""

    def lerp(p: F64, q: F64, t: float) -> F64:
        return np.asarray(p) + t * (np.asarray(q) - np.asarray(p))

    g: dict[str, Geometry] = {}
    mouth = 0.25 * (lm["right_mouth_corner"] + lm["left_mouth_corner"] + lm["upper_lip_mid"] + lm["lower_lip_mid"])
    half_w = 0.5 * float(np.linalg.norm(lm["left_mouth_corner"] - lm["right_mouth_corner"]))
    g["orbicularis_oris"] = Geometry("sphincter", mouth, np.array([1.45 * half_w, 1.45 * half_w * 0.8, 0.6]))
    for side, sx in SIDES:
        def L(n: str, s: str = side) -> F64:
            return lm[f"{s}_{n}"]
        g[f"orbicularis_oculi_{side}"] = Geometry(
            "sphincter", f.offset(L("pupil"), dy=-2.0), np.array([27.0 * f.scale, 23.0 * f.scale, 0.72]))
        bi, bo = L("brow_inner"), L("brow_outer")
        b_in = f.offset(lerp(bi, bo, 0.1), dy=3.0)
        g[f"frontalis_inner_{side}"] = Geometry("sheet", b_in, f.offset(b_in, dy=48.0), 13.0 * f.scale)
        b_out = f.offset(lerp(bi, bo, 0.75), dy=3.0)
        g[f"frontalis_outer_{side}"] = Geometry("sheet", b_out, f.offset(b_out, dy=45.0), 13.0 * f.scale)
        g[f"corrugator_supercilii_{side}"] = Geometry(
            "linear", f.offset(lm["nasion"], dx=4.0 * sx, dy=-3.0, dz=-5.0), f.offset(lerp(bi, bo, 0.3), dy=10.0),
            30.0)
        # the levators run nearly vertically from the infraorbital margin / frontal process of the
        # maxilla to the upper lip: origins ~32 mm above their insertions, a little deeper
        i_llsan = f.offset(lerp(L("alar"), lm["upper_lip_mid"], 0.75), dy=-1.0)
        g[f"levator_labii_superioris_alaeque_nasi_{side}"] = Geometry(
            "linear", f.offset(i_llsan, dx=-2.0 * sx, dy=32.0, dz=-4.0), i_llsan, 26.0)
        i_lls = f.offset(lerp(lm["upper_lip_mid"], L("mouth_corner"), 0.3), dy=1.0)
        g[f"levator_labii_superioris_{side}"] = Geometry(
            "linear", f.offset(i_lls, dx=4.0 * sx, dy=32.0, dz=-4.0), i_lls, 28.0)
        g[f"zygomaticus_minor_{side}"] = Geometry(
            "linear", f.offset(L("cheekbone"), dx=-6.0 * sx, dy=-2.0, dz=-30.0),
            f.offset(lerp(L("mouth_corner"), lm["upper_lip_mid"], 0.25), dy=2.0), 18.0)
        g[f"zygomaticus_major_{side}"] = Geometry(
            "linear", f.offset(lerp(L("cheekbone"), L("tragus"), 0.3), dz=-4.0), L("mouth_corner"), 22.0)
        g[f"risorius_{side}"] = Geometry(
            "linear", f.offset(L("mouth_corner"), dx=45.0 * sx, dz=-28.0), L("mouth_corner"), 16.0)
        g[f"depressor_anguli_oris_{side}"] = Geometry(
            "linear", f.offset(L("mouth_corner"), dx=10.0 * sx, dy=-28.0, dz=-8.0), L("mouth_corner"), 22.0)
        g[f"mentalis_{side}"] = Geometry(
            "linear", f.offset(lm["lower_lip_mid"], dx=6.0 * sx, dy=-8.0, dz=-50.0),
            f.offset(lm["chin"], dx=6.0 * sx, dy=-4.0), 30.0)
    return g


def _weights(geo: Geometry, p: F64, normals: F64, f: FaceFrame) -> tuple[F64, F64]:
    """Influence weight (N,) and pull point (N, 3) per surface vertex p for one muscle."""
    n = len(p)
    if geo.kind == "linear":
        O, I_ = geo.a, geo.b
        axis = I_ - O
        rs = float(np.linalg.norm(axis))
        u = p - O
        D = np.linalg.norm(u, axis=1)
        cosmu = (u @ axis) / np.maximum(D * rs, 1e-9)
        mu = np.degrees(np.arccos(np.clip(cosmu, -1.0, 1.0)))
        rf = 1.35 * rs
        ang = np.where(mu < geo.width, np.cos(mu / geo.width * np.pi / 2), 0.0)
        rad = np.where(rs >= D, np.cos((1.0 - D / rs) * np.pi / 2),
                       np.where(rf > D, np.cos((D - rs) / (rf - rs) * np.pi / 2), 0.0))
        return ang * rad, np.broadcast_to(O, (n, 3)).copy()
    if geo.kind == "sheet":
        bottom, top = geo.a, geo.b
        up = top - bottom
        length = float(np.linalg.norm(up))
        up /= length
        rel = p - bottom
        tau = rel @ up / length
        across = np.abs(rel @ f.x) / geo.width
        w_across = np.where(across < 1.0, np.cos(across * np.pi / 2), 0.0)
        w_along = np.where((tau >= 0) & (tau < 1), np.cos(tau * np.pi / 2),
                           np.where((tau < 0) & (tau > -0.3), np.cos(-tau / 0.3 * np.pi / 2), 0.0))
        tangent = up - (normals @ up)[:, None] * normals
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
        return w_across * w_along, p + 1e4 * tangent
    c = geo.a
    ax, by, r0 = geo.b
    loc = (p - c) @ f.R()
    r = np.sqrt((loc[:, 0] / ax) ** 2 + (loc[:, 1] / by) ** 2)
    w = np.where(r < 1.0, np.cos(np.clip(np.abs(r - r0) / np.where(r < r0, r0, 1 - r0), 0, 1) * np.pi / 2), 0.0)
    w = np.where(loc[:, 2] > -40.0, w, 0.0)
    inward = -(loc[:, 0:1] / ax**2) * f.x - (loc[:, 1:2] / by**2) * f.y
    inward /= np.maximum(np.linalg.norm(inward, axis=1), 1e-12)[:, None]
    return w, p + 1e4 * inward


@dataclass(frozen=True)
class MuscleField:
    """Per-entry influence of all muscles on hypodermal nodes, flattened over muscles."""

    node: I64      # (E,) node index (hypodermis)
    muscle: I64    # (E,) muscle index
    weight: F64    # (E,) normalised per muscle, times f_max_mN
    pull: F64      # (E, 3) point the node is pulled towards, model mm
    normal: F64    # (E, 3) outward skin normal at rest: the pull acts along the surface (skin slides on bone)
    geometry: dict[str, Geometry]

    def forces(self, x: F64, act: F64, n_nodes: int) -> F64:
        """Muscle forces (n_nodes, 3) mN at node positions ``x`` for activations ``act`` (23,)."""
        a = act[self.muscle] * self.weight
        out = np.zeros((n_nodes, 3))
        on = a > 0
        if not on.any():
            return out
        d = self.pull[on] - x[self.node[on]]
        nrm = self.normal[on]
        d -= (d * nrm).sum(1)[:, None] * nrm
        d *= (a[on] / np.maximum(np.linalg.norm(d, axis=1), 1e-9))[:, None]
        for k in range(3):
            out[:, k] = np.bincount(self.node[on], weights=d[:, k], minlength=n_nodes)
        return out


def build_muscles(lm: dict[str, F64], f: FaceFrame, surface: F64, normals: F64, nv: int,
                  min_weight: float = 1e-3) -> MuscleField:
    """Assign every muscle's weights over the surface vertices; forces go to hypodermal node 2·nv + v."""
    geo = muscle_geometry(lm, f)
    nodes, mus, wts, pulls, nrms = [], [], [], [], []
    for i, spec in enumerate(MUSCLES):
        w, pull = _weights(geo[spec.name], surface, normals, f)
        keep = w > min_weight
        if not keep.any():
            continue
        wk = w[keep] / w[keep].sum() * spec.f_max_mN
        vid = np.nonzero(keep)[0]
        nodes.append(vid + 2 * nv)
        mus.append(np.full(len(vid), i))
        wts.append(wk)
        p = pull[keep]
        if spec.kind == "linear":   # the origin sits on bone: pull the hypodermal node towards it
            p = np.broadcast_to(geo[spec.name].a, p.shape).copy()
        pulls.append(p)
        nrms.append(normals[keep])
    return MuscleField(np.concatenate(nodes), np.concatenate(mus), np.concatenate(wts),
                       np.concatenate(pulls), np.concatenate(nrms), geo)
