"""The simulated scene: a subject (or calibration target) on the turntable in front of the scanner.

Frames (docs/frames.md): the subject's ``head`` frame is placed in the ``model`` frame by
``T_model_from_head``; the model frame turns with the table (angle θ, GRBL axis X, degrees);
the table sits on the calibrated axis in the ``scanner`` frame. ``SimWorld.capture(settings)``
renders one scan through :class:`simulator.optics.ScannerOptics` and returns the range image,
the registered RGB image and the complete ground truth of that frame; ``SimWorld.rescan(settings)``
scans the same view again with independent noise (the station's motion re-scan).

Thread safety: ``set_table_angle`` (called by the GRBL emulator thread) and ``capture``/``rescan``
(called by the scanner emulator thread) may run concurrently: the scene state has its own
short-held lock and captures are serialised by a second one.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.scanner_protocol import DEFAULT_SETTINGS, RANGE_WINDOW_BEFORE_FOCUS_MM, SETTING_LIMITS
from pipeline.geometry import (
    RGB_SIZE,
    Intrinsics,
    T_scanner_from_model,
    T_scanner_from_table,
    apply,
    homogeneous,
    project_points,
)
from pipeline.landmarks import LANDMARKS
from pipeline.session_format import Calibration, utc_now
from simulator.head import HeadModel, Identity, build_head, sample_identity
from simulator.optics import OpticsConfig, ScannerOptics, ScanResult, SceneMesh
from simulator.targets import checkerboard_target, plane_target, sphere_target

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

NOMINAL_AXIS_DISTANCE_MM = 1000.0
# Head placement on the table: ear-canal midpoint 15 mm in front of the axis, 20 mm above the
# optical axis, so the nose sits near the image centre.
HEAD_IN_MODEL_MM = (0.0, 20.0, 15.0)
TARGETS = ("sphere", "checkerboard", "plane")


@dataclass
class SimTruth:
    """Ground truth of one frame. Pixel positions are RGB pixels (docs/frames.md), mm elsewhere.

    mesh: the true surface in its own frame (``head`` frame for subjects); the true surface in the
    scanner frame is ``apply(T_scanner_from_head, mesh.vertices)`` with ``mesh.faces``.
    """

    capture_index: int
    subject: str
    table_angle_deg: float
    settings: dict[str, float]
    K_range: Intrinsics
    T_scanner_from_table: F64
    T_scanner_from_model: F64
    T_model_from_head: F64
    T_scanner_from_head: F64
    mesh: SceneMesh
    landmarks_head_mm: dict[str, F64]
    landmarks_scanner_mm: dict[str, F64]
    landmarks_px: dict[str, tuple[float, float]]            # true projections, all landmarks in the image
    landmark_visible: dict[str, bool]                       # not hidden by the subject itself
    clicked_landmarks_px: dict[str, tuple[float, float]]    # visible ones, with operator noise
    spike_mask: NDArray[np.bool_]
    missing_reason: NDArray[np.uint8]
    true_depth_mm: F32
    moved_during_scan_mm: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class SimCapture:
    """One frame as the scanner emulator serves it (FrameSource protocol) plus its truth."""

    range_mm: F32            # (200, 200) float32, NaN missing, quantised to 1/64 mm
    rgb: NDArray[np.uint8]   # (400, 400, 3) RGB
    truth: SimTruth


def head_scene_mesh(head: HeadModel) -> SceneMesh:
    """A head model as a scene mesh placed on the table (see HEAD_IN_MODEL_MM)."""
    return SceneMesh(name=f"head-{head.identity.sex}-{head.identity.ancestry}-{head.identity.age:.0f}",
                     vertices=head.vertices, faces=head.faces, uv=head.uv, texture=head.albedo,
                     T_model_from_object=homogeneous(np.eye(3), np.asarray(HEAD_IN_MODEL_MM, float)),
                     landmarks=dict(head.landmarks))


def _rot(axis: F64, deg: float) -> F64:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _checked_settings(settings: Mapping[str, float] | None) -> dict[str, float]:
    """The device defaults overridden by ``settings``; ValueError on an unknown key or a value out of range."""
    s = dict(DEFAULT_SETTINGS)
    for k, v in (settings or {}).items():
        if k not in SETTING_LIMITS:
            raise ValueError(f"unknown scan setting {k!r}; known: {', '.join(SETTING_LIMITS)}")
        lo, hi = SETTING_LIMITS[k]
        if not lo <= float(v) <= hi:
            raise ValueError(f"scan setting {k}={v} is outside {lo}…{hi}")
        s[k] = float(v)
    return s


class SimWorld:
    """A subject or target on the turntable seen by the simulated scanner.

    seed: chooses the virtual subject (unless ``identity`` is given) and seeds every random effect;
    target: None for a head, or "sphere" / "checkerboard" / "plane";
    motion_mm, motion_deg: σ of the subject's small head motion relative to the table, drawn anew
    for each table angle (0 = a perfectly still subject);
    calibration_error: scale of the seeded difference between the true set-up and the nominal one
    (axis point σ 2 mm, axis tilt σ 0.3°, focal length σ 0.3 %; 0 = the nominal set-up is exact);
    landmark_noise_px: σ of the simulated operator's clicks (RGB px);
    axis_distance_mm: nominal distance from the scanner to the turntable axis (0.6–2.5 m range);
    scene: any other mesh to put on the table instead (e.g. simulator.targets.plane_target(100)).
    """

    def __init__(self, seed: int = 0, *, target: str | None = None, identity: Identity | None = None,
                 head: HeadModel | None = None, motion_mm: float = 0.0, motion_deg: float | None = None,
                 calibration_error: float = 0.0, landmark_noise_px: float = 1.0,
                 axis_distance_mm: float = NOMINAL_AXIS_DISTANCE_MM, optics: OpticsConfig | None = None,
                 sphere_radius_mm: float = 60.0, scene: SceneMesh | None = None) -> None:
        if target is not None and target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS} or None, got {target!r}")
        if not 500.0 <= axis_distance_mm <= 2600.0:
            raise ValueError(f"axis distance {axis_distance_mm} mm is outside the scanner's 0.6–2.5 m range")
        self.seed = int(seed)
        self.target = target
        self.motion_mm = float(motion_mm)
        self.motion_deg = 0.5 * self.motion_mm if motion_deg is None else float(motion_deg)
        self.landmark_noise_px = float(landmark_noise_px)
        self.axis_distance_mm = float(axis_distance_mm)
        self.head: HeadModel | None = None
        if scene is not None:
            self.mesh = scene
        elif target is None:
            self.head = head or build_head(identity or sample_identity(self.seed))
            self.mesh = head_scene_mesh(self.head)
        elif target == "sphere":
            self.mesh = sphere_target(sphere_radius_mm)
        elif target == "checkerboard":
            self.mesh = checkerboard_target()
        else:
            self.mesh = plane_target()
        rng = np.random.default_rng([self.seed, 7001])
        e = float(calibration_error)
        self.nominal_axis_point_mm = np.array([0.0, 0.0, self.axis_distance_mm])
        self.nominal_axis_direction = np.array([0.0, -1.0, 0.0])
        tilt = _rot(np.array([1.0, 0.0, 0.0]), 0.3 * e * rng.standard_normal()) @ \
            _rot(np.array([0.0, 0.0, 1.0]), 0.3 * e * rng.standard_normal())
        self.axis_point_mm = self.nominal_axis_point_mm + e * np.array(
            [2.0 * rng.standard_normal(), 0.0, 2.0 * rng.standard_normal()])
        self.axis_direction = tilt @ self.nominal_axis_direction
        self.focal_scale = 1.0 + 0.003 * e * rng.standard_normal()
        self.optics = ScannerOptics(optics)
        self._lock = threading.RLock()
        self._capture_lock = threading.Lock()
        self._angle_deg = 0.0
        self._captures = 0
        self._scan_motion_mm = 0.0
        self._scan_motion_dir = np.array([1.0, 0.0, 0.0])

    # -- set-up ---------------------------------------------------------------------------------
    def intrinsics_for(self, fov_deg: float) -> Intrinsics:
        """True range-camera intrinsics (200×200 px) at zoom ``fov_deg``."""
        K = Intrinsics.for_field_of_view(fov_deg)
        return Intrinsics(K.fx * self.focal_scale, K.fy * self.focal_scale, K.cx, K.cy)

    @property
    def intrinsics(self) -> Intrinsics:
        """True intrinsics at the scanner's default zoom."""
        return self.intrinsics_for(DEFAULT_SETTINGS["fov_deg"])

    def calibration(self, *, nominal: bool = False, fov_deg: float | None = None) -> Calibration:
        """The true set-up (source "simulator"), or the nominal one a fresh station assumes."""
        fov = DEFAULT_SETTINGS["fov_deg"] if fov_deg is None else fov_deg
        K = Intrinsics.for_field_of_view(fov) if nominal else self.intrinsics_for(fov)
        p = self.nominal_axis_point_mm if nominal else self.axis_point_mm
        d = self.nominal_axis_direction if nominal else self.axis_direction
        return Calibration(range_intrinsics=K, axis_point_mm=(float(p[0]), float(p[1]), float(p[2])),
                           axis_direction=(float(d[0]), float(d[1]), float(d[2])),
                           id=f"sim-{self.seed}-{'nominal' if nominal else 'true'}",
                           source="nominal" if nominal else "simulator", created=utc_now(), residuals={})

    def set_table_angle(self, deg: float) -> None:
        """Turntable position (degrees, docs/frames.md); called by the GRBL emulator."""
        with self._lock:
            self._angle_deg = float(deg)

    @property
    def table_angle_deg(self) -> float:
        with self._lock:
            return self._angle_deg

    def inject_scan_motion(self, mm: float, direction: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> None:
        """Make the subject move ``mm`` (scanner frame direction) during the next scan's sweep."""
        with self._lock:
            self._scan_motion_mm = float(mm)
            d = np.asarray(direction, float)
            self._scan_motion_dir = d / np.linalg.norm(d)

    def T_model_from_head(self, angle_deg: float) -> F64:
        """Placement of the subject on the table incl. its seeded small motion at this angle."""
        T = self.mesh.T_model_from_object.copy()
        if self.motion_mm > 0 or self.motion_deg > 0:
            rng = np.random.default_rng([self.seed, 7002, int(round(angle_deg * 100)) % (2 ** 32)])
            R = _rot(rng.standard_normal(3), self.motion_deg * rng.standard_normal())
            t = self.motion_mm * rng.standard_normal(3)
            T = T @ homogeneous(R, t)
        return T

    # -- capture --------------------------------------------------------------------------------
    def capture(self, settings: Mapping[str, float] | None = None) -> SimCapture:
        """Synthesise one scan at the current table angle with these scan settings."""
        s = _checked_settings(settings)
        # Captures run one at a time, but hold the state lock only to read the scene, so the
        # turntable can keep reporting its position during a scan.
        with self._capture_lock:
            with self._lock:
                angle = self._angle_deg
                index = self._captures
                self._captures += 1
                motion, motion_dir = self._scan_motion_mm, self._scan_motion_dir.copy()
                self._scan_motion_mm = 0.0
            rng = np.random.default_rng([self.seed, 7003, index])
            return self._scan(index, angle, s, rng, motion, motion_dir)

    def rescan(self, settings: Mapping[str, float] | None = None) -> SimCapture:
        """Synthesise a second scan of the last capture's view: the current table angle, the same pose.

        Noise, spikes and RGB effects are independent of the first scan's: they come from their own
        random stream ``[seed, 7004, index]`` (index = the repeated scan's capture index), and the
        capture counter is not advanced, so every ``capture()`` is the same with or without re-scans.
        The subject holds still; a motion set by ``inject_scan_motion`` stays pending for the next
        ``capture()``. ``truth.capture_index`` is the repeated scan's.
        """
        s = _checked_settings(settings)
        with self._capture_lock:
            with self._lock:
                if self._captures == 0:
                    raise RuntimeError("rescan() repeats the last scan, but capture() was never called")
                angle = self._angle_deg
                index = self._captures - 1
            rng = np.random.default_rng([self.seed, 7004, index])
            return self._scan(index, angle, s, rng)

    def _scan(self, index: int, angle: float, s: dict[str, float], rng: np.random.Generator, motion: float = 0.0,
              motion_dir: F64 | None = None) -> SimCapture:
        """Render one scan at table angle ``angle`` (deg); the subject moves ``motion`` mm along the unit
        vector ``motion_dir`` (scanner frame) during the sweep, or holds still without one."""
        K = self.intrinsics_for(s["fov_deg"])
        T_s_m = T_scanner_from_model(angle, self.axis_point_mm, self.axis_direction)
        T_m_h = self.T_model_from_head(angle)
        T_s_h = T_s_m @ T_m_h
        sweep = None
        if motion != 0.0 and motion_dir is not None:
            sweep = [homogeneous(np.eye(3), motion * f * motion_dir) @ T_s_h for f in np.linspace(0, 1, 4)]
        window = (s["focus_mm"] - RANGE_WINDOW_BEFORE_FOCUS_MM,
                  s["focus_mm"] - RANGE_WINDOW_BEFORE_FOCUS_MM + 65535 / 64)
        scan = self.optics.scan(self.mesh, sweep[-1] if sweep else T_s_h, K, s, rng, sweep_poses=sweep,
                                range_window_mm=window)
        truth = self._truth(index, angle, s, K, T_s_m, T_m_h, sweep[-1] if sweep else T_s_h, scan, rng)
        truth.moved_during_scan_mm = motion
        return SimCapture(range_mm=scan.range_mm, rgb=scan.rgb, truth=truth)

    def _truth(self, index: int, angle: float, s: dict[str, float], K: Intrinsics, T_s_m: F64, T_m_h: F64,
               T_s_h: F64, scan: ScanResult, rng: np.random.Generator) -> SimTruth:
        names = [n for n in LANDMARKS if n in self.mesh.landmarks]
        lm_head = {n: self.mesh.landmarks[n] for n in names}
        lm_px: dict[str, tuple[float, float]] = {}
        visible: dict[str, bool] = {}
        clicked: dict[str, tuple[float, float]] = {}
        lm_s: dict[str, F64] = {}
        if names:
            P = apply(T_s_h, np.array([lm_head[n] for n in names]))
            uv = project_points(P, K.rgb())
            d401 = scan.depth_rgb_samples
            noise = rng.standard_normal((len(names), 2)) * self.landmark_noise_px
            for i, n in enumerate(names):
                u, v = float(uv[i, 0]), float(uv[i, 1])
                lm_s[n] = P[i]
                if not (-0.5 <= u <= RGB_SIZE - 0.5 and -0.5 <= v <= RGB_SIZE - 0.5):
                    visible[n] = False
                    continue
                lm_px[n] = (u, v)
                # The landmark is visible when the rendered surface at its pixel is the landmark's own.
                iu, iv = int(np.clip(round(u + 0.5), 0, RGB_SIZE)), int(np.clip(round(v + 0.5), 0, RGB_SIZE))
                d = d401[iv, iu]
                visible[n] = bool(np.isfinite(d) and abs(float(d) - P[i, 2]) < 2.0)
                if visible[n]:
                    clicked[n] = (u + float(noise[i, 0]), v + float(noise[i, 1]))
        return SimTruth(capture_index=index, subject=self.mesh.name, table_angle_deg=angle, settings=s,
                        K_range=K, T_scanner_from_table=T_scanner_from_table(self.axis_point_mm, self.axis_direction),
                        T_scanner_from_model=T_s_m, T_model_from_head=T_m_h, T_scanner_from_head=T_s_h,
                        mesh=self.mesh, landmarks_head_mm=lm_head, landmarks_scanner_mm=lm_s,
                        landmarks_px=lm_px, landmark_visible=visible, clicked_landmarks_px=clicked,
                        spike_mask=scan.spike_mask, missing_reason=scan.missing_reason,
                        true_depth_mm=scan.true_depth_mm, timings_ms=scan.timings_ms)

    def close(self) -> None:
        """Free the GL context."""
        self.optics.close()
