"""The simulated station: a virtual subject on a turntable, the GRBL emulator and the scanner emulator.

``start_rig()`` builds a :class:`simulator.world.SimWorld`, runs the GRBL 1.1h emulator on a
pseudo-terminal (its position drives ``world.set_table_angle``), and serves the scanner
emulator through the pyusb backend (default) or a TCP socket. The station then opens them
with the ordinary drivers, exactly as it opens real hardware: this module only starts
emulators and tells the drivers where they are.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.session_format import Calibration, write_atomic
from simulator.grbl_emulator import Faults as GrblFaults
from simulator.grbl_emulator import GrblEmulator
from simulator.scanner_device import VIVID_SCAN_TIME_S, ScannerDevice
from simulator.scanner_device import Faults as ScannerFaults
from simulator.tcp_server import ScannerTcpServer, serve_tcp
from simulator.usb_backend import EmulatedUsbBackend
from station.capture import DeviceOpeners
from station.config import StationConfig

if TYPE_CHECKING:
    from simulator.head import HeadModel
    from simulator.world import SimWorld

TRUTH_KEEP = 64
# A folder where virtual heads are kept between runs (building one takes a second or more).
CACHE_ENV = "FACESCAN_SIM_CACHE"
SPHERE_CENTRE_MODEL_MM = (0.0, 0.0, 90.0)


def virtual_head(seed: int) -> HeadModel | None:
    """The virtual subject of ``seed`` from the cache folder named by $FACESCAN_SIM_CACHE, if set.

    The key hashes the seed and the source of the head and albedo builders and of the landmark
    list they place, so a changed simulator never reuses a stale head. Returns None when no cache
    folder is set.
    """
    folder = os.environ.get(CACHE_ENV)
    if not folder:
        return None
    import pipeline.landmarks
    import simulator.albedo
    import simulator.head
    from simulator.head import build_head, sample_identity

    h = hashlib.sha256(str(seed).encode())
    for mod in (simulator.head, simulator.albedo, pipeline.landmarks):
        h.update(Path(str(mod.__file__)).read_bytes())
    path = Path(folder) / f"head-{h.hexdigest()[:20]}.pkl"
    if path.is_file():
        try:
            head = pickle.loads(path.read_bytes())
            if isinstance(head, simulator.head.HeadModel):
                return head
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError):
            pass  # a damaged cache entry is rebuilt
    head = build_head(sample_identity(seed))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, pickle.dumps(head, protocol=pickle.HIGHEST_PROTOCOL))
    return head


class _RecordingSource:
    """FrameSource wrapper that remembers each frame's ground truth, keyed by its RGB bytes.

    The RGB image crosses the wire unchanged, so the station can look the truth of a frame
    up from the frame it received (no side channel through the device protocol).
    """

    def __init__(self, world: SimWorld, scan_motion: Mapping[int, float] | None = None,
                 on_capture: Callable[[int], None] | None = None) -> None:
        self.world = world
        self.scan_motion = dict(scan_motion or {})
        self.on_capture = on_capture
        self.captures = 0
        self._lock = threading.Lock()
        self._truth: OrderedDict[str, Any] = OrderedDict()

    @staticmethod
    def key(rgb: NDArray[np.uint8]) -> str:
        return hashlib.sha1(np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()).hexdigest()

    def capture(self, settings: Mapping[str, float]) -> Any:
        with self._lock:
            index = self.captures
            self.captures += 1
        if self.on_capture is not None:
            self.on_capture(index)
        if index in self.scan_motion:
            self.world.inject_scan_motion(self.scan_motion[index])
        cap = self.world.capture(settings)
        with self._lock:
            self._truth[self.key(cap.rgb)] = cap.truth
            while len(self._truth) > TRUTH_KEEP:
                self._truth.popitem(last=False)
        return cap

    def truth_for(self, rgb: NDArray[np.uint8]) -> Any:
        with self._lock:
            return self._truth.get(self.key(rgb))


@dataclass
class SimRig:
    """Running simulated devices. ``scanner_uri``/``scanner_backend`` and ``turntable_port`` open them."""

    world: SimWorld
    grbl: GrblEmulator
    device: ScannerDevice
    source: _RecordingSource
    scanner_uri: str
    scanner_backend: EmulatedUsbBackend | None
    tcp: ScannerTcpServer | None
    time_scale: float
    sphere_radius_mm: float = 60.0
    _stopped: bool = field(default=False, repr=False)

    # -- driver access
    def open_scanner(self, timeout_s: float = 10.0) -> Any:
        from drivers.scanner import Scanner

        return Scanner.open(self.scanner_uri, backend=self.scanner_backend, timeout_s=timeout_s)

    def open_turntable(self, tolerance_deg: float = 0.05, feed_deg_per_min: float | None = None) -> Any:
        from drivers.turntable import Turntable

        return Turntable.open(self.grbl.port, tolerance_deg=tolerance_deg, feed_deg_per_min=feed_deg_per_min)

    def openers(self, cfg: StationConfig) -> DeviceOpeners:
        """Openers for a capture session, with the simulator's landmark and truth hooks."""
        return DeviceOpeners(scanner=lambda: self.open_scanner(cfg.scanner_timeout_s),
                             turntable=lambda: self.open_turntable(cfg.turntable_tolerance_deg,
                                                                   cfg.turntable_feed_deg_min),
                             landmarks=self.clicked_landmarks, truth=self.frame_truth)

    # -- simulator hooks (ground truth of a received frame)
    def clicked_landmarks(self, rgb: NDArray[np.uint8]) -> dict[str, tuple[float, float]] | None:
        """The simulated operator's clicks (RGB px) on the frame with these pixels, if known."""
        truth = self.source.truth_for(rgb)
        if truth is None:
            return None
        clicked = truth.clicked_landmarks_px
        return {k: (float(v[0]), float(v[1])) for k, v in clicked.items()}

    def frame_truth(self, rgb: NDArray[np.uint8]) -> dict[str, Any] | None:
        """Compact JSON-able ground truth of a received frame (landmarks, pose, table angle)."""
        truth = self.source.truth_for(rgb)
        if truth is None:
            return None
        return {"capture_index": int(truth.capture_index), "subject": str(truth.subject),
                "table_angle_deg": float(truth.table_angle_deg),
                "moved_during_scan_mm": float(truth.moved_during_scan_mm),
                "landmark_visible": {k: bool(v) for k, v in truth.landmark_visible.items()},
                "landmarks_px": {k: [float(v[0]), float(v[1])] for k, v in truth.landmarks_px.items()},
                "clicked_landmarks_px": {k: [float(v[0]), float(v[1])]
                                         for k, v in truth.clicked_landmarks_px.items()},
                "T_scanner_from_head": np.asarray(truth.T_scanner_from_head).tolist()}

    def calibration(self) -> Calibration:
        """The simulator's true scanner projection and turntable axis (source "simulator")."""
        return self.world.calibration()

    # -- calibration targets (station calibrate --simulate)
    def place_target(self, name: str) -> None:
        """Put a calibration target on the table: "sphere" (off the axis, so it circles) or "checkerboard"."""
        from simulator.targets import checkerboard_target, sphere_target

        if name == "sphere":
            # Off-centre, as an operator places it: its centre then circles the axis.
            mesh = sphere_target(self.sphere_radius_mm, centre_model_mm=SPHERE_CENTRE_MODEL_MM)
        elif name == "checkerboard":
            mesh = checkerboard_target()
        else:
            raise ValueError(f"unknown calibration target {name!r}")
        self.world.mesh = mesh

    def axis_errors(self, cal: Calibration) -> dict[str, float]:
        """How far a fitted calibration is from the simulator's true set-up (mm, degrees)."""
        p_true = np.asarray(self.world.axis_point_mm, dtype=np.float64)
        d_true = np.asarray(self.world.axis_direction, dtype=np.float64)
        d_true = d_true / np.linalg.norm(d_true)
        p = np.asarray(cal.axis_point_mm, dtype=np.float64)
        d = np.asarray(cal.axis_direction, dtype=np.float64)
        w = p - p_true
        off = float(np.linalg.norm(w - (w @ d_true) * d_true))  # distance of the fitted point from the true axis
        ang = float(np.degrees(np.arccos(np.clip(abs(d @ d_true) / np.linalg.norm(d), -1.0, 1.0))))
        K, Kt = cal.range_intrinsics, self.world.intrinsics
        return {"axis_point_error_mm": off, "axis_direction_error_deg": ang,
                "focal_length_error_pct": 100.0 * (K.fx / Kt.fx - 1.0)}

    # -- lifetime
    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        if self.tcp is not None:
            self.tcp.shutdown()
        self.grbl.stop()
        self.world.close()

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()


