"""Test-only analytic scene for the scanner emulator: a sphere in front of a wall.

Real geometry through pipeline.geometry: every range pixel's ray (pixel_rays) is intersected
with the sphere and the plane, so a test can check the decoded frames point by point.
Implements simulator.scanner_device.FrameSource.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.scanner import Scanner
from pipeline.geometry import RANGE_SIZE, RGB_SIZE, Intrinsics, pixel_rays
from simulator.scanner_device import ScannerDevice
from simulator.tcp_server import serve_tcp
from simulator.usb_backend import DEFAULT_MAX_IN_TRANSFER, EmulatedUsbBackend

SCALE_MM = 1.0 / 64.0


@dataclass(frozen=True)
class SceneCapture:
    range_mm: NDArray[np.float32]
    rgb: NDArray[np.uint8]


def _grid(size: int) -> NDArray[np.float64]:
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    return np.stack([u.ravel(), v.ravel()], axis=1)


class SphereWallScene:
    """A sphere (centre ``center_mm``, radius ``radius_mm``) before a wall at z = ``wall_mm``
    (scanner frame, mm). The wall has a non-reflective stripe (no laser return) for x > ``dark_x_mm``.
    With laser power 0 nothing returns. Captures are cached per settings (the device may rescan)."""

    def __init__(self, center_mm: tuple[float, float, float] = (0.0, 0.0, 1000.0), radius_mm: float = 120.0,
                 wall_mm: float = 1300.0, dark_x_mm: float = 150.0) -> None:
        self.center = np.asarray(center_mm, dtype=np.float64)
        self.radius = radius_mm
        self.wall = wall_mm
        self.dark_x = dark_x_mm
        self._cache: dict[tuple[float, ...], SceneCapture] = {}

    def intrinsics(self, settings: Mapping[str, float]) -> Intrinsics:
        return Intrinsics.for_field_of_view(float(settings["fov_deg"]), RANGE_SIZE)

    def depth(self, rays: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Depth (along +Z) of the first hit of unit-z rays, and whether it is the sphere."""
        c, r = self.center, self.radius
        a = np.einsum("ij,ij->i", rays, rays)
        b = rays @ c
        disc = b * b - a * (c @ c - r * r)
        hit = disc >= 0
        t_sphere = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        on_sphere = hit & (t_sphere < self.wall)
        return np.where(on_sphere, t_sphere, self.wall), on_sphere

    def capture(self, settings: Mapping[str, float]) -> SceneCapture:
        key = tuple(float(settings[k]) for k in sorted(settings))
        if key not in self._cache:
            self._cache[key] = self._render(settings)
        return self._cache[key]

    def _render(self, settings: Mapping[str, float]) -> SceneCapture:
        K = self.intrinsics(settings)
        rays = pixel_rays(_grid(RANGE_SIZE), K)
        z, on_sphere = self.depth(rays)
        x = rays[:, 0] * z
        z = np.round(z / SCALE_MM) * SCALE_MM
        missing = (~on_sphere & (x > self.dark_x)) | (settings["laser_power_pct"] <= 0)
        range_mm = np.where(missing, np.nan, z).reshape(RANGE_SIZE, RANGE_SIZE).astype(np.float32)

        rays_rgb = pixel_rays(_grid(RGB_SIZE), K.rgb())
        zc, sphere_c = self.depth(rays_rgb)
        p = rays_rgb * zc[:, None]
        normal = (p - self.center) / self.radius
        shade = np.clip(-normal @ np.array([0.3, -0.3, -0.9]) / np.linalg.norm([0.3, -0.3, -0.9]), 0.1, 1.0)
        checker = ((np.floor(p[:, 0] / 50) + np.floor(p[:, 1] / 50)) % 2).astype(np.float64)
        rgb = np.empty((RGB_SIZE * RGB_SIZE, 3), dtype=np.float64)
        rgb[:] = (60 + 120 * checker)[:, None]
        rgb[sphere_c] = np.array([220.0, 150.0, 120.0]) * shade[sphere_c, None]
        return SceneCapture(range_mm, rgb.reshape(RGB_SIZE, RGB_SIZE, 3).round().astype(np.uint8))


TRANSPORTS = ("usb", "usb-chunked", "tcp")


@contextmanager
def emulated_scanner(transport: str, device: ScannerDevice, *, timeout_s: float = 1.0,
                     attempts: int = 3) -> Iterator[Scanner]:
    """The real driver connected to ``device`` through the pyusb-backend emulator ("usb";
    "usb-chunked" sends at most 4 kB per USBTMC transfer) or the TCP emulator ("tcp")."""
    if transport == "tcp":
        server = serve_tcp(device)
        try:
            with Scanner.open(server.uri, timeout_s=timeout_s, attempts=attempts) as sc:
                yield sc
        finally:
            server.shutdown()
        return
    chunk = 4096 if transport == "usb-chunked" else DEFAULT_MAX_IN_TRANSFER
    backend = EmulatedUsbBackend(device, max_in_transfer=chunk)
    with Scanner.open("usb://1209:FACE", backend=backend, timeout_s=timeout_s, attempts=attempts) as sc:
        yield sc
