"""Canonical facial landmark names shared by the simulator, the station and the pipeline.

Names follow the subject's own left/right (``right_*`` is the subject's right side).
Positions travel as RGB pixel coordinates (u, v) in sessions and as model-frame mm in
reconstruction outputs (docs/frames.md).
"""

from __future__ import annotations

LANDMARKS: dict[str, str] = {
    "right_eye_outer": "exocanthion, outer corner of the right eye",
    "right_eye_inner": "endocanthion, inner corner of the right eye",
    "left_eye_inner": "endocanthion, inner corner of the left eye",
    "left_eye_outer": "exocanthion, outer corner of the left eye",
    "right_pupil": "centre of the right pupil, eye looking straight ahead",
    "left_pupil": "centre of the left pupil, eye looking straight ahead",
    "right_brow_inner": "medial end of the right eyebrow",
    "right_brow_outer": "lateral end of the right eyebrow",
    "left_brow_inner": "medial end of the left eyebrow",
    "left_brow_outer": "lateral end of the left eyebrow",
    "glabella": "most prominent point between the eyebrows",
    "nasion": "deepest point of the nasal bridge between the eyes",
    "nose_tip": "pronasale, most protruding point of the nose",
    "subnasale": "junction of the nasal septum and the upper lip",
    "right_alar": "alare, most lateral point of the right nostril wing",
    "left_alar": "alare, most lateral point of the left nostril wing",
    "right_mouth_corner": "cheilion, right corner of the mouth",
    "left_mouth_corner": "cheilion, left corner of the mouth",
    "upper_lip_mid": "labrale superius, midpoint of the upper lip vermilion border",
    "lower_lip_mid": "labrale inferius, midpoint of the lower lip vermilion border",
    "chin": "pogonion, most anterior point of the chin",
    "menton": "lowest point of the chin",
    "right_cheekbone": "zygion region, most prominent point of the right cheekbone",
    "left_cheekbone": "zygion region, most prominent point of the left cheekbone",
    "right_tragus": "tragion, notch above the right ear's tragus",
    "left_tragus": "tragion, notch above the left ear's tragus",
}

MIRROR: dict[str, str] = {
    name: (name.replace("right_", "left_") if name.startswith("right_") else name.replace("left_", "right_"))
    for name in LANDMARKS
}

# The paper's registration landmarks (Fig. 3a): eye and mouth corners, nose tip, chin, brows.
REGISTRATION_LANDMARKS: tuple[str, ...] = (
    "right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
    "nose_tip", "subnasale", "right_mouth_corner", "left_mouth_corner", "chin",
    "right_brow_inner", "left_brow_inner",
)
