"""The reconstructed, textured face model and its on-disk form (OBJ + MTL + PNG + landmarks.json).

Everything is in the ``model`` frame (docs/frames.md), millimetres: Y up, the face looking along +Z.
The OBJ carries one texture coordinate per vertex with the same index as the vertex, so loading
preserves vertex order exactly (the animation builds its springs on these indices).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import PipelineError
from pipeline.session_format import write_atomic

OBJ_NAME = "face.obj"
MTL_NAME = "face.mtl"
TEXTURE_NAME = "face_texture.png"
LANDMARKS_NAME = "landmarks.json"


class FaceModelError(PipelineError):
    """A face model directory is missing a file or a file is malformed."""


@dataclass
class FaceModel:
    """A textured triangle mesh of the face.

    vertices: (N, 3) float64, model frame, mm.
    faces: (M, 3) int64 vertex indices, counter-clockwise seen from outside (normals point out of the face).
    uv: (N, 2) float64 texture coordinates in [0, 1], v = 0 at the bottom row of ``texture`` (OBJ convention).
    texture: (H, W, 3) uint8 RGB.
    landmarks: name -> (3,) float64 model-frame position, mm (names from pipeline.landmarks).
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    uv: NDArray[np.float64]
    texture: NDArray[np.uint8]
    landmarks: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.uv = np.asarray(self.uv, dtype=np.float64)
        self.texture = np.asarray(self.texture, dtype=np.uint8)
        n = len(self.vertices)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise FaceModelError(f"vertices must be (N, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise FaceModelError(f"faces must be (M, 3), got {self.faces.shape}")
        if self.uv.shape != (n, 2):
            raise FaceModelError(f"uv must be ({n}, 2) like the vertices, got {self.uv.shape}")
        if self.texture.ndim != 3 or self.texture.shape[2] != 3:
            raise FaceModelError(f"texture must be (H, W, 3) RGB, got {self.texture.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= n):
            raise FaceModelError(f"face indices outside 0..{n - 1}")
        self.landmarks = {k: np.asarray(p, dtype=np.float64).reshape(3) for k, p in self.landmarks.items()}


def obj_text(model: FaceModel, mtl_name: str = MTL_NAME) -> str:
    """OBJ text with ``v`` and ``vt`` sharing indices (``f a/a b/b c/c``)."""
    lines = [f"# face model, model frame, mm; {len(model.vertices)} vertices, {len(model.faces)} faces",
             f"mtllib {mtl_name}", "usemtl face"]
    # one %-format over the whole array: a generator of f-strings took 0.3 s at 28k vertices
    v = ("v %.5f %.5f %.5f\n" * len(model.vertices)) % tuple(np.asarray(model.vertices, np.float64).ravel())
    vt = ("vt %.6f %.6f\n" * len(model.uv)) % tuple(np.asarray(model.uv, np.float64).ravel())
    f1 = np.repeat(np.asarray(model.faces, np.int64) + 1, 2, axis=1)
    f = ("f %d/%d %d/%d %d/%d\n" * len(f1)) % tuple(f1.ravel().tolist())
    return "\n".join(lines) + "\n" + v + vt + f


def save_face_model(out_dir: Path | str, model: FaceModel) -> list[Path]:
    """Write face.obj, face.mtl, face_texture.png and landmarks.json into ``out_dir`` (each atomically).

    Returns the written paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", cv2.cvtColor(model.texture, cv2.COLOR_RGB2BGR))
    if not ok:
        raise FaceModelError("could not encode the texture as PNG")
    mtl = (f"newmtl face\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {TEXTURE_NAME}\n")
    lm = {"frame": "model", "units": "mm",
          "landmarks": {k: [float(c) for c in p] for k, p in sorted(model.landmarks.items())}}
    files = {
        TEXTURE_NAME: png.tobytes(),
        MTL_NAME: mtl.encode(),
        LANDMARKS_NAME: (json.dumps(lm, indent=2) + "\n").encode(),
        OBJ_NAME: obj_text(model).encode(),
    }
    paths = []
    for name, data in files.items():
        p = out / name
        write_atomic(p, data)
        paths.append(p)
    return paths


def _parse_obj(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[list[int]] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(c) for c in parts[1:4]])
            elif parts[0] == "vt":
                uvs.append([float(c) for c in parts[1:3]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) for p in parts[1:]]
                if len(idx) != 3:
                    raise ValueError("only triangles are supported")
                tex = [p.split("/")[1] if "/" in p else str(i) for p, i in zip(parts[1:], idx, strict=True)]
                if any(t != str(i) for t, i in zip(tex, idx, strict=True)):
                    raise ValueError("texture index differs from vertex index")
                faces.append([i - 1 for i in idx])
        except (ValueError, IndexError) as exc:
            raise FaceModelError(f"{path}: line {lineno}: {exc}; rewrite it with save_face_model") from exc
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    uv = np.array(uvs, dtype=np.float64).reshape(-1, 2)
    if len(uv) != len(v):
        raise FaceModelError(f"{path}: {len(v)} vertices but {len(uv)} texture coordinates; "
                             "rewrite the model with save_face_model")
    return v, uv, np.array(faces, dtype=np.int64).reshape(-1, 3)


def load_face_model(out_dir: Path | str) -> FaceModel:
    """Read a face model written by :func:`save_face_model`; vertex order is preserved."""
    out = Path(out_dir)
    for name in (OBJ_NAME, TEXTURE_NAME, LANDMARKS_NAME):
        if not (out / name).is_file():
            raise FaceModelError(f"{out}: missing {name}; run `station reprocess` to produce the face model")
    v, uv, f = _parse_obj(out / OBJ_NAME)
    img = cv2.imread(str(out / TEXTURE_NAME), cv2.IMREAD_COLOR)
    if img is None:
        raise FaceModelError(f"{out / TEXTURE_NAME}: not a readable PNG image")
    try:
        lm_doc = json.loads((out / LANDMARKS_NAME).read_text())
        landmarks = {str(k): np.asarray(p, dtype=np.float64) for k, p in lm_doc["landmarks"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise FaceModelError(f"{out / LANDMARKS_NAME}: malformed ({exc})") from exc
    return FaceModel(v, f, uv, np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8), landmarks)
