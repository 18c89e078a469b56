"""Parametric virtual head built in code (no downloaded data), in the ``head`` frame of docs/frames.md.

Frame: origin midway between the ear canals, +X the subject's left, +Y up, +Z out of the nose; mm.

Construction (docs/simulator.md):

1. A closed base surface, star-shaped about a centre ``C``: a smooth union of a cranium ellipsoid,
   a jaw ellipsoid and a capped neck cylinder, sampled on an (azimuth, elevation) grid that is
   denser over the face. The union's crease under the jaw is the chin-neck fold.
2. Facial features displace front-facing vertices along +Z only, so a vertex keeps its (x, y);
   the ears likewise displace side vertices along ±X only:
   brow ridge, eye sockets, eyeballs under lids with an almond fissure, cheekbones, a nose (bridge,
   tip, alae, with a crease beside it), lips with a mouth slit and corner pits, nasolabial and
   labiomental folds, chin. Every feature is a smooth function of (x, y) built from the identity.
3. Nostrils are then pushed into the nose along the inward normal (a cavity opening downwards).
4. The albedo texture is evaluated texel by texel at the same (x, y) (simulator.albedo), and the
   landmarks are intersections of rays with the final mesh, so colour features, geometry and
   landmarks agree exactly.

Identity parameters vary with sex, age and ancestry (:func:`sample_identity`);
:func:`symmetric` removes every left/right difference and the mesh is then exactly mirror
symmetric (vertex ``i`` mirrors to ``mirror_index[i]``, faces too).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.landmarks import LANDMARKS

F64 = NDArray[np.float64]

ANCESTRIES = ("european", "african", "east_asian", "south_asian")
# Star centre of the base surface (head frame, mm); inside every base solid.
CENTRE = np.array([0.0, -15.0, 15.0])
N_AZIMUTH = 150       # columns around the head (even: the front midline is a vertex column)
N_ELEVATION = 80      # rings from chin-neck to crown (poles added separately)
ELEVATION_LIMIT_DEG = 86.0
TEXTURE_SIZE = (768, 1024)   # (rows, columns) of the albedo texture


@dataclass(frozen=True)
class Identity:
    """Identity parameters of a virtual subject (mm unless noted; x is half-width where named so).

    ``asymmetry_mm`` shifts right-side features (0 for :func:`symmetric`);
    ``wrinkle_depth_mm`` adds one horizontal forehead wrinkle of that depth (0 = none).
    """

    sex: str = "female"               # "female" | "male"
    age: float = 35.0                 # years
    ancestry: str = "european"
    head_width: float = 146.0         # eurion-eurion
    head_length: float = 188.0        # glabella-opisthocranion
    head_height: float = 125.0        # tragion to vertex
    face_width: float = 132.0         # bizygomatic
    face_height: float = 114.0        # nasion-menton
    jaw_width: float = 100.0          # bigonial
    neck_radius: float = 53.0
    brow_ridge: float = 3.0           # prominence of the supraorbital ridge
    brow_height: float = 16.0         # brow above the pupils
    eye_half_spacing: float = 31.0    # pupil x
    eye_width: float = 29.0           # fissure length
    eye_opening: float = 10.0         # fissure height
    eye_socket_depth: float = 7.0
    lid_fold: float = 1.0             # upper-lid fullness (epicanthic fold > 1)
    nose_length: float = 50.0         # nasion-subnasale
    nose_protrusion: float = 19.0     # subnasale-pronasale depth
    nose_width: float = 34.0          # alar width
    nose_tip_radius: float = 7.0
    nose_bridge: float = 1.0          # bridge height factor
    cheekbone: float = 4.0
    mouth_width: float = 49.0
    upper_lip: float = 6.0            # vermilion fullness
    lower_lip: float = 7.0
    chin: float = 7.0                 # chin prominence
    jowl: float = 0.0                 # age sagging
    fold_depth: float = 1.0           # nasolabial fold depth
    asymmetry_mm: float = 0.0
    wrinkle_depth_mm: float = 0.0
    skin_rgb: tuple[float, float, float] = (0.80, 0.62, 0.52)   # linear albedo in [0, 1]
    lip_rgb: tuple[float, float, float] = (0.68, 0.36, 0.36)
    hair_rgb: tuple[float, float, float] = (0.06, 0.045, 0.035)
    iris_rgb: tuple[float, float, float] = (0.30, 0.22, 0.12)
    eyebrow_density: float = 0.8
    texture_seed: int = 0

    def replace(self, **changes: object) -> Identity:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


@dataclass(frozen=True)
class FaceLayout:
    """Derived positions (head frame, mm) shared by the geometry and the albedo texture."""

    pupil: tuple[tuple[float, float], tuple[float, float]]          # ((x, y) right, (x, y) left)
    eye_inner: tuple[tuple[float, float], tuple[float, float]]
    eye_outer: tuple[tuple[float, float], tuple[float, float]]
    eye_open_up: float
    eye_open_down: float
    iris_radius: float
    pupil_radius: float
    brow_y: float
    brow_x: tuple[float, float]                                      # inner, outer |x|
    nasion_y: float
    nose_tip_y: float
    subnasale_y: float
    alar_x: float
    mouth_y: float
    mouth_half: float
    upper_lip_y: float
    lower_lip_y: float
    chin_y: float
    menton_y: float
    cheekbone_xy: tuple[float, float]
    hairline_y: float
    wrinkle_y: float
    ear_centre_zy: tuple[float, float]                               # ear outline centre (z, y)
    ear_axes_zy: tuple[float, float]
    asym: float


@dataclass
class HeadModel:
    """A virtual subject: triangle mesh in the head frame plus texture and landmarks.

    vertices (N, 3) float64 mm; faces (M, 3) int32 (counter-clockwise seen from outside);
    uv (N, 2) float32 in [0, 1] (v = 0 is the texture's first row); albedo (H, W, 3) uint8 RGB;
    landmarks maps every name of pipeline.landmarks.LANDMARKS to a head-frame point on the mesh;
    landmark_faces gives the triangle each landmark lies on. mirror_index[i] is the vertex that
    mirrors vertex i across x = 0 (exact for :func:`symmetric` identities). extras holds per-vertex
    weights: "front_weight" (facial features applied) and "nostril_weight" (inside a nostril).
    """

    identity: Identity
    layout: FaceLayout
    vertices: F64
    faces: NDArray[np.int32]
    uv: NDArray[np.float32]
    albedo: NDArray[np.uint8]
    landmarks: dict[str, F64]
    landmark_faces: dict[str, int]
    mirror_index: NDArray[np.int64]
    grid_shape: tuple[int, int] = (N_ELEVATION, N_AZIMUTH + 1)
    extras: dict[str, F64] = field(default_factory=dict)

    def landmark_array(self, names: tuple[str, ...] | None = None) -> F64:
        """Landmarks as a (K, 3) array in the order of ``names`` (default: LANDMARKS order)."""
        return np.array([self.landmarks[n] for n in (names or tuple(LANDMARKS))])


# ------------------------------------------------------------------------------ identity

def sample_identity(seed: int, *, sex: str | None = None, age: float | None = None,
                    ancestry: str | None = None) -> Identity:
    """Plausible identity parameters drawn from ``seed``; unspecified sex/age/ancestry are drawn too.

    Means and spreads follow adult anthropometry roughly: men larger with stronger brows, jaw and
    nose; noses wider and lips fuller on average for African ancestry; flatter nasal bridge, fuller
    upper lids and wider faces for East Asian ancestry; ageing lowers the brows, thins the lips,
    narrows the eye opening and deepens the folds.
    """
    rng = np.random.default_rng(seed)
    sex = sex or ("male" if rng.random() < 0.5 else "female")
    if sex not in ("male", "female"):
        raise ValueError(f"sex must be 'male' or 'female', got {sex!r}")
    age = float(age if age is not None else rng.uniform(18.0, 80.0))
    ancestry = ancestry or ANCESTRIES[int(rng.integers(len(ANCESTRIES)))]
    if ancestry not in ANCESTRIES:
        raise ValueError(f"ancestry must be one of {ANCESTRIES}, got {ancestry!r}")
    m = 1.0 if sex == "male" else 0.0
    a = np.clip((age - 20.0) / 60.0, 0.0, 1.0)
    afr, eas, sas = (ancestry == "african"), (ancestry == "east_asian"), (ancestry == "south_asian")

    def g(mean: float, sd: float) -> float:
        return float(mean + sd * rng.standard_normal())

    skin_by_ancestry = {
        "european": (0.82, 0.64, 0.54), "african": (0.38, 0.25, 0.18),
        "east_asian": (0.80, 0.64, 0.50), "south_asian": (0.58, 0.42, 0.31),
    }
    tone = np.array(skin_by_ancestry[ancestry]) * float(np.exp(0.08 * rng.standard_normal()))
    lip = tone * np.array([0.85, 0.58, 0.62])
    iris = (0.30, 0.22, 0.12) if afr or eas or sas or rng.random() < 0.5 else (0.25, 0.35, 0.45)
    hair_grey = 0.25 * a * rng.random()
    hair = tuple(float(x) for x in np.array([0.05, 0.04, 0.03]) + hair_grey * np.array([0.2, 0.2, 0.2]))
    return Identity(
        sex=sex, age=age, ancestry=ancestry,
        head_width=g(146 + 8 * m + 4 * eas, 5), head_length=g(186 + 10 * m - 8 * eas, 6),
        head_height=g(122 + 6 * m, 4), face_width=g(130 + 9 * m + 6 * eas, 5),
        face_height=g(110 + 10 * m, 5), jaw_width=g(96 + 10 * m + 2 * a, 5),
        neck_radius=g(51 + 7 * m, 2.5),
        brow_ridge=max(0.5, g(2.5 + 3.0 * m - 1.0 * eas, 0.8)), brow_height=g(17 - 2.5 * a, 1.5),
        eye_half_spacing=g(31 + 1.0 * m + 1.0 * eas, 1.2), eye_width=g(29 + 1 * m, 1.2),
        eye_opening=g(10.5 - 2.0 * a - 0.8 * eas, 0.8), eye_socket_depth=max(3.0, g(7 + 1.0 * m - 2.0 * eas, 1.0)),
        lid_fold=max(0.6, g(1.0 + 0.8 * eas + 0.4 * a, 0.15)),
        nose_length=g(48 + 5 * m + 2 * a, 3), nose_protrusion=max(12.0, g(19 + 2 * m - 3 * afr - 3 * eas, 1.5)),
        nose_width=g(33 + 3 * m + 9 * afr + 4 * eas + 3 * sas, 2), nose_tip_radius=g(7 + 1 * afr, 0.6),
        nose_bridge=max(0.3, g(1.0 - 0.35 * eas - 0.25 * afr, 0.1)),
        cheekbone=max(1.0, g(4 + 2 * eas - 1.5 * a, 1.0)),
        mouth_width=g(48 + 3 * m + 4 * afr, 2.5), upper_lip=max(2.5, g(6 + 2.5 * afr - 2 * a, 0.8)),
        lower_lip=max(3.0, g(7 + 2.5 * afr - 1.5 * a, 0.8)), chin=max(2.0, g(6 + 2 * m - 1 * eas, 1.5)),
        jowl=max(0.0, g(3 * a, 0.5)), fold_depth=max(0.2, g(0.6 + 2.0 * a, 0.3)),
        asymmetry_mm=abs(g(0.0, 0.8)), wrinkle_depth_mm=0.0,
        skin_rgb=(float(tone[0]), float(tone[1]), float(tone[2])),
        lip_rgb=(float(lip[0]), float(lip[1]), float(lip[2])), hair_rgb=(hair[0], hair[1], hair[2]),
        iris_rgb=iris, eyebrow_density=float(np.clip(g(0.8 + 0.15 * m, 0.1), 0.4, 1.0)),
        texture_seed=int(rng.integers(2**31)),
    )


def symmetric(identity: Identity) -> Identity:
    """The same identity with every left/right difference removed (exact mirror symmetry)."""
    return identity.replace(asymmetry_mm=0.0)


def face_layout(p: Identity) -> FaceLayout:
    """Feature positions derived from the identity (head frame, mm)."""
    eye_y = 10.0
    ex = p.eye_half_spacing
    inner_x, outer_x = ex - 0.45 * p.eye_width, ex + 0.55 * p.eye_width
    asym = p.asymmetry_mm
    # Right side (x < 0) carries the asymmetry: features slightly lower and wider.
    pr = (-ex - 0.3 * asym, eye_y - 0.5 * asym)
    pl = (ex, eye_y)
    nasion_y = eye_y + 8.0
    subnasale_y = nasion_y - p.nose_length
    mouth_y = subnasale_y - 0.19 * p.face_height
    menton_y = nasion_y - p.face_height
    return FaceLayout(
        pupil=(pr, pl),
        eye_inner=((-inner_x - 0.3 * asym, eye_y - 0.5 * asym + 0.3), (inner_x, eye_y + 0.3)),
        eye_outer=((-outer_x - 0.3 * asym, eye_y - 0.5 * asym + 1.2), (outer_x, eye_y + 1.2)),
        eye_open_up=0.62 * p.eye_opening, eye_open_down=0.38 * p.eye_opening,
        iris_radius=5.9, pupil_radius=1.9,
        brow_y=eye_y + p.brow_height, brow_x=(inner_x - 3.0, outer_x + 6.0),
        nasion_y=nasion_y, nose_tip_y=subnasale_y + 0.30 * p.nose_length,
        subnasale_y=subnasale_y, alar_x=p.nose_width / 2.0,
        mouth_y=mouth_y, mouth_half=p.mouth_width / 2.0,
        upper_lip_y=mouth_y + 0.45 * p.upper_lip + 1.5, lower_lip_y=mouth_y - 0.55 * p.lower_lip - 1.5,
        chin_y=menton_y + 13.0, menton_y=menton_y,
        cheekbone_xy=(p.face_width / 2.0 - 14.0, eye_y - 16.0),
        hairline_y=eye_y + p.brow_height + 48.0,
        wrinkle_y=eye_y + p.brow_height + 22.0,
        ear_centre_zy=(-14.0, -4.0), ear_axes_zy=(16.0, 0.26 * p.face_height),
        asym=asym,
    )


# ------------------------------------------------------------------------------ base surface

def _warp(n: int, lo: float, hi: float, density: F64, grid: F64) -> F64:
    """n samples in [lo, hi] spaced inversely to ``density`` evaluated on ``grid``."""
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(grid))])
    cdf /= cdf[-1]
    return np.interp(np.linspace(0.0, 1.0, n), cdf, grid) * (hi - lo) / (grid[-1] - grid[0]) \
        + lo - grid[0] * (hi - lo) / (grid[-1] - grid[0])


def _azimuths() -> F64:
    """Column azimuths (rad), −π…π inclusive (last = seam duplicate), odd about the front midline."""
    g = np.linspace(-np.pi, np.pi, 4001)
    dens = (0.22 + np.exp(-0.5 * (g / np.radians(38)) ** 2) + 0.7 * np.exp(-0.5 * (g / np.radians(14)) ** 2)
            + 0.45 * np.exp(-0.5 * ((np.abs(g) - np.radians(97)) / np.radians(9)) ** 2))     # ears
    a = _warp(N_AZIMUTH + 1, -np.pi, np.pi, dens, g)
    return 0.5 * (a - a[::-1])        # exact odd symmetry


def _elevations(wrinkle_y: float) -> F64:
    """Ring elevations (rad): dense over the face, under the chin, and over the forehead wrinkle
    band (always, so heads with and without the wrinkle share one grid)."""
    lim = np.radians(ELEVATION_LIMIT_DEG)
    g = np.linspace(-lim, lim, 4001)
    bw = np.arctan2(wrinkle_y - CENTRE[1], 85.0 - CENTRE[2])
    dens = (0.3 + np.exp(-0.5 * ((g - np.radians(-8)) / np.radians(33)) ** 2)
            + 0.6 * np.exp(-0.5 * ((g - np.radians(-12)) / np.radians(12)) ** 2)
            + 1.5 * np.exp(-0.5 * ((g - bw) / np.radians(3.0)) ** 2)
            + 0.5 * np.exp(-0.5 * ((g - np.radians(-70)) / np.radians(8.0)) ** 2))   # under the chin
    return _warp(N_ELEVATION, -lim, lim, dens, g)


def _ray_ellipsoid(d: F64, centre: F64, axes: F64) -> F64:
    """Distance from CENTRE along unit rows d to an ellipsoid that contains CENTRE."""
    o = (CENTRE - centre) / axes
    dd = d / axes
    A = np.sum(dd * dd, axis=-1)
    B = 2.0 * np.sum(dd * o, axis=-1)
    C = float(np.sum(o * o)) - 1.0
    return (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)


def _ray_neck(d: F64, radius: float, z_axis: float, y_bottom: float, y_top: float) -> F64:
    ox, oz = CENTRE[0], CENTRE[2] - z_axis
    A = d[..., 0] ** 2 + d[..., 2] ** 2
    B = 2 * (ox * d[..., 0] + oz * d[..., 2])
    C = ox * ox + oz * oz - radius * radius
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = np.where(A > 1e-12, (-B + np.sqrt(B * B - 4 * A * C)) / (2 * np.maximum(A, 1e-12)), np.inf)
        dy = d[..., 1]
        t_cap = np.where(dy < -1e-9, (y_bottom - CENTRE[1]) / np.where(dy < -1e-9, dy, -1.0),
                         np.where(dy > 1e-9, (y_top - CENTRE[1]) / np.where(dy > 1e-9, dy, 1.0), np.inf))
    return np.minimum(t_side, t_cap)


def _solids(p: Identity) -> tuple[tuple[F64, F64], tuple[F64, F64], tuple[float, float, float, float]]:
    lay_menton = 18.0 - p.face_height
    cranium = (np.array([0.0, 20.0, 94.0 - p.head_length / 2.0]),
               np.array([p.head_width / 2.0, p.head_height - 20.0, p.head_length / 2.0]))
    jaw_ay = 52.0 + 0.5 * p.jowl
    jaw = (np.array([0.0, lay_menton + jaw_ay, 8.0]), np.array([p.jaw_width / 2.0 + 2.0, jaw_ay, 80.0]))
    neck = (p.neck_radius, -22.0, -240.0, 40.0)
    return cranium, jaw, neck


def _base_radius(d: F64, p: Identity) -> F64:
    """Distance from CENTRE to the base surface along unit directions d (..., 3)."""
    cranium, jaw, neck = _solids(p)
    ts = np.stack([_ray_ellipsoid(d, *cranium), _ray_ellipsoid(d, *jaw), _ray_neck(d, *neck)])
    k = 3.0  # mm: smooth-union radius; also rounds the chin-neck fold
    tmax = ts.max(axis=0)
    return tmax + k * np.log(np.sum(np.exp((ts - tmax) / k), axis=0))


def _directions(alpha: F64, beta: F64) -> F64:
    return np.stack([np.cos(beta) * np.sin(alpha), np.sin(beta), np.cos(beta) * np.cos(alpha)], axis=-1)


def base_points(alpha: F64, beta: F64, p: Identity) -> F64:
    """Base-surface points (..., 3) at azimuth alpha / elevation beta (rad) about CENTRE."""
    d = _directions(alpha, beta)
    return CENTRE + _base_radius(d, p)[..., None] * d


def base_front_z(x: F64, y: F64, p: Identity) -> F64:
    """z of the front of the base surface at head-frame (x, y) (fixed-point on the ray from CENTRE)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    z = np.full(np.broadcast(x, y).shape, 90.0)
    for _ in range(30):
        v = np.stack(np.broadcast_arrays(x - CENTRE[0], y - CENTRE[1], z - CENTRE[2]), axis=-1)
        d = v / np.linalg.norm(v, axis=-1, keepdims=True)
        z = CENTRE[2] + _base_radius(d, p) * d[..., 2]
    return z


# ------------------------------------------------------------------------------ features

def _smax(a: F64, b: F64, k: float) -> F64:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return a * (1 - h) + b * h + k * h * (1 - h)


def _gauss(x: F64, y: F64, cx: float, cy: float, sx: float, sy: float) -> F64:
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _sigmoid(t: F64) -> F64:
    return 0.5 * (1.0 + np.tanh(t))


def eye_fissure(x: F64, y: F64, lay: FaceLayout, side: int) -> F64:
    """Signed distance-like value (mm) inside the palpebral fissure of eye ``side`` (0 right, 1 left)."""
    (xi, yi), (xo, yo) = lay.eye_inner[side], lay.eye_outer[side]
    t = (x - xi) / (xo - xi)
    yline = yi + (yo - yi) * np.clip(t, 0, 1)
    tc = np.clip(t, 0.0, 1.0)
    up = lay.eye_open_up * np.sin(np.pi * tc ** 0.8) ** 0.9
    dn = lay.eye_open_down * np.sin(np.pi * tc ** 1.1)
    inside = np.minimum(yline + up - y, y - (yline - dn))
    along = np.minimum(t, 1.0 - t) * abs(xo - xi)
    return np.minimum(inside, along)


def front_displacement(x: F64, y: F64, zb: F64, p: Identity, lay: FaceLayout) -> tuple[F64, F64]:
    """Final front-surface z at head-frame (x, y) over base z ``zb``; also the mouth-slit mask."""
    ax = np.abs(x)
    dz = np.zeros_like(zb)
    ey = lay.pupil[1][1]
    # Brow ridge: a band over both orbits, merging at the glabella.
    band = np.exp(-0.5 * ((y - (lay.brow_y - 2.0)) / 6.0) ** 2) * _sigmoid((lay.brow_x[1] + 4 - ax) / 5.0)
    dz += 1.6 * p.brow_ridge * band + 2.0 * _gauss(x, y, 0, lay.brow_y - 2, 9, 6)
    # Forehead slopes back a little above the brows; temples hollow.
    dz -= 3.0 * _gauss(ax, y, 58, ey + 20, 10, 16)
    # Eye sockets (deeper on the inner-upper side) and cheekbones.
    for side, sx in ((0, -1.0), (1, 1.0)):
        cx, cy = lay.pupil[side]
        dz -= p.eye_socket_depth * _gauss(x, y, cx - sx * 1.0, cy + 1.0, 13.0, 9.0)
        dz -= 0.4 * p.eye_socket_depth * _gauss(x, y, cx - sx * 12.0, cy + 3.0, 5.0, 6.0)
    cbx, cby = lay.cheekbone_xy
    dz += p.cheekbone * _gauss(ax, y, cbx, cby, 13.0, 10.0)
    dz -= 0.6 * p.jowl * _gauss(ax, y, cbx - 6, cby - 26, 12, 10)
    # Nasolabial fold: a crease from beside the ala to beyond the mouth corner.
    t = np.clip((lay.subnasale_y + 4 - y) / (lay.subnasale_y + 4 - (lay.mouth_y - 10)), 0.0, 1.0)
    fold_x = lay.alar_x + 4 + t * (lay.mouth_half + 7 - lay.alar_x - 4)
    in_range = _sigmoid((y - (lay.mouth_y - 12)) / 3) * _sigmoid((lay.subnasale_y + 6 - y) / 3)
    dz -= p.fold_depth * np.exp(-0.5 * ((ax - fold_x) / 2.5) ** 2) * in_range
    dz += 0.7 * p.fold_depth * np.exp(-0.5 * ((ax - fold_x + 6.0) / 5.0) ** 2) * in_range
    # Lips, philtrum and the mouth slit with its corner pits.
    mh = lay.mouth_half
    lip_taper = np.clip(1.0 - (ax / (mh + 1.0)) ** 2, 0.0, 1.0) ** 0.6
    dz += 4.0 * _gauss(x, y, 0, lay.mouth_y + 3, mh * 0.9, 8)          # mouth protrusion
    dz += p.upper_lip * 0.8 * lip_taper * np.exp(-0.5 * ((y - (lay.mouth_y + 2.5)) / 2.8) ** 2)
    dz += p.lower_lip * 0.8 * lip_taper * np.exp(-0.5 * ((y - (lay.mouth_y - 3.5)) / 3.2) ** 2)
    slit = np.clip(1.0 - (ax / (mh + 0.5)) ** 4, 0.0, 1.0) * np.exp(-0.5 * ((y - lay.mouth_y) / 0.9) ** 2)
    dz -= 4.0 * slit
    dz -= 3.0 * _gauss(ax, y, mh, lay.mouth_y, 2.2, 1.8)                    # commissure pits
    dz -= 1.0 * _gauss(x, y, 0, (lay.subnasale_y + lay.upper_lip_y) / 2, 2.5, 4.0)   # philtrum
    dz -= 3.0 * _gauss(x, y, 0, lay.lower_lip_y - 9.0, 14.0, 3.5)          # labiomental fold
    # Chin.
    dz += p.chin * _gauss(x, y, 0, lay.chin_y + 2.0, 15.0, 10.0)
    # Forehead wrinkle (for the "fine detail survives merging" test).
    if p.wrinkle_depth_mm > 0:
        dz -= p.wrinkle_depth_mm * np.exp(-0.5 * ((y - lay.wrinkle_y) / 2.5) ** 2) * _sigmoid((40 - ax) / 4)
    z = zb + dz
    # Eyes: eyeball spheres with lids of finite thickness, inside the sockets.
    R = 12.0
    for side in (0, 1):
        cx, cy = lay.pupil[side]
        apex = float(base_front_z(np.array(cx), np.array(cy), p)) - 2.5
        r2 = (x - cx) ** 2 + (y - cy) ** 2
        ball = np.where(r2 < R * R, apex - R + np.sqrt(np.maximum(R * R - r2, 0.0)), -1e3)
        fis = eye_fissure(x, y, lay, side)
        lid = (1.6 * p.lid_fold) * (1.0 - _sigmoid(fis / 0.45))
        z = _smax(z, ball + lid, 1.0)
    # Nose: bridge, dorsum, tip and alae raised over the surface built so far.
    z = _nose(x, y, z, p, lay)
    return z, slit


def _nose(x: F64, y: F64, z: F64, p: Identity, lay: FaceLayout) -> F64:
    """Raise the nose (bridge, dorsum, tip, columella, alae) over the surface z; unchanged elsewhere."""
    tip_y, sn_y, n_y = lay.nose_tip_y, lay.subnasale_y, lay.nasion_y
    z_sn = float(base_front_z(np.array(0.0), np.array(sn_y), p)) + 1.0
    z_tip = z_sn + p.nose_protrusion
    z_n = float(base_front_z(np.array(0.0), np.array(n_y), p)) + 1.0 + 2.5 * p.nose_bridge
    # Midline profile: nasion → tip (straight, slight hump), then under the tip back to subnasale.
    f = np.clip((n_y - y) / (n_y - tip_y), 0.0, 1.0)
    ridge = z_n + (z_tip - z_n) * f ** 1.1 + 1.2 * p.nose_bridge * np.sin(np.pi * f) ** 2
    below = np.clip((tip_y - y) / (tip_y - sn_y), 0.0, 1.0)
    ridge = np.where(y < tip_y, z_tip - (z_tip - z_sn) * below ** 1.5, ridge)
    ridge = np.where(y > n_y, z_n - 0.05 * (y - n_y) ** 2, ridge)
    height = np.maximum(ridge - z, 0.0) * _sigmoid((y - sn_y + 0.5) / 0.9)
    # Cross-section: smooth (C1) bump whose half-width grows towards the tip.
    hw = 7.0 + (lay.alar_x - 8.0) * np.clip((n_y - y) / (n_y - sn_y), 0.0, 1.0) ** 1.8
    body = z + height * np.clip(1.0 - (x / hw) ** 2, 0.0, 1.0) ** 1.5
    # Alae: wings either side of the lower nose, with a groove where they meet the cheek.
    ala_cx, ala_cy, ala_r = lay.alar_x - 5.5, sn_y + 5.0, 6.5
    alae = np.zeros_like(z)
    groove = np.zeros_like(z)
    for sx in (-1.0, 1.0):
        q = ((x - sx * ala_cx) / ala_r) ** 2 + ((y - ala_cy) / (ala_r * 0.8)) ** 2
        alae = np.maximum(alae, 9.0 * np.clip(1.0 - q, 0.0, 1.0) ** 1.5)
        groove += 1.8 * np.exp(-0.5 * ((np.sqrt(q) - 1.08) / 0.12) ** 2) * (y < ala_cy + 4)
    wings = np.where(alae > 0, z + alae, -1e3)
    return _smax(body, wings, 1.5) - groove


def ear_displacement(z: F64, y: F64, lay: FaceLayout) -> F64:
    """Outward (|x|) displacement of the side of the head that forms an ear, at side coords (z, y).

    A flat-topped shell that flares out towards its back rim (helix), with a bowl (concha) in
    front of it and a small tragus at the front, just ahead of the ear canal.
    """
    zc, yc = lay.ear_centre_zy
    az, ay = lay.ear_axes_zy
    # Tilt the ear back by 15°.
    c, s_ = np.cos(np.radians(15)), np.sin(np.radians(15))
    dz, dy = z - zc, y - yc
    u, v = (c * dz + s_ * dy) / az, (-s_ * dz + c * dy) / ay
    q = np.sqrt(u * u + v * v)
    flare = 5.0 + 11.0 * np.clip(0.5 - 0.5 * u, 0.0, 1.0)           # stands out more at the back
    shell = flare * np.clip(1.0 - q ** 6, 0.0, 1.0) ** 0.5
    concha = 7.0 * np.exp(-0.5 * (((u - 0.25) / 0.33) ** 2 + ((v + 0.05) / 0.3) ** 2))
    tragus = 3.0 * np.exp(-0.5 * (((z - (zc + 0.9 * az)) / 2.5) ** 2 + ((y - 0.0) / 4.0) ** 2))
    return np.maximum(shell - concha, 0.0) + tragus


def nostril_weights(v: F64, p: Identity, lay: FaceLayout) -> F64:
    """Smooth weight (0…1) of the two nostril openings on the nose underside."""
    nx = 0.42 * lay.alar_x
    ny = lay.subnasale_y + 3.0
    w = np.zeros(len(v))
    for sx in (-1.0, 1.0):
        q = ((v[:, 0] - sx * nx) / (0.22 * p.nose_width)) ** 2 + ((v[:, 1] - ny) / 3.2) ** 2
        w = np.maximum(w, np.cos(0.5 * np.pi * np.sqrt(np.minimum(q, 1.0))) ** 2)
    return w * (v[:, 2] > 60.0)


# ------------------------------------------------------------------------------ mesh

def _grid_faces(rows: int, cols: int) -> NDArray[np.int32]:
    """Quads between rings, split mirror-symmetrically about the middle column; pole fans."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1], idx[:-1, 1:]     # ring i
    c, d = idx[1:, :-1], idx[1:, 1:]       # ring i+1 (higher elevation)
    left = np.arange(cols - 1) >= (cols - 1) // 2          # columns on the +x side
    # CCW seen from outside: azimuth grows towards +x, elevation towards +y.
    m = left[None, :, None]
    t1 = np.where(m, np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    t2 = np.where(m, np.stack([a, d, c], -1), np.stack([b, d, c], -1))
    quads = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    bottom, top = rows * cols, rows * cols + 1
    j = np.arange(cols - 1)
    fan_bottom = np.stack([np.full_like(j, bottom), idx[0, j + 1], idx[0, j]], -1)
    fan_top = np.stack([np.full_like(j, top), idx[-1, j], idx[-1, j + 1]], -1)
    return np.concatenate([quads, fan_bottom, fan_top]).astype(np.int32)


def _nostrils(v: F64, p: Identity, lay: FaceLayout) -> F64:
    """Push the nose underside up and back into the nose, opening two downward-facing cavities."""
    direction = np.array([0.0, 1.0, -0.45])
    direction /= np.linalg.norm(direction)
    return v + (7.0 * nostril_weights(v, p, lay))[:, None] * direction


def _mesh_geometry(p: Identity, lay: FaceLayout) -> tuple[F64, NDArray[np.int32], NDArray[np.float32], F64, F64]:
    alpha, beta = _azimuths(), _elevations(lay.wrinkle_y)
    A, B = np.meshgrid(alpha, beta)
    pts = base_points(A, B, p)
    zb = pts[..., 2]
    front = _sigmoid((np.cos(A) - 0.35) / 0.08) * _sigmoid((zb - 20.0) / 6.0)
    zf, _ = front_displacement(pts[..., 0], pts[..., 1], zb, p, lay)
    pts[..., 2] = zb + front * (zf - zb)
    side = _sigmoid((np.abs(pts[..., 0]) - 0.85 * p.head_width / 2.0) / 2.5)
    pts[..., 0] += np.sign(pts[..., 0]) * side * ear_displacement(pts[..., 2], pts[..., 1], lay)
    lim = np.radians(ELEVATION_LIMIT_DEG)
    poles = np.stack([base_points(np.array(0.0), np.array(-np.pi / 2), p),
                      base_points(np.array(0.0), np.array(np.pi / 2), p)])
    v = np.concatenate([pts.reshape(-1, 3), poles])
    faces = _grid_faces(*A.shape)
    uu = (A + np.pi) / (2 * np.pi)
    vv = (lim - B) / (2 * lim)
    uv = np.concatenate([np.stack([uu, vv], -1).reshape(-1, 2), [[0.5, 1.0], [0.5, 0.0]]]).astype(np.float32)
    nostril = nostril_weights(v, p, lay)
    v = _nostrils(v, p, lay)
    return v, faces, uv, front, nostril


def _mirror_index(rows: int, cols: int) -> NDArray[np.int64]:
    idx = np.arange(rows * cols).reshape(rows, cols)
    return np.concatenate([idx[:, ::-1].reshape(-1), [rows * cols, rows * cols + 1]])


def ray_mesh(origin: F64, direction: F64, v: F64, faces: NDArray[np.int32]) -> tuple[F64, int]:
    """First intersection of a ray with a triangle mesh (Möller–Trumbore); (point, face index)."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    e1, e2 = b - a, c - a
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - a
    u = np.einsum("ij,ij->i", tv, pv) * inv
    qv = np.cross(tv, e1)
    w = (qv @ d) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    hit = ok & (u >= -1e-9) & (w >= -1e-9) & (u + w <= 1 + 1e-9) & (t > 0)
    if not hit.any():
        raise ValueError(f"ray from {o} along {d} misses the head mesh")
    t = np.where(hit, t, np.inf)
    k = int(np.argmin(t))
    return o + t[k] * d, k


def _landmarks(v: F64, faces: NDArray[np.int32], p: Identity, lay: FaceLayout) -> tuple[dict[str, F64], dict[str, int]]:
    back = np.array([0.0, 0.0, -1.0])
    pts: dict[str, tuple[F64, F64]] = {}

    def front(name: str, x: float, y: float) -> None:
        pts[name] = (np.array([x, y, 400.0]), back)

    (rpx, rpy), (lpx, lpy) = lay.pupil
    front("right_pupil", rpx, rpy)
    front("left_pupil", lpx, lpy)
    for side, nm in ((0, "right"), (1, "left")):
        front(f"{nm}_eye_inner", *lay.eye_inner[side])
        front(f"{nm}_eye_outer", *lay.eye_outer[side])
        sx = -1.0 if side == 0 else 1.0
        dx = -0.3 * lay.asym if side == 0 else 0.0
        dy = -0.5 * lay.asym if side == 0 else 0.0
        front(f"{nm}_brow_inner", sx * lay.brow_x[0] + dx, lay.brow_y + 1.0 + dy)
        front(f"{nm}_brow_outer", sx * lay.brow_x[1] + dx, lay.brow_y - 1.0 + dy)
        front(f"{nm}_alar", sx * (lay.alar_x + 0.5), lay.subnasale_y + 5.0)
        front(f"{nm}_mouth_corner", sx * lay.mouth_half, lay.mouth_y)
        front(f"{nm}_cheekbone", sx * lay.cheekbone_xy[0], lay.cheekbone_xy[1])
        ear_front_z = lay.ear_centre_zy[0] + 0.9 * lay.ear_axes_zy[0]
        pts[f"{nm}_tragus"] = (np.array([sx * 400.0, 0.0, ear_front_z]), np.array([-sx, 0.0, 0.0]))
    front("glabella", 0.0, lay.brow_y - 2.0)
    front("nasion", 0.0, lay.nasion_y)
    front("nose_tip", 0.0, lay.nose_tip_y)
    front("subnasale", 0.0, lay.subnasale_y + 0.5)
    front("upper_lip_mid", 0.0, lay.upper_lip_y)
    front("lower_lip_mid", 0.0, lay.lower_lip_y)
    front("chin", 0.0, lay.chin_y + 2.0)
    # Menton: lowest point of the chin, found by a ray upwards just behind the chin front.
    z_chin = float(ray_mesh(np.array([0.0, lay.chin_y, 400.0]), back, v, faces)[0][2])
    pts["menton"] = (np.array([0.0, -400.0, z_chin - 12.0]), np.array([0.0, 1.0, 0.0]))
    # Gnathion: where the bisector of the pogonion-menton corner meets the chin (ray from front-below).
    pog = ray_mesh(np.array([0.0, lay.chin_y + 2.0, 400.0]), back, v, faces)[0]
    men = ray_mesh(*pts["menton"], v, faces)[0]
    up_back = np.array([0.0, 1.0, -1.0]) / np.sqrt(2.0)
    pts["gnathion"] = (0.5 * (pog + men) - 200.0 * up_back, up_back)
    front("metopion", 0.0, lay.brow_y + 28.0)
    front("rhinion", 0.0, lay.nasion_y - 0.6 * (lay.nasion_y - lay.nose_tip_y))   # ~60 % down the dorsum
    front("supraglabella", 0.0, lay.brow_y + 10.0)
    front("mid_philtrum", 0.0, 0.5 * (lay.subnasale_y + lay.upper_lip_y))
    front("sublabiale", 0.0, lay.lower_lip_y - 9.0)          # the labiomental fold's centre line
    # Alar base: the groove around each ala (centre and radii as in _nose), posterolateral and lowest ends.
    ala_cx, ala_cy, ala_r = lay.alar_x - 5.5, lay.subnasale_y + 5.0, 6.5 * 1.08
    for side, nm in ((0, "right"), (1, "left")):
        sx = -1.0 if side == 0 else 1.0
        dx = -0.3 * lay.asym if side == 0 else 0.0
        dy = -0.5 * lay.asym if side == 0 else 0.0
        px, py = lay.pupil[side]
        front(f"{nm}_frontotemporale", sx * 0.4 * p.face_width + dx, lay.brow_y + 12.0 + dy)
        # upper and lower borders of the brow band at its middle (simulator.albedo.brow_mask at t = 0.5)
        brow_mid_x = sx * 0.5 * (lay.brow_x[0] + lay.brow_x[1]) + dx
        brow_mid_y = lay.brow_y + 3.0 * np.sin(np.pi * 0.5 ** 0.8) + dy
        front(f"{nm}_superciliare", brow_mid_x, brow_mid_y + 2.3)
        front(f"{nm}_orbitale_superius", brow_mid_x, brow_mid_y - 2.3)
        (ix, iy) = lay.eye_inner[side]
        front(f"{nm}_maxillofrontale", ix - sx * 6.0, iy + 3.0)
        front(f"{nm}_orbitale", px, py - 11.0)
        for name, ang in (("alar_curvature", 35.0), ("subalare", 65.0)):
            a = np.radians(ang)
            front(f"{nm}_{name}", sx * (ala_cx + ala_r * np.cos(a)), ala_cy - 0.8 * ala_r * np.sin(a))
        # the philtral column meets the vermilion at the peak of the Cupid's bow (|x| = 5 mm, ~0.7 mm
        # above labrale superius): 0.8 mm above that
        front(f"{nm}_crista_philtri", sx * 5.0, lay.upper_lip_y + 1.5)
        # Tissue-depth points over the frontal boss, the orbit's rim, the malar, the cheek and jaw
        # lateral to the mouth (supra-M2, occlusal line, sub-M2) and the start of the zygomatic arch.
        front(f"{nm}_frontal_eminence", sx * 28.0 + dx, lay.brow_y + 27.0 + dy)
        ox, oy = lay.eye_outer[side]
        front(f"{nm}_lateral_orbit", ox + sx * 7.0, oy + 1.0)
        front(f"{nm}_inferior_malar", sx * (lay.cheekbone_xy[0] - 4.0), lay.cheekbone_xy[1] - 14.0)
        front(f"{nm}_supra_m2", sx * (lay.mouth_half + 14.0), lay.subnasale_y - 6.0)
        front(f"{nm}_occlusal_line", sx * (lay.mouth_half + 16.0), lay.mouth_y)
        front(f"{nm}_sub_m2", sx * (lay.mouth_half + 12.0), lay.lower_lip_y - 12.0)
        front(f"{nm}_zygomatic_arch", sx * (lay.cheekbone_xy[0] + 8.0), lay.cheekbone_xy[1] + 2.0)
        # Gonion: the jaw's lateral surface at the mandibular angle, below and a little in front of tragion.
        pts[f"{nm}_gonion"] = (np.array([sx * 400.0, lay.menton_y + 0.3 * p.face_height, 8.0]),
                               np.array([-sx, 0.0, 0.0]))
    out: dict[str, F64] = {}
    tri: dict[str, int] = {}
    for name in LANDMARKS:
        o, d = pts[name]
        out[name], tri[name] = ray_mesh(o, d, v, faces)
    return out, tri


def build_head(identity: Identity) -> HeadModel:
    """Mesh, texture and landmarks of a virtual subject (about 21k triangles)."""
    from simulator.albedo import albedo_texture

    lay = face_layout(identity)
    v, faces, uv, front, nostril = _mesh_geometry(identity, lay)
    # Texel centres → base (x, y) through the same parametrisation as the vertices.
    rows, cols = TEXTURE_SIZE
    lim = np.radians(ELEVATION_LIMIT_DEG)
    tu = (np.arange(cols) + 0.5) / cols
    tv = (np.arange(rows) + 0.5) / rows
    A = tu * 2 * np.pi - np.pi      # vertex u is linear in azimuth too
    B = lim - tv * 2 * lim
    AA, BB = np.meshgrid(A, B)
    texel_pts = base_points(AA, BB, identity)
    albedo = albedo_texture(identity, lay, texel_pts[..., 0], texel_pts[..., 1], texel_pts[..., 2], AA)
    landmarks, lm_faces = _landmarks(v, faces, identity, lay)
    return HeadModel(identity=identity, layout=lay, vertices=v, faces=faces, uv=uv, albedo=albedo,
                     landmarks=landmarks, landmark_faces=lm_faces,
                     mirror_index=_mirror_index(N_ELEVATION, N_AZIMUTH + 1),
                     extras={"front_weight": front.reshape(-1), "nostril_weight": nostril})
