"""Stage 8: output files of a reconstruction — PLY, OBJ+MTL+PNG (pipeline.face_model), binary glTF."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.face_model import FaceModel
from pipeline.render import vertex_normals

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


def glb_bytes(model: FaceModel) -> bytes:
    """Binary glTF 2.0 with the texture embedded. Positions stay in mm; the root node scales by
    0.001 so viewers show a real-size head (docs/frames.md)."""
    ok, png = cv2.imencode(".png", cv2.cvtColor(model.texture, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode the texture as PNG")
    pos = np.ascontiguousarray(model.vertices, dtype="<f4")
    nrm = np.ascontiguousarray(vertex_normals(model.vertices, model.faces), dtype="<f4")
    uv = np.ascontiguousarray(np.stack([model.uv[:, 0], 1.0 - model.uv[:, 1]], axis=1), dtype="<f4")  # glTF: top-left
    idx = np.ascontiguousarray(model.faces, dtype="<u4")
    blobs = [pos.tobytes(), nrm.tobytes(), uv.tobytes(), idx.tobytes(), png.tobytes()]
    views, offset, buf = [], 0, b""
    for i, b in enumerate(blobs):
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(b)}
        if i < 3:
            view["target"] = 34962
        elif i == 3:
            view["target"] = 34963
        views.append(view)
        pad = (-len(b)) % 4
        buf += b + b"\0" * pad
        offset += len(b) + pad
    n = len(pos)
    doc = {
        "asset": {"version": "2.0", "generator": "facescan-station pipeline.recon"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "scale": [0.001, 0.001, 0.001], "name": "face (model frame, mm)"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2},
                                    "indices": 3, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                "roughnessFactor": 0.8}, "name": "skin"}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": 4, "mimeType": "image/png"}],
        "buffers": [{"byteLength": len(buf)}],
        "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3",
             "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": n, "type": "VEC2"},
            {"bufferView": 3, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"},
        ],
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(buf)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(buf), 0x004E4942) + buf)


def write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