def start_rig(seed: int = 0, *, transport: str = "usb", time_scale: float = 1.0, motion_mm: float = 0.0,
              scan_motion: Mapping[int, float] | None = None, target: str | None = None,
              scanner_faults: ScannerFaults | None = None, grbl_faults: GrblFaults | None = None,
              world: SimWorld | None = None, serial: str = "VV000001", calibration_error: float = 0.0,
              tcp_address: tuple[str, int] = ("127.0.0.1", 0),
              on_capture: Callable[[int], None] | None = None) -> SimRig:
    """Start the simulated scanner and turntable.

    seed: virtual subject; transport: "usb" (pyusb backend, in process) or "tcp" (socket);
    time_scale: device clocks run this many times faster than real (the turntable's motion
    and the scanner's 0.6 s sweep); motion_mm: σ of the subject's seeded small motion
    between views; scan_motion: capture index → mm the subject moves during that scan
    (each view is a scan and a quick re-scan: index 2 is the second view's first scan);
    target: "sphere" or "checkerboard" puts a calibration target on the table instead of
    a subject; calibration_error: scale of the seeded difference between the true and the
    nominal set-up; faults: armed fault injections of the device layer, for tests;
    tcp_address: (host, port) the TCP scanner listens on (port 0 = any free port).
    """
    if transport not in ("usb", "tcp"):
        raise ValueError(f"transport must be 'usb' or 'tcp', got {transport!r}")
    if world is None:
        from simulator.world import SimWorld

        head = virtual_head(seed) if target is None else None
        world = SimWorld(seed=seed, target=target, head=head, motion_mm=motion_mm,
                         calibration_error=calibration_error)
    w = world
    source = _RecordingSource(w, scan_motion, on_capture)
    device = ScannerDevice(source, serial=serial, scan_time_s=VIVID_SCAN_TIME_S / time_scale,
                           faults=scanner_faults)
    grbl = GrblEmulator(time_scale=time_scale, on_position=w.set_table_angle, faults=grbl_faults, seed=seed)
    grbl.start()
    backend: EmulatedUsbBackend | None = None
    tcp: ScannerTcpServer | None = None
    try:
        if transport == "usb":
            backend = EmulatedUsbBackend(device)
            uri = f"usb://1209:FACE/{serial}"
        else:
            tcp = serve_tcp(device, *tcp_address)
            uri = tcp.uri
    except BaseException:
        grbl.stop()
        w.close()
        raise
    return SimRig(w, grbl, device, source, uri, backend, tcp, time_scale)
