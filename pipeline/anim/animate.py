"""The animation stage end to end: face model folder in, expressions / timeline, GLB, renders, APNG out.

``animate_model`` is what ``station animate`` and ``station demo`` call. Every file is written
atomically and ``animation.json`` (the summary) is written last, so a folder holding it is complete.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.anim.apng import encode_apng
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import Face, FaceConfig, build_face
from pipeline.anim.facs import ALL_BASIC, BASIC_EXPRESSIONS, controls_from_aus, parse_timeline
from pipeline.anim.gltf import build_glb, write_atomic
from pipeline.anim.simulate import FRAME_S, run_timeline, run_to_equilibrium
from pipeline.face_model import FaceModel, load_face_model
from pipeline.geometry import Intrinsics, homogeneous, rot_y

F64 = NDArray[np.float64]
RENDER_SIZE = 480
SUMMARY_NAME = "animation.json"


def _to_input(face: Face, x: F64) -> F64:
    """Epidermis node positions mapped back to the input (unwelded) vertex order."""
    return x[: face.skin.nv][face.skin.weld]


def _camera(model: FaceModel, yaw_deg: float) -> tuple[Intrinsics, F64]:
    """Pinhole camera looking at the face centre from the front turned by ``yaw_deg`` about model +Y."""
    lm = model.landmarks
    centre = np.mean(model.vertices, axis=0)
    if "nose_tip" in lm:
        centre = 0.5 * (centre + lm["nose_tip"])
    extent = float(np.ptp(model.vertices[:, 1]))
    K = Intrinsics.for_field_of_view(22.0, RENDER_SIZE)
    dist = 1.25 * extent / (2 * np.tan(np.radians(11.0)))
    R_cam = np.diag([1.0, -1.0, -1.0]) @ rot_y(-yaw_deg)
    T = homogeneous(R_cam, -R_cam @ centre + np.array([0.0, 0.0, dist]))
    return K, T


def render_views(model: FaceModel, positions: Sequence[F64], yaws: Sequence[float]) -> list[list[NDArray[np.uint8]]]:
    """Renders [frame][view] (RGB uint8) of the textured face at each set of vertex positions."""
    from pipeline.render import Lighting, Renderer

    r = Renderer(RENDER_SIZE, RENDER_SIZE)
    out: list[list[NDArray[np.uint8]]] = []
    try:
        uv = np.stack([model.uv[:, 0], 1.0 - model.uv[:, 1]], 1)
        mesh = r.upload_mesh(positions[0], model.faces, uv=uv, texture=model.texture)
        cams = [_camera(model, y) for y in yaws]
        for pos in positions:
            r.update_vertices(mesh, pos, _vertex_normals(pos, model.faces))
            row = []
            for K, T in cams:
                res = r.draw(mesh, K, T_cam_from_mesh=T, lighting=Lighting(), outputs=("color",),
                             background=(255, 255, 255))
                assert res.color is not None
                row.append(res.color)
            out.append(row)
        r.free_mesh(mesh)
    finally:
        r.release()
    return out


def _vertex_normals(v: F64, f: NDArray[np.int64]) -> F64:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _png(path: Path, rgb: NDArray[np.uint8]) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise AnimationError(f"could not encode {path.name}")
    write_atomic(path, buf.tobytes())


def animate_model(model_dir: Path | str, out_dir: Path | str, expressions: Sequence[str] = ALL_BASIC, *,
                  timeline: Path | str | None = None, config: FaceConfig | None = None,
                  render: bool = True, max_steps: int = 240) -> dict[str, Any]:
    """Animate the face model in ``model_dir`` (load_face_model) and write results to ``out_dir``.

    Writes ``face_animated.glb`` (texture, one morph target per expression, timeline track),
    ``expression_<name>.png`` (front | 60°, like the paper's Fig. 12), ``dynamics.png`` (APNG of the
    deformation over time, Fig. 13) and ``animation.json``. Returns the summary dict.
    """
    t0 = time.perf_counter()
    for name in expressions:
        if name not in BASIC_EXPRESSIONS:
            raise AnimationError(f"unknown expression {name!r}; choose from {', '.join(BASIC_EXPRESSIONS)}")
    keys = None
    if timeline is not None:
        try:
            keys = parse_timeline(json.loads(Path(timeline).read_text()))
        except json.JSONDecodeError as exc:
            raise AnimationError(f"{timeline}: not valid JSON ({exc})") from exc
    model = load_face_model(model_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    face = build_face(model.vertices, model.faces, model.landmarks, config)
    t_build = time.perf_counter() - t0
    summary: dict[str, Any] = {"model": str(model_dir), "vertices": int(face.skin.nv),
                               "tissue_elements": int(len(face.skin.surface_faces)),
                               "nodes": int(face.n), "springs": int(len(face.skin.springs)),
                               "skull_fit": face.skull.params(), "build_s": round(t_build, 3),
                               "expressions": {}}
    targets: dict[str, F64] = {}
    names = face.landmark_names
    lm0 = face.landmark_positions(face.skin.rest)
    first_traj: list[F64] = []
    for name in expressions:
        act, jaw = controls_from_aus(BASIC_EXPRESSIONS[name])
        res = run_to_equilibrium(face, act, jaw, max_steps=max_steps, record_every=2 if not first_traj else 0)
        if not first_traj:
            first_traj = res.trajectory
        if not np.all(np.isfinite(res.x)):
            raise AnimationError(f"expression {name}: the simulation produced non-finite positions")
        targets[name] = _to_input(face, res.x)
        d = face.landmark_positions(res.x) - lm0
        summary["expressions"][name] = {
            "aus": {f"AU{k}": v for k, v in BASIC_EXPRESSIONS[name].items()}, "steps": res.steps,
            "at_equilibrium": res.at_equilibrium, "max_displacement_mm": round(res.max_displacement_mm, 2),
            "inverted_elements": res.inverted, "inverted_border_elements": res.inverted_border,
            "kinetic_energy_uJ": res.info.kinetic_energy_uJ, "residual_mN": round(res.info.residual_mN, 1),
            "landmark_displacement_mm": {n: [round(float(c), 2) for c in d[i]] for i, n in enumerate(names)}}
    tl = None
    if keys is not None:
        times, frames, infos = run_timeline(face, keys)
        sel = slice(None, None, 2)                       # 30 frames/s in the file
        tl = (times[sel], [_to_input(face, np.concatenate([f, face.skin.rest[face.skin.nv:]]))
                           for f in frames[sel]])
        summary["timeline"] = {"file": str(timeline), "frames": len(frames), "duration_s": float(times[-1]),
                               "final_kinetic_energy_uJ": infos[-1].kinetic_energy_uJ}
    write_atomic(out / "face_animated.glb", build_glb(model.vertices, model.faces, model.uv, model.texture,
                                                      targets, tl))
    files = ["face_animated.glb"]
    if render:
        neutral = model.vertices
        shots = render_views(model, [neutral, *targets.values()], (0.0, 60.0))
        for name, row in zip(["neutral", *targets], shots, strict=True):
            _png(out / f"expression_{name}.png", np.concatenate(row, axis=1))
            files.append(f"expression_{name}.png")
        if tl is not None:
            seq = tl[1]
        else:
            seq = [model.vertices] + [_to_input(face, np.concatenate([f, face.skin.rest[face.skin.nv:]]))
                                      for f in first_traj]
        if seq:
            frames_rgb = [row[0] for row in render_views(model, seq, (30.0,))]
            write_atomic(out / "dynamics.png", encode_apng(frames_rgb, 30.0))
            files.append("dynamics.png")
    summary["files"] = files
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["frame_s"] = FRAME_S
    write_atomic(out / SUMMARY_NAME, (json.dumps(summary, indent=2) + "\n").encode())
    return summary
