"""Binary glTF 2.0 (.glb) writer and reader: the textured face of reconstruction (no targets) and of
animation (one morph target per expression, timeline animation).

The model frame is used as-is (Y up, face along +Z); the root node scales millimetres to metres by
0.001 (docs/frames.md). Timelines are stored as one morph target per sampled frame and a weights
animation with STEP interpolation that switches them on in turn, so any glTF viewer replays the
simulated deformation exactly.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import PipelineError
from pipeline.geometry import vertex_normals

F64 = NDArray[np.float64]
GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class _Builder:
    bin: bytearray = field(default_factory=bytearray)
    views: list[dict[str, Any]] = field(default_factory=list)
    accessors: list[dict[str, Any]] = field(default_factory=list)

    def view(self, data: bytes, target: int | None = None, stride: int | None = None) -> int:
        while len(self.bin) % 4:
            self.bin.append(0)
        v: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        if stride is not None:
            v["byteStride"] = stride
        self.bin.extend(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: NDArray[Any], kind: str, *, target: int | None = None, bounds: bool = False) -> int:
        a = np.ascontiguousarray(arr)
        comp = UINT32 if a.dtype == np.uint32 else FLOAT
        stride = a.shape[1] * 4 if (a.ndim == 2 and target == ARRAY_BUFFER) else None
        acc: dict[str, Any] = {"bufferView": self.view(a.tobytes(), target, stride), "componentType": comp,
                               "count": int(a.shape[0]), "type": kind}
        if bounds:
            flat = a.reshape(a.shape[0], -1)
            acc["min"] = [float(x) for x in flat.min(0)]
            acc["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _power_of_two(texture: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The texture scaled up to power-of-two sides (UVs are relative, so the mapping is unchanged).
    WebGL 1 viewers cannot mipmap or repeat other sizes; the Khronos validator flags them
    (IMAGE_NPOT_DIMENSIONS)."""
    h, w = texture.shape[:2]
    pw, ph = 1 << max(0, (w - 1).bit_length()), 1 << max(0, (h - 1).bit_length())
    if (pw, ph) == (w, h):
        return texture
    out: NDArray[np.uint8] = np.asarray(cv2.resize(texture, (pw, ph), interpolation=cv2.INTER_CUBIC), dtype=np.uint8)
    return out


def build_glb(vertices: F64, faces: NDArray[np.int64], uv: F64, texture: NDArray[np.uint8],
              targets: dict[str, F64], timeline: tuple[F64, list[F64]] | None = None) -> bytes:
    """GLB bytes. ``vertices`` (N, 3) mm model frame; ``uv`` (N, 2) OBJ convention (v up);
    ``targets`` name -> deformed positions (N, 3); ``timeline`` (times s, positions per frame)."""
    v = np.asarray(vertices, dtype=np.float32)
    if not len(v) or not len(faces):
        raise PipelineError("cannot write a glTF of an empty mesh")
    b = _Builder()
    attrs = {"POSITION": b.accessor(v, "VEC3", target=ARRAY_BUFFER, bounds=True),
             "NORMAL": b.accessor(vertex_normals(vertices, faces).astype(np.float32), "VEC3", target=ARRAY_BUFFER),
             "TEXCOORD_0": b.accessor(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1).astype(np.float32), "VEC2",
                                      target=ARRAY_BUFFER)}
    idx = b.accessor(np.asarray(faces, dtype=np.uint32).reshape(-1), "SCALAR", target=ELEMENT_ARRAY_BUFFER)
    names = list(targets)
    frames = [] if timeline is None else list(timeline[1])
    morph = []
    for name in names:
        morph.append({"POSITION": b.accessor((np.asarray(targets[name], np.float32) - v), "VEC3",
                                             target=ARRAY_BUFFER, bounds=True)})
    for pos in frames:
        morph.append({"POSITION": b.accessor((np.asarray(pos, np.float32) - v), "VEC3", target=ARRAY_BUFFER,
                                             bounds=True)})
    ok, png = cv2.imencode(".png", cv2.cvtColor(_power_of_two(np.ascontiguousarray(texture)), cv2.COLOR_RGB2BGR))
    if not ok:
        raise PipelineError("could not encode the face texture as PNG")
    img_view = b.view(png.tobytes())
    prim: dict[str, Any] = {"attributes": attrs, "indices": idx, "material": 0, "mode": 4}
    mesh: dict[str, Any] = {"name": "face", "primitives": [prim]}
    all_names = names + [f"frame_{k:04d}" for k in range(len(frames))]
    if morph:
        prim["targets"] = morph
        mesh["weights"] = [0.0] * len(morph)
        mesh["extras"] = {"targetNames": all_names}
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "facescan-station"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "face (mm)", "mesh": 0, "scale": [0.001, 0.001, 0.001]}],
        "meshes": [mesh],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                                  "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": img_view, "mimeType": "image/png"}],
    }
    if frames and timeline is not None:
        t = np.asarray(timeline[0], dtype=np.float32)
        n_t = len(morph)
        w = np.zeros((len(frames), n_t), dtype=np.float32)
        w[np.arange(len(frames)), len(names) + np.arange(len(frames))] = 1.0
        inp = b.accessor(t, "SCALAR", bounds=True)
        out = b.accessor(w.reshape(-1), "SCALAR")
        doc["animations"] = [{"name": "timeline", "samplers": [{"input": inp, "output": out, "interpolation": "STEP"}],
                              "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
    while len(b.bin) % 4:
        b.bin.append(0)
    doc["buffers"] = [{"byteLength": len(b.bin)}]
    doc["bufferViews"] = b.views
    doc["accessors"] = b.accessors
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(b.bin)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(js), CHUNK_JSON) + js
            + struct.pack("<II", len(b.bin), CHUNK_BIN) + bytes(b.bin))


def read_glb(data: bytes) -> tuple[dict[str, Any], bytes]:
    """Split GLB bytes into (JSON document, BIN chunk); raises PipelineError on a malformed file."""
    if len(data) < 20:
        raise PipelineError("not a GLB file: too short")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2 or length != len(data):
        raise PipelineError("not a glTF 2.0 binary (bad header)")
    jl, jt = struct.unpack_from("<II", data, 12)
    if jt != CHUNK_JSON:
        raise PipelineError("GLB: first chunk is not JSON")
    doc = json.loads(data[20:20 + jl])
    off = 20 + jl
    bl, bt = struct.unpack_from("<II", data, off)
    if bt != CHUNK_BIN:
        raise PipelineError("GLB: second chunk is not BIN")
    return doc, data[off + 8: off + 8 + bl]


def accessor_array(doc: dict[str, Any], binchunk: bytes, i: int) -> NDArray[Any]:
    """Decode accessor ``i`` to an array (count, components)."""
    acc = doc["accessors"][i]
    view = doc["bufferViews"][acc["bufferView"]]
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    dt = np.uint32 if acc["componentType"] == UINT32 else np.float32
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    arr = np.frombuffer(binchunk, dtype=dt, count=acc["count"] * ncomp, offset=start)
    return arr.reshape(acc["count"], ncomp)
