"""A face-local frame built from landmarks, so muscle and skull geometry transfer to any person.

Axes (model frame, unit vectors): ``x`` towards the subject's left, ``y`` up, ``z`` out of the face.
``scale`` is the outer-canthus distance divided by the adult mean of 90 mm (Farkas 1994), so an offset
written for the average face in mm is ``scale`` times that offset on this face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.anim.errors import AnimationError

F64 = NDArray[np.float64]

REQUIRED = ("right_eye_outer", "left_eye_outer", "right_eye_inner", "left_eye_inner",
            "right_mouth_corner", "left_mouth_corner", "upper_lip_mid", "lower_lip_mid",
            "nose_tip", "chin", "right_brow_inner", "left_brow_inner", "right_brow_outer",
            "left_brow_outer", "nasion", "right_cheekbone", "left_cheekbone", "right_tragus", "left_tragus",
            "menton", "subnasale", "right_alar", "left_alar", "right_pupil", "left_pupil", "glabella")
MEAN_EX_EX_MM = 90.0


@dataclass(frozen=True)
class FaceFrame:
    origin: F64     # midpoint of the outer eye corners, model mm
    x: F64
    y: F64
    z: F64
    scale: float

    @classmethod
    def from_landmarks(cls, lm: dict[str, F64]) -> FaceFrame:
        missing = [n for n in REQUIRED if n not in lm]
        if missing:
            raise AnimationError(f"landmarks missing for animation: {', '.join(missing)}; "
                                 "place them in landmarks.json (names in pipeline/landmarks.py)")
        ro, lo = lm["right_eye_outer"], lm["left_eye_outer"]
        ex = lo - ro
        width = float(np.linalg.norm(ex))
        if width < 20.0:
            raise AnimationError(f"outer eye corners are only {width:.1f} mm apart; check the landmarks")
        x = ex / width
        mouth = 0.5 * (lm["right_mouth_corner"] + lm["left_mouth_corner"])
        origin = 0.5 * (ro + lo)
        up = origin - mouth
        y = up - np.dot(up, x) * x
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        return cls(origin, x, y, z, width / MEAN_EX_EX_MM)

    def R(self) -> F64:
        """3×3 matrix whose columns are the face axes (model from face-local)."""
        return np.stack([self.x, self.y, self.z], axis=1)

    def to_local(self, p: F64) -> F64:
        """Model-frame points (…, 3) to face-local mm (not scaled)."""
        return (np.asarray(p) - self.origin) @ self.R()

    def offset(self, base: F64, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> F64:
        """``base`` moved by (dx, dy, dz) mm of the average face along the face axes, scaled to this face."""
        return np.asarray(base) + self.scale * (dx * self.x + dy * self.y + dz * self.z)

    def derived_points(self, lm: dict[str, F64]) -> dict[str, F64]:
        """Points defined from landmarks: forehead, buccal, gonion and infraorbital (model mm)."""
        out: dict[str, F64] = {"forehead": self.offset(lm["glabella"], dy=35.0, dz=-6.0)}
        for side, sx in (("right", -1.0), ("left", 1.0)):
            corner, trag, cheek = lm[f"{side}_mouth_corner"], lm[f"{side}_tragus"], lm[f"{side}_cheekbone"]
            out[f"{side}_buccal"] = 0.5 * (corner + cheek) + self.scale * 12.0 * sx * self.x
            out[f"{side}_gonion"] = trag + 0.8 * np.dot(lm["menton"] - trag, self.y) * self.y
            out[f"{side}_infraorbital"] = self.offset(lm[f"{side}_pupil"], dy=-14.0, dz=-3.0)
        return out
