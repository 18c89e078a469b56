"""VIVID-class scanner optics: light-stripe triangulation range (200×200) and registered RGB (400×400).

Model (docs/simulator.md):

- The range camera is a pinhole at the scanner origin (docs/frames.md). The laser stripe is emitted
  from a mirror ``baseline_mm`` along scanner +X, toed in towards the turntable axis.
- One camera render at 401×401 samples the scene at RGB coordinates k − 0.5, so the odd samples
  are exactly the range-pixel centres (u_rgb = 2 u_range + 0.5) and the RGB image is the 2×2 box
  average of neighbouring samples (the sensor's pixel aperture). One depth render from the laser
  mirror gives the laser's shadow map.
- A range sample is missing when the surface is hidden from the laser (shadow), lit or seen at a
  grazing angle, or returns too little laser light (dark albedo × power × cos / distance²).
- Present samples get seeded depth noise (σ grows with distance² and defocus), spikes at
  reflectance and curvature edges (recorded in the truth), and quantisation to ``scale_mm``.
- The RGB image has the scanner's flash plus room light, exposure and gain, a per-view exposure
  jitter, defocus blur, shot and read noise, clipping and gamma.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.scanner_protocol import DEFAULT_SETTINGS
from pipeline.geometry import RANGE_SIZE, RGB_SIZE, Intrinsics, apply, homogeneous
from pipeline.render import GpuMesh, Lighting, Renderer

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

SCALE_MM = 1.0 / 64.0
SAMPLES = 2 * RANGE_SIZE + 1            # 401 camera samples per axis
LASER_SAMPLES = 301                     # shadow-map size: about one range pixel per sample
RGB_PIXELS = RGB_SIZE * RGB_SIZE

# Reasons a range sample is missing (SimCapture.truth.missing_reason).
PRESENT, BACKGROUND, OCCLUDED_LASER, GRAZING, DARK, OUT_OF_RANGE = 0, 1, 2, 3, 4, 5
REASON_NAMES = {PRESENT: "present", BACKGROUND: "background", OCCLUDED_LASER: "laser shadow",
                GRAZING: "grazing incidence", DARK: "dark albedo", OUT_OF_RANGE: "outside depth of range"}

@dataclass
class SceneMesh:
    """A textured mesh in its own frame, placed in the ``model`` frame by ``T_model_from_object``.

    Faces are counter-clockwise seen from outside (the scanner renders front faces only).
    """

    name: str
    vertices: F64
    faces: NDArray[np.int32]
    uv: NDArray[np.float32]
    texture: NDArray[np.uint8]
    T_model_from_object: F64
    landmarks: dict[str, F64] = field(default_factory=dict)
    info: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class OpticsConfig:
    """Fixed properties of the simulated scanner (mm, degrees)."""

    baseline_mm: float = 150.0           # laser mirror offset along scanner +X
    toe_in_distance_mm: float = 1000.0   # the laser fan is aimed at this depth on the optical axis
    noise_sigma_mm: float = 0.1          # depth noise σ at 1000 mm, in focus, strong return
    spikes: bool = True
    spike_rate: float = 0.25             # probability of a spike on a full-strength edge sample
    spike_mm: tuple[float, float] = (1.0, 4.0)
    max_incidence_deg: float = 75.0      # to the camera and to the laser
    dark_threshold: float = 0.07         # minimum laser return (relative units) for a range sample
    depth_of_field_mm: float = 300.0
    rgb_read_noise: float = 0.004        # in linear units of full scale, at 0 dB
    rgb_exposure_jitter: float = 0.06    # relative σ of exposure between captures
    scale_mm: float = SCALE_MM

    def __post_init__(self) -> None:
        if self.noise_sigma_mm < 0:
            raise ValueError(f"noise σ must be ≥ 0 mm, got {self.noise_sigma_mm}")
        if self.baseline_mm <= 0:
            raise ValueError(f"laser baseline must be positive, got {self.baseline_mm} mm")


@dataclass
class ScanResult:
    """One synthesised scan and its per-sample truth (range grid 200×200, RGB 400×400)."""

    range_mm: F32                       # quantised, NaN missing
    rgb: NDArray[np.uint8]
    true_depth_mm: F32                  # noise-free surface depth at each range pixel centre, NaN background
    missing_reason: NDArray[np.uint8]   # see REASON_NAMES
    spike_mask: NDArray[np.bool_]
    K_range: Intrinsics
    depth_rgb_samples: F32              # (401, 401) noise-free depth at RGB coordinates k - 0.5
    timings_ms: dict[str, float]


def laser_pose(cfg: OpticsConfig) -> F64:
    """T_laser_from_scanner: laser frame at the mirror, +Z towards the aim point, +Y like the scanner."""
    origin = np.array([cfg.baseline_mm, 0.0, 0.0])
    z = np.array([0.0, 0.0, cfg.toe_in_distance_mm]) - origin
    z /= np.linalg.norm(z)
    y = np.array([0.0, 1.0, 0.0])
    x = np.cross(y, z)
    R_scanner_from_laser = np.stack([x, y, z], axis=1)
    return homogeneous(R_scanner_from_laser.T, -R_scanner_from_laser.T @ origin)


class ScannerOptics:
    """Synthesises scans of uploaded meshes; keeps one GL context and the uploaded meshes."""

    def __init__(self, config: OpticsConfig | None = None) -> None:
        self.config = config or OpticsConfig()
        self.renderer = Renderer(SAMPLES, SAMPLES)
        self.laser_renderer = Renderer(LASER_SAMPLES, LASER_SAMPLES)
        self._meshes: dict[tuple[int, int], GpuMesh] = {}
        self._noise: NDArray[np.float32] | None = None

    def upload(self, mesh: SceneMesh, renderer: Renderer | None = None) -> GpuMesh:
        """Upload (once per renderer) and return the GPU copy of a scene mesh."""
        r = renderer or self.renderer
        key = (id(mesh), id(r))
        if key not in self._meshes:
            self._meshes[key] = r.upload_mesh(mesh.vertices, mesh.faces, uv=mesh.uv, texture=mesh.texture)
        return self._meshes[key]

    def _noise_bank(self) -> NDArray[np.float32]:
        """A fixed bank of unit Gaussian samples; each RGB frame reads it from a random offset.

        Drawing 480k fresh normals per frame would cost more than the rest of the RGB model.
        """
        if self._noise is None:
            self._noise = np.random.default_rng(90210).standard_normal(4 * RGB_PIXELS * 3, dtype=np.float32)
        return self._noise

    def close(self) -> None:
        self.renderer.release()
        self.laser_renderer.release()
        self._meshes.clear()

    def scan(self, mesh: SceneMesh, T_scanner_from_object: F64, K_range: Intrinsics,
             settings: Mapping[str, float], rng: np.random.Generator,
             sweep_poses: list[F64] | None = None,
             range_window_mm: tuple[float, float] = (0.0, np.inf)) -> ScanResult:
        """Synthesise one scan of ``mesh`` at pose ``T_scanner_from_object``.

        K_range: true range-camera intrinsics (200×200 pixels) for this zoom.
        sweep_poses: if given, the subject moved during the stripe sweep; the range columns are
        split into len(sweep_poses) bands, each rendered at its pose (the RGB uses the last).
        settings: scan settings (docs/architecture.md keys; missing keys take the device defaults).
        range_window_mm: depths the range encoding can represent; samples outside are missing.
        """
        cfg = self.config
        s = {**DEFAULT_SETTINGS, **{k: float(v) for k, v in settings.items()}}
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        gpu = self.upload(mesh)
        Kr = K_range.rgb()
        K401 = Intrinsics(Kr.fx, Kr.fy, Kr.cx + 0.5, Kr.cy + 0.5)
        lighting = Lighting(ambient=0.10, lights=(((0.0, -0.25, -1.0), 0.50), ((-0.6, -0.8, -0.5), 0.22)),
                            specular=0.05, shininess=25.0)
        cam = self.renderer.draw(gpu, K401, T_cam_from_mesh=T_scanner_from_object, lighting=lighting,
                                 outputs=("color", "albedo", "depth", "normal"), cull_back_faces=True)
        t["camera_pass"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        assert cam.depth_mm is not None and cam.color is not None
        depth401 = cam.depth_mm
        z = depth401[1::2, 1::2].copy()
        odd = slice(1, None, 2)                     # the 401-sample grid at range-pixel centres
        normal = cam.sample("normal", odd, odd)
        albedo_red = cam.sample("albedo", odd, odd)[:, :, 0].astype(np.float32) / 255.0
        if sweep_poses:
            z, normal, albedo_red = self._sweep(gpu, K401, sweep_poses, z, normal, albedo_red)
        t["camera_decode_and_sweep"] = (time.perf_counter() - t1) * 1e3

        # Laser shadow map from the mirror.
        t1 = time.perf_counter()
        T_laser_from_scanner = laser_pose(cfg)
        K_laser = Intrinsics.for_field_of_view(min(s["fov_deg"] + 6.0, 66.0), LASER_SAMPLES)
        T_lo = T_laser_from_scanner @ (sweep_poses[-1] if sweep_poses else T_scanner_from_object)
        las = self.laser_renderer.draw(self.upload(mesh, self.laser_renderer), K_laser, T_cam_from_mesh=T_lo,
                                       outputs=("depth",), cull_back_faces=True)
        assert las.depth_mm is not None
        t["laser_pass"] = (time.perf_counter() - t1) * 1e3

        t1 = time.perf_counter()
        v, u = np.mgrid[0:RANGE_SIZE, 0:RANGE_SIZE].astype(np.float32)
        xs = (u - np.float32(K_range.cx)) / np.float32(K_range.fx) * z
        ys = (v - np.float32(K_range.cy)) / np.float32(K_range.fy) * z
        P = np.stack([xs, ys, z], axis=-1)                       # scanner frame, NaN where background
        reason = np.where(np.isnan(z), BACKGROUND, PRESENT).astype(np.uint8)
        fg = reason == PRESENT
        Pf = P[fg].astype(np.float64)
        nf = normal[fg].astype(np.float64)
        to_cam = -Pf / np.linalg.norm(Pf, axis=1, keepdims=True)
        laser_o = np.array([cfg.baseline_mm, 0.0, 0.0])
        to_las = laser_o - Pf
        dist_las = np.linalg.norm(to_las, axis=1)
        to_las /= dist_las[:, None]
        cos_cam = np.einsum("ij,ij->i", nf, to_cam)
        nf = np.where(cos_cam[:, None] < 0, -nf, nf)            # orient towards the camera
        cos_cam = np.abs(cos_cam)
        cos_las = np.einsum("ij,ij->i", nf, to_las)
        # Shadow test against the laser depth map (nearest sample, slope-scaled bias).
        PL = apply(T_laser_from_scanner, Pf)
        ul = K_laser.fx * PL[:, 0] / PL[:, 2] + K_laser.cx
        vl = K_laser.fy * PL[:, 1] / PL[:, 2] + K_laser.cy
        iu = np.clip(np.rint(ul).astype(int), 0, LASER_SAMPLES - 1)
        iv = np.clip(np.rint(vl).astype(int), 0, LASER_SAMPLES - 1)
        dl = las.depth_mm[iv, iu].astype(np.float64)
        px_mm = PL[:, 2] / K_laser.fx
        tan_l = np.sqrt(np.maximum(1.0 - cos_las ** 2, 0.0)) / np.maximum(np.abs(cos_las), 0.05)
        bias = 0.3 + 1.5 * px_mm * np.minimum(tan_l, 10.0)
        shadow = ~(PL[:, 2] <= np.nan_to_num(dl, nan=np.inf) + bias) | (cos_las <= 0.0)
        cos_max = np.cos(np.radians(cfg.max_incidence_deg))
        grazing = (cos_cam < cos_max) | (cos_las < cos_max)
        power = s["laser_power_pct"] / 100.0
        zr = Pf[:, 2] / 1000.0
        signal = power * albedo_red[fg] * np.clip(cos_las, 0, 1) / (zr * zr)
        dark = signal < cfg.dark_threshold
        out_of_range = (Pf[:, 2] <= range_window_mm[0]) | (Pf[:, 2] > range_window_mm[1])
        r = np.full(len(Pf), PRESENT, np.uint8)
        r[dark] = DARK
        r[grazing] = GRAZING
        r[shadow] = OCCLUDED_LASER
        r[out_of_range] = OUT_OF_RANGE
        reason[fg] = r
        t["visibility"] = (time.perf_counter() - t1) * 1e3

        # Depth noise, spikes, quantisation.
        t1 = time.perf_counter()
        ok = reason == PRESENT
        zt = z.astype(np.float64)
        defocus = (zt - s["focus_mm"]) / cfg.depth_of_field_mm
        sigma = cfg.noise_sigma_mm * (zt / 1000.0) ** 2 * (1.0 + defocus ** 2)
        strength = np.ones_like(zt)
        strength[fg] = np.sqrt(0.5 / np.clip(signal, 0.05, None)).clip(0.6, 3.0)
        noise = rng.standard_normal(zt.shape) * sigma * strength
        meas = zt + noise
        spike = np.zeros(z.shape, bool)
        if cfg.spikes:
            edge = _edge_strength(albedo_red, zt)
            spike = ok & (rng.random(z.shape) < cfg.spike_rate * edge)
            lo, hi = cfg.spike_mm
            meas = np.where(spike, meas - rng.uniform(lo, hi, z.shape), meas)   # towards the scanner
        q = np.rint(meas / cfg.scale_mm) * cfg.scale_mm
        range_mm = np.where(ok, q, np.nan).astype(np.float32)
        t["range_effects"] = (time.perf_counter() - t1) * 1e3

        t1 = time.perf_counter()
        rgb = _rgb_image(cam.color, depth401, s, cfg, rng, self._noise_bank())
        t["rgb_effects"] = (time.perf_counter() - t1) * 1e3
        t["total"] = (time.perf_counter() - t0) * 1e3
        return ScanResult(range_mm=range_mm, rgb=rgb, true_depth_mm=z.astype(np.float32), missing_reason=reason,
                          spike_mask=spike, K_range=K_range, depth_rgb_samples=depth401, timings_ms=t)

    def _sweep(self, gpu: GpuMesh, K401: Intrinsics, poses: list[F64], z: F32, normal: F32,
               albedo_red: F32) -> tuple[F32, F32, F32]:
        """Compose range columns from renders at the poses the subject had during the sweep."""
        bands = np.array_split(np.arange(RANGE_SIZE), len(poses))
        z, normal, albedo_red = z.copy(), normal.copy(), albedo_red.copy()
        for cols, T in zip(bands, poses, strict=True):
            res = self.renderer.draw(gpu, K401, T_cam_from_mesh=T, outputs=("albedo", "depth", "normal"),
                                     cull_back_faces=True)
            odd = slice(1, None, 2)
            z[:, cols] = res.sample("depth", odd, odd)[:, cols]
            normal[:, cols] = res.sample("normal", odd, odd)[:, cols]
            albedo_red[:, cols] = res.sample("albedo", odd, odd)[:, cols, 0].astype(np.float32) / 255.0
        return z, normal, albedo_red


def _edge_strength(albedo_red: F32, z: F64) -> F64:
    """0…1 per range sample: reflectance edges (lip border, brows) and curvature (lips, brow ridge).

    These are where a stripe scanner's peak detector is pulled off the true surface.
    """
    a = albedo_red.astype(np.float64)
    ga = np.zeros_like(a)
    ga[1:-1, 1:-1] = np.hypot(a[1:-1, 2:] - a[1:-1, :-2], a[2:, 1:-1] - a[:-2, 1:-1])
    zz = np.nan_to_num(z, nan=0.0)
    lap = np.zeros_like(zz)
    lap[1:-1, 1:-1] = np.abs(zz[1:-1, 2:] + zz[1:-1, :-2] + zz[2:, 1:-1] + zz[:-2, 1:-1] - 4 * zz[1:-1, 1:-1])
    valid = np.isfinite(z)
    nb = valid.copy()
    nb[1:-1, 1:-1] &= valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    curv = np.where(nb & (lap < 6.0), lap, 0.0)     # large jumps are silhouettes, not curvature
    return np.clip(np.maximum((ga - 0.12) / 0.25, (curv - 1.5) / 2.0), 0.0, 1.0)


def _rgb_image(color401: NDArray[np.uint8], depth401: F32, s: Mapping[str, float], cfg: OpticsConfig,
               rng: np.random.Generator, noise_bank: NDArray[np.float32]) -> NDArray[np.uint8]:
    """Sensor model: 2×2 pixel aperture, exposure × gain × jitter, defocus blur, shot + read noise, clip.

    The texture holds display-referred colour, so no extra gamma is applied.
    """
    box = cv2.boxFilter(color401, cv2.CV_32F, (2, 2), anchor=(0, 0), normalize=True,
                        borderType=cv2.BORDER_REPLICATE)[:-1, :-1]
    gain = 10.0 ** (s["gain_db"] / 20.0)
    exposure = s["exposure_ms"] / 8.0 * gain * float(np.exp(cfg.rgb_exposure_jitter * rng.standard_normal()))
    # float32 in, float32 out (the asarray only tells the type checker)
    img = np.asarray(cv2.multiply(box, (1.45 * exposure, 1.45 * exposure, 1.45 * exposure, 0.0)), dtype=np.float32)
    centre = depth401[SAMPLES // 2 - 20:SAMPLES // 2 + 21, SAMPLES // 2 - 20:SAMPLES // 2 + 21]
    zc = float(np.nanmedian(centre)) if np.isfinite(centre).any() else s["focus_mm"]
    blur_px = 0.8 * abs(zc - s["focus_mm"]) / cfg.depth_of_field_mm
    if blur_px > 0.3:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), dtype=np.float32)
    start = int(rng.integers(0, len(noise_bank) - RGB_PIXELS * 3))
    noise = noise_bank[start:start + RGB_PIXELS * 3].reshape(img.shape)
    # Shot noise ∝ sqrt(signal) and read noise, both amplified by the gain (units: 0…255).
    sd = np.sqrt(img * np.float32(0.05 * gain) + np.float32((255 * cfg.rgb_read_noise * gain) ** 2))
    img += noise * sd
    return np.clip(img, 0, 255).astype(np.uint8)
