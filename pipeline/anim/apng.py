"""Animated PNG (APNG) encoder written with zlib: RGB frames, one fcTL/fdAT pair per frame."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_apng(frames: Sequence[NDArray[np.uint8]], fps: float) -> bytes:
    """APNG bytes of (H, W, 3) uint8 RGB frames shown at ``fps``, looping forever."""
    if not frames:
        raise ValueError("an APNG needs at least one frame")
    h, w, _ = frames[0].shape
    out = [b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)),
           _chunk(b"acTL", struct.pack(">II", len(frames), 0))]
    num, den = 1000, max(1, int(round(1000 * 1.0 / fps)))
    seq = 0
    for k, fr in enumerate(frames):
        img = np.ascontiguousarray(fr, dtype=np.uint8)
        if img.shape != (h, w, 3):
            raise ValueError(f"frame {k} is {img.shape}, expected {(h, w, 3)}")
        raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))
        data = zlib.compress(raw, 6)
        out.append(_chunk(b"fcTL", struct.pack(">IIIIIHHBB", seq, w, h, 0, 0, den, num, 0, 0)))
        seq += 1
        if k == 0:
            out.append(_chunk(b"IDAT", data))
        else:
            out.append(_chunk(b"fdAT", struct.pack(">I", seq) + data))
            seq += 1
    out.append(_chunk(b"IEND", b""))
    return b"".join(out)
