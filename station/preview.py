"""Preview images of a captured view: colour-mapped range beside the RGB image."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.session_format import write_atomic

RELIEF_MM = 70.0


def colorize_range(range_mm: NDArray[np.floating], size: int = 400) -> NDArray[np.uint8]:
    """Range (mm, NaN missing) as an RGB image (size × size): near = warm, far = cool, missing = black.

    The colour scale starts at the nearest surface (1st percentile) and spans ``RELIEF_MM``,
    about a face's depth, so the face's relief fills the map whatever the standoff; anything
    deeper is the coolest colour.
    """
    valid = np.isfinite(range_mm)
    out = np.zeros((*range_mm.shape, 3), dtype=np.uint8)
    if valid.any():
        lo = float(np.percentile(range_mm[valid], 1.0))
        hi = lo + RELIEF_MM
        t = np.clip((range_mm - lo) / max(float(hi - lo), 1e-6), 0.0, 1.0)
        idx = np.where(valid, np.round(255.0 * (1.0 - t)), 0).astype(np.uint8)
        bgr = cv2.applyColorMap(idx, cv2.COLORMAP_TURBO)
        out = np.where(valid[:, :, None], bgr[:, :, ::-1], 0).astype(np.uint8)
    return np.asarray(cv2.resize(out, (size, size), interpolation=cv2.INTER_NEAREST), dtype=np.uint8)


def preview_image(range_mm: NDArray[np.floating], rgb: NDArray[np.uint8], title: str = "",
                  landmarks: Mapping[str, tuple[float, float]] | None = None) -> NDArray[np.uint8]:
    """Side-by-side preview (H × 2W × 3, RGB order): colour-mapped range left, RGB right.

    Landmarks (RGB pixel coordinates) are drawn on both halves; ``title`` (one or more lines)
    goes in the top-left corner.
    """
    h, w = rgb.shape[:2]
    left = colorize_range(range_mm, size=w)
    right = rgb.copy()
    img = np.ascontiguousarray(np.concatenate([left, right], axis=1))
    for u, v in (landmarks or {}).values():
        for off in (0, w):
            cv2.drawMarker(img, (int(round(u)) + off, int(round(v))), (255, 255, 255), cv2.MARKER_CROSS, 7, 1)
    for i, line in enumerate(title.splitlines()):
        y = 20 + 18 * i
        cv2.putText(img, line, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, line, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def encode_preview(range_mm: NDArray[np.floating], rgb: NDArray[np.uint8], title: str = "",
                   landmarks: Mapping[str, tuple[float, float]] | None = None) -> bytes:
    """The preview as PNG bytes (stored in the session as an attachment of kind "preview")."""
    img = preview_image(range_mm, rgb, title, landmarks)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
    if not ok:
        raise OSError("could not encode the preview image")
    return bytes(buf.tobytes())


def write_preview(path: Path, range_mm: NDArray[np.floating], rgb: NDArray[np.uint8], title: str = "",
                  landmarks: Mapping[str, tuple[float, float]] | None = None) -> Path:
    """Write the preview PNG atomically to a file outside a session and return its path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, encode_preview(range_mm, rgb, title, landmarks))
    return path
