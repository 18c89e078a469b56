"""Albedo texture of a virtual head, evaluated at head-frame positions (pure function).

Every texel is given the base-surface point (x, y, z) that the head's parametrisation maps it to;
since facial features only move vertices along +Z, a texel's (x, y) is also where the final
mesh shows it. So the pupils, irises, lips and brows of the texture sit exactly on the eyes,
lips and brows of the geometry (simulator.head).

Values are linear reflectance in [0, 1] stored as uint8. The laser (red, ~690 nm) sees the red
channel; hair, pupils and dense eyebrow hairs are dark enough there to drop out of a scan.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from simulator.head import FaceLayout, Identity

F64 = NDArray[np.float64]

SCLERA = np.array([0.86, 0.83, 0.79])
PUPIL = np.array([0.015, 0.012, 0.012])


def _sigmoid(t: F64) -> F64:
    return 0.5 * (1.0 + np.tanh(t))


def _value_noise(shape: tuple[int, int], cell: int, rng: np.random.Generator) -> F64:
    """Smooth noise in [-1, 1] with features ~``cell`` texels across (bilinear lattice)."""
    gh, gw = shape[0] // cell + 2, shape[1] // cell + 2
    g = rng.uniform(-1.0, 1.0, (gh, gw))
    y = np.arange(shape[0]) / cell
    x = np.arange(shape[1]) / cell
    y0, x0 = y.astype(int), x.astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    a = g[y0][:, x0]
    b = g[y0][:, x0 + 1]
    c = g[y0 + 1][:, x0]
    d = g[y0 + 1][:, x0 + 1]
    return a * (1 - fx) * (1 - fy) + b * fx * (1 - fy) + c * (1 - fx) * fy + d * fx * fy


def hair_mask(y: F64, alpha: F64, lay: FaceLayout) -> F64:
    """Soft mask (0…1) of the scalp hair: above a hairline that dips at the temples and the nape."""
    a = np.abs(alpha)
    side = np.clip((a - np.radians(45)) / np.radians(35), 0, 1)
    side = side * side * (3 - 2 * side)
    back = np.clip((a - np.radians(100)) / np.radians(60), 0, 1)
    back = back * back * (3 - 2 * back)
    line = lay.hairline_y - (lay.hairline_y - 28.0) * side - 80.0 * back
    line = line - 4.0 * np.cos(3.0 * alpha) * (1 - side)     # slight widow's-peak waviness
    return _sigmoid((y - line) / 1.5)


def brow_mask(x: F64, y: F64, lay: FaceLayout) -> F64:
    """Soft mask of the eyebrows: an arched band from the inner to the outer brow point."""
    ax = np.abs(x)
    xi, xo = lay.brow_x
    dy = np.where(x < 0, -0.5 * lay.asym, 0.0)
    dx = np.where(x < 0, -0.3 * lay.asym, 0.0) * np.sign(x)
    t = np.clip((ax + dx - xi) / (xo - xi), 0.0, 1.0)
    centre = lay.brow_y + 1.0 - 2.0 * t + 3.0 * np.sin(np.pi * t ** 0.8) + dy
    half = 3.2 * (1 - t) + 1.4 * t
    inside_x = _sigmoid((ax + dx - xi + 0.5) / 0.8) * _sigmoid((xo + 0.5 - ax - dx) / 0.8)
    return _sigmoid((half - np.abs(y - centre)) / 0.6) * inside_x


def lip_mask(x: F64, y: F64, lay: FaceLayout) -> F64:
    """Soft mask of the vermilion: between the upper and lower lip borders, pointed at the corners."""
    ax = np.abs(x)
    t = np.clip(ax / lay.mouth_half, 0.0, 1.0)
    bow = 0.9 * np.exp(-0.5 * ((ax - 5.0) / 3.0) ** 2) - 0.6 * np.exp(-0.5 * (ax / 1.8) ** 2)
    upper = lay.mouth_y + (lay.upper_lip_y - lay.mouth_y) * np.sqrt(np.maximum(1 - t ** 2.5, 0)) + bow * (1 - t)
    lower = lay.mouth_y - (lay.mouth_y - lay.lower_lip_y) * np.sqrt(np.maximum(1 - t ** 2.2, 0))
    return _sigmoid((upper - y) / 0.35) * _sigmoid((y - lower) / 0.35) * _sigmoid((lay.mouth_half - ax) / 0.4)


def albedo_texture(p: Identity, lay: FaceLayout, x: F64, y: F64, z: F64, alpha: F64) -> NDArray[np.uint8]:
    """Texture (H, W, 3) uint8 RGB for texels whose base-surface points are (x, y, z) at azimuth alpha."""
    from simulator.head import eye_fissure, nostril_weights

    rng = np.random.default_rng(p.texture_seed)
    shape = x.shape
    skin = np.asarray(p.skin_rgb, float)
    col = np.broadcast_to(skin, (*shape, 3)).copy()
    mottle = 0.04 * _value_noise(shape, 24, rng) + 0.025 * _value_noise(shape, 5, rng)
    col *= (1.0 + mottle)[..., None]
    # Cheek and nose redness, darker eyelids.
    front = _sigmoid((z - 30.0) / 5.0)
    red = (np.exp(-0.5 * (((np.abs(x) - 40) / 14) ** 2 + ((y + 12) / 12) ** 2))
           + 0.6 * np.exp(-0.5 * ((x / 8) ** 2 + ((y - lay.nose_tip_y) / 8) ** 2))) * front
    col *= (1.0 + red[..., None] * np.array([0.05, -0.06, -0.05]))
    for side in (0, 1):
        cx, cy = lay.pupil[side]
        shade = np.exp(-0.5 * (((x - cx) / 13) ** 2 + ((y - cy - 2) / 8) ** 2)) * front
        col *= (1.0 - 0.10 * shade)[..., None]
    # Lips.
    lips = (lip_mask(x, y, lay) * front)[..., None]
    col = col * (1 - lips) + np.asarray(p.lip_rgb) * (1.0 + 0.5 * mottle[..., None]) * lips
    # Eyebrows: hair strands modulated along x.
    strands = 0.5 + 0.5 * np.sin(x * 2.1 + 3.0 * _value_noise(shape, 3, rng))
    brows = (brow_mask(x, y, lay) * front * np.clip(p.eyebrow_density * (0.6 + 0.6 * strands), 0, 1))[..., None]
    hair_col = np.asarray(p.hair_rgb)
    col = col * (1 - brows) + hair_col * 1.2 * brows
    # Eyes: sclera, iris and pupil inside the palpebral fissure only (the lids cover the rest).
    for side in (0, 1):
        cx, cy = lay.pupil[side]
        fis = _sigmoid(eye_fissure(x, y, lay, side) / 0.25) * front
        r = np.hypot(x - cx, y - cy)
        iris_pat = 1.0 + 0.25 * np.sin(np.arctan2(y - cy, x - cx) * 23.0) * (r / lay.iris_radius)
        iris = _sigmoid((lay.iris_radius - r) / 0.2)[..., None]
        pupil = _sigmoid((lay.pupil_radius - r) / 0.12)[..., None]
        eye = SCLERA * (1 - iris) + np.asarray(p.iris_rgb) * iris_pat[..., None] * iris
        eye = eye * (1 - pupil) + PUPIL * pupil
        col = col * (1 - fis[..., None]) + eye * fis[..., None]
    # Nostrils: the cavities look (and are, for the laser) dark.
    pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    nostril = nostril_weights(pts, p, lay).reshape(shape)
    col *= (1.0 - 0.95 * np.clip(nostril * 2.5, 0.0, 1.0))[..., None]
    # Scalp hair.
    hair = hair_mask(y, alpha, lay)[..., None]
    hair_tex = hair_col * (1.0 + 0.35 * _value_noise(shape, 2, rng))[..., None]
    col = col * (1 - hair) + hair_tex * hair
    return np.clip(np.rint(col * 255.0), 0, 255).astype(np.uint8)
