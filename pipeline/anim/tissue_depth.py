"""Facial soft-tissue depth (skin surface to bone) over the face, from published landmark tables.

Depths are adult means (mm) of the pooled "T-Table" of Stephan & Simpson (2008, J. Forensic Sci.
53:1257) and Stephan (2017, Forensic Sci. Int. 271:84), with the nose and lid values capped where
the tissue is cartilage or a thin lid (see docs/animation.md). They are given at the canonical
landmarks (pipeline.landmarks) and at a few points derived from them (forehead, buccal, gonial),
and interpolated over the surface by inverse-distance (Shepard) weighting.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.anim.errors import AnimationError
from pipeline.anim.face_frame import FaceFrame

F64 = NDArray[np.float64]

# Soft-tissue depth at each landmark, mm (T-Table pooled adult means, rounded to 0.5 mm).
LANDMARK_DEPTH_MM: dict[str, float] = {
    "glabella": 5.5,            # g
    "nasion": 6.5,              # n
    "nose_tip": 4.0,            # over cartilage: cap (the nose is not traced deeper than its own width)
    "subnasale": 12.0,          # mid-philtrum
    "right_alar": 6.0, "left_alar": 6.0,
    "upper_lip_mid": 12.5,      # labrale superius
    "lower_lip_mid": 13.5,      # labrale inferius
    "right_mouth_corner": 13.0, "left_mouth_corner": 13.0,  # cheilion region (over canines)
    "chin": 11.0,               # pogonion
    "menton": 7.0,              # menton
    "right_brow_inner": 6.0, "left_brow_inner": 6.0,      # supraorbital (mid-supraorbital ridge)
    "right_brow_outer": 6.5, "left_brow_outer": 6.5,
    "right_eye_inner": 5.0, "left_eye_inner": 5.0,        # medial canthus (frontal process of maxilla)
    "right_eye_outer": 6.0, "left_eye_outer": 6.0,        # lateral orbit
    "right_pupil": 4.0, "left_pupil": 4.0,                # lid over the globe: capped, the globe is not tissue
    "right_cheekbone": 7.0, "left_cheekbone": 7.0,        # mid-zygomatic
    "right_tragus": 12.0, "left_tragus": 12.0,            # supraglenoid
}

# Derived points, in the face frame relative to landmark means (mm before scaling), with depths.
DERIVED_DEPTH_MM: tuple[tuple[str, float], ...] = (
    ("forehead", 4.5),          # metopion
    ("right_buccal", 22.0), ("left_buccal", 22.0),   # supra/infra M2 (cheek)
    ("right_gonion", 14.0), ("left_gonion", 14.0),   # gonion
    ("right_infraorbital", 6.5), ("left_infraorbital", 6.5),
)


def depth_points(landmarks: dict[str, F64], frame: FaceFrame) -> tuple[F64, F64]:
    """Positions (K, 3) model-frame mm and depths (K,) mm of every table point present."""
    pts: list[F64] = []
    dep: list[float] = []
    for name, d in LANDMARK_DEPTH_MM.items():
        if name in landmarks:
            pts.append(np.asarray(landmarks[name], dtype=np.float64))
            dep.append(d)
    derived = frame.derived_points(landmarks)
    for name, d in DERIVED_DEPTH_MM:
        pts.append(derived[name])
        dep.append(d)
    if len(pts) < 8:
        raise AnimationError("too few landmarks for the tissue-depth table; the face needs the canonical "
                             "landmarks of pipeline.landmarks")
    return np.array(pts), np.array(dep)


def interpolate_depth(vertices: F64, points: F64, depths: F64, power: float = 2.0) -> F64:
    """Shepard (inverse-distance) interpolation of ``depths`` at ``points`` onto ``vertices`` (N, 3), mm."""
    d2 = ((vertices[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    w = 1.0 / np.maximum(d2, 1e-6) ** (power / 2.0)
    return (w @ depths) / w.sum(1)
