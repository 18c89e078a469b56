"""Preview gallery of simulated frames: colour-mapped range and RGB per subject and view.

``station simulate --preview DIR`` calls :func:`write_gallery`. Each subject gets one PNG per view
and kind (``seed3-front-range.png``, ``seed3-front-rgb.png``) and the whole set is also tiled
into ``gallery.png`` (rows: subjects; columns: range and RGB of each view).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import RGB_SIZE
from simulator.sessions import DEFAULT_VIEWS
from simulator.world import SimWorld


def colorize_range(range_mm: NDArray[np.floating], size: int = RGB_SIZE) -> NDArray[np.uint8]:
    """Range image → RGB uint8 (size × size): near red … far blue (turbo), missing black.

    The colour scale spans the 2nd–98th percentile of the valid depths of this frame.
    """
    r = np.asarray(range_mm, np.float64)
    ok = np.isfinite(r)
    out = np.zeros((*r.shape, 3), np.uint8)
    if ok.any():
        lo, hi = np.percentile(r[ok], [2, 98])
        t = np.clip((r - lo) / max(hi - lo, 1e-6), 0, 1)
        bgr = cv2.applyColorMap(np.rint(255 * (1 - np.nan_to_num(t))).astype(np.uint8), cv2.COLORMAP_TURBO)
        out = bgr[:, :, ::-1].copy()
        out[~ok] = 0
    return np.asarray(cv2.resize(out, (size, size), interpolation=cv2.INTER_NEAREST), dtype=np.uint8)


def _write_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise OSError(f"could not encode {path.name}")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, path)


def write_gallery(out_dir: Path | str, *, seeds: Sequence[int] = (0, 1, 2, 3), subjects: int | None = None,
                  views: Sequence[tuple[str, float]] = DEFAULT_VIEWS,
                  settings: Mapping[str, float] | None = None) -> list[Path]:
    """Render every view of each subject and write the PNGs; returns the written paths.

    subjects: if given, use seeds 0 … subjects−1 instead of ``seeds``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = list(range(subjects)) if subjects is not None else list(seeds)
    if not chosen:
        raise ValueError("the gallery needs at least one subject")
    written: list[Path] = []
    rows: list[NDArray[np.uint8]] = []
    for seed in chosen:
        world = SimWorld(seed)
        try:
            tiles = []
            for name, angle in views:
                world.set_table_angle(angle)
                cap = world.capture(settings)
                rng_img, rgb = colorize_range(cap.range_mm), cap.rgb
                for kind, img in (("range", rng_img), ("rgb", rgb)):
                    p = out / f"seed{seed}-{name}-{kind}.png"
                    _write_png(p, img)
                    written.append(p)
                tiles += [rng_img, rgb]
            rows.append(np.concatenate(tiles, axis=1))
        finally:
            world.close()
    sheet = out / "gallery.png"
    _write_png(sheet, np.concatenate(rows, axis=0))
    written.append(sheet)
    return written
