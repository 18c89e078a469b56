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
    # Further standard soft-tissue landmarks (Farkas 1994), on skin the laser returns, spread over
    # forehead, orbits, nose base, lips and chin: a 45-degree view shares only 18-19 of the 26 above
    # with the front view, too few for sub-half-degree landmark-only registration at 1 mm noise
    # (docs/reconstruction.md). Gonion is seen by the side views only.
    "metopion": "metopion, midline point of the forehead between the frontal eminences",
    "right_frontotemporale": "frontotemporale, most medial point of the right temporal crest on the forehead",
    "left_frontotemporale": "frontotemporale, most medial point of the left temporal crest on the forehead",
    "right_superciliare": "superciliare, highest point of the upper border of the right eyebrow's middle",
    "left_superciliare": "superciliare, highest point of the upper border of the left eyebrow's middle",
    "right_orbitale_superius": "orbitale superius, top of the right eyebrow's lower border (upper orbit margin)",
    "left_orbitale_superius": "orbitale superius, top of the left eyebrow's lower border (upper orbit margin)",
    "right_maxillofrontale": "maxillofrontale, base of the nasal root beside the right inner eye corner",
    "left_maxillofrontale": "maxillofrontale, base of the nasal root beside the left inner eye corner",
    "right_orbitale": "orbitale, lowest point of the lower margin of the right orbit",
    "left_orbitale": "orbitale, lowest point of the lower margin of the left orbit",
    "right_alar_curvature": "alar curvature point, most posterolateral point of the right alar base's curve",
    "left_alar_curvature": "alar curvature point, most posterolateral point of the left alar base's curve",
    "right_subalare": "subalare, lower end of the right alar base where it meets the upper lip",
    "left_subalare": "subalare, lower end of the left alar base where it meets the upper lip",
    "right_crista_philtri": "crista philtri, right philtral column just above the vermilion border",
    "left_crista_philtri": "crista philtri, left philtral column just above the vermilion border",
    "sublabiale": "sublabiale, deepest midline point of the labiomental fold, below the lower lip",
    "gnathion": "soft-tissue gnathion, midline chin point midway between pogonion and menton",
    "right_gonion": "gonion, most lateral point of the right mandibular angle",
    "left_gonion": "gonion, most lateral point of the left mandibular angle",
    # Craniofacial tissue-depth landmarks (Rhine & Campbell 1980; Stephan's T-Table): the lateral
    # forehead, orbit, cheek and jaw points the front view sees give the width that fixes rotation
    # about the vertical; the midline ones the height.
    "right_frontal_eminence": "frontal eminence, most prominent point of the right frontal boss",
    "left_frontal_eminence": "frontal eminence, most prominent point of the left frontal boss",
    "right_lateral_orbit": "lateral orbit, right lateral orbital rim beside the outer eye corner",
    "left_lateral_orbit": "lateral orbit, left lateral orbital rim beside the outer eye corner",
    "right_inferior_malar": "inferior malar, lower border of the right cheekbone below its prominence",
    "left_inferior_malar": "inferior malar, lower border of the left cheekbone below its prominence",
    "right_supra_m2": "supra-M2, right cheek over the upper second molar",
    "left_supra_m2": "supra-M2, left cheek over the upper second molar",
    "right_occlusal_line": "occlusal line, right cheek at the level of the bite, lateral to the mouth",
    "left_occlusal_line": "occlusal line, left cheek at the level of the bite, lateral to the mouth",
    "right_sub_m2": "sub-M2, right mandible body below the lower second molar",
    "left_sub_m2": "sub-M2, left mandible body below the lower second molar",
    "supraglabella": "supraglabella, midline point of the forehead about 10 mm above the glabella",
    "rhinion": "rhinion, midline point of the nasal dorsum over the lower end of the nasal bones",
    "mid_philtrum": "mid-philtrum, midline point of the philtrum halfway from subnasale to labrale superius",
    "right_zygomatic_arch": "zygomatic arch, right cheekbone lateral to its prominence, where the arch begins",
    "left_zygomatic_arch": "zygomatic arch, left cheekbone lateral to its prominence, where the arch begins",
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
