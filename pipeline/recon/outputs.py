"""Stage 8: the PLY output of a reconstruction (OBJ+MTL+PNG: pipeline.face_model; glTF: pipeline.gltf)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def ply_bytes(vertices: F64, faces: NDArray[np.int64]) -> bytes:
    """Binary little-endian PLY of a triangle mesh (model frame, mm)."""
    head = (f"ply\nformat binary_little_endian 1.0\ncomment model frame, millimetres\n"
            f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    v = np.ascontiguousarray(vertices, dtype="<f4").tobytes()
    f = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = faces
    return head + v + f.tobytes()
