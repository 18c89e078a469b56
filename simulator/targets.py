"""Calibration targets for the turntable: a sphere of known radius and a planar checkerboard.

Each builder returns a :class:`simulator.optics.SceneMesh` in the target's own frame (mm) placed
in the ``model`` frame (docs/frames.md) by ``T_model_from_object``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import homogeneous
from simulator.optics import SceneMesh

F64 = NDArray[np.float64]


def _uv_sphere(radius_mm: float, n_lat: int, n_lon: int) -> tuple[F64, NDArray[np.int32], NDArray[np.float32]]:
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat)
    lon = np.linspace(-np.pi, np.pi, n_lon + 1)
    LO, LA = np.meshgrid(lon, lat)
    v = radius_mm * np.stack([np.cos(LA) * np.sin(LO), np.sin(LA), np.cos(LA) * np.cos(LO)], -1).reshape(-1, 3)
    idx = np.arange(n_lat * (n_lon + 1)).reshape(n_lat, n_lon + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    uv = np.stack([(LO + np.pi) / (2 * np.pi), (np.pi / 2 - LA) / np.pi], -1).reshape(-1, 2)
    return v, faces.astype(np.int32), uv.astype(np.float32)


def sphere_target(radius_mm: float = 60.0, *, centre_model_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
                  reflectance: float = 0.8, n_lat: int = 90, n_lon: int = 180) -> SceneMesh:
    """A matte sphere of ``radius_mm`` centred at ``centre_model_mm`` in the model frame.

    The tessellation is fine enough that its chordal error (r(1 − cos(π/n)) ≈ 0.02 mm at the
    defaults) is far below the 0.1 mm radius tolerance; vertex radius is exact.
    """
    if radius_mm <= 0:
        raise ValueError(f"sphere radius must be positive, got {radius_mm} mm")
    v, f, uv = _uv_sphere(radius_mm, n_lat, n_lon)
    tex = np.full((4, 4, 3), int(round(255 * reflectance)), np.uint8)
    return SceneMesh(name=f"sphere-r{radius_mm:g}", vertices=v, faces=f, uv=uv, texture=tex,
                     T_model_from_object=homogeneous(np.eye(3), np.asarray(centre_model_mm, float)),
                     info={"radius_mm": float(radius_mm)})


def checkerboard_target(square_mm: float = 25.0, squares: tuple[int, int] = (8, 10), *,
                        centre_model_mm: tuple[float, float, float] = (0.0, 0.0, 60.0),
                        dark: float = 0.12, light: float = 0.85, texels_per_square: int = 16) -> SceneMesh:
    """A flat checkerboard facing +Z (towards the scanner at table angle 0), squares ``square_mm``.

    ``squares`` is (rows, columns). The board lies in its own z = 0 plane, centred on its origin;
    inner corners are at multiples of ``square_mm``. It is meshed as a fine grid so the renderer's
    per-vertex lighting is uniform. ``dark`` squares at 0.12 reflectance stay above the laser's
    dropout threshold at full power (and fall below it at low power, like a real board).
    """
    rows, cols = squares
    if square_mm <= 0 or rows < 2 or cols < 2:
        raise ValueError("checkerboard needs square_mm > 0 and at least 2×2 squares")
    w, h = cols * square_mm, rows * square_mm
    nx, ny = cols * 2 + 1, rows * 2 + 1
    X, Y = np.meshgrid(np.linspace(-w / 2, w / 2, nx), np.linspace(h / 2, -h / 2, ny))
    v = np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, d], -1).reshape(-1, 3), np.stack([a, d, b], -1).reshape(-1, 3)])
    uv = np.stack([(X + w / 2) / w, (h / 2 - Y) / h], -1).reshape(-1, 2)
    t = texels_per_square
    r, c_ = np.meshgrid(np.arange(rows * t) // t, np.arange(cols * t) // t, indexing="ij")
    val = np.where((r + c_) % 2 == 0, dark, light)
    tex = np.repeat(np.rint(255 * val).astype(np.uint8)[..., None], 3, axis=2)
    return SceneMesh(name=f"checkerboard-{rows}x{cols}-{square_mm:g}mm", vertices=v, faces=faces.astype(np.int32),
                     uv=uv.astype(np.float32), texture=tex,
                     T_model_from_object=homogeneous(np.eye(3), np.asarray(centre_model_mm, float)),
                     info={"square_mm": float(square_mm), "rows": float(rows), "cols": float(cols)})


def plane_target(distance_from_axis_mm: float = 0.0, size_mm: float = 600.0, reflectance: float = 0.8) -> SceneMesh:
    """A large flat matte plane facing the scanner, ``distance_from_axis_mm`` in front of the axis."""
    s = size_mm / 2
    v = np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    tex = np.full((2, 2, 3), int(round(255 * reflectance)), np.uint8)
    return SceneMesh(name="plane", vertices=v, faces=faces, uv=uv, texture=tex,
                     T_model_from_object=homogeneous(np.eye(3), np.array([0.0, 0.0, distance_from_axis_mm])),
                     info={"distance_from_axis_mm": float(distance_from_axis_mm)})
