"""The animation stage end to end: face model folder in, expressions / timeline, GLB, renders, APNG out.

``animate_model`` is what ``station animate`` and ``station demo`` call. As in production tools the
simulation mesh is separate from the render mesh: the physics runs on the input surface decimated to
about the paper's size (``SIM_ELEMENTS`` triangles, quadric decimation with the border held), and the
full-resolution textured mesh follows it through an embedding (``pipeline.anim.embed``). Every file is
written atomically and ``animation.json`` (the summary) is written last, so a folder holding it is
complete.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.anim.apng import encode_apng
from pipeline.anim.embed import Embedding, bind, deform
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import LIP_BAND_MM, Face, FaceConfig, build_face
from pipeline.anim.facs import ALL_BASIC, BASIC_EXPRESSIONS, controls_from_aus, parse_timeline
from pipeline.anim.mouth import RenderMesh, build_render_mesh
from pipeline.anim.simulate import FRAME_S, run_timeline, run_to_equilibrium
from pipeline.anim.skin import weld_vertices
from pipeline.face_model import FaceModel, load_face_model
from pipeline.geometry import Intrinsics, homogeneous, rot_y, vertex_normals
from pipeline.gltf import build_glb
from pipeline.recon.metrics import MeshDistance
from pipeline.recon.reduce import ReduceConfig, reduce_mesh
from pipeline.session_format import write_atomic

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
RENDER_SIZE = 480
SUMMARY_NAME = "animation.json"
SIM_ELEMENTS = 7200          # simulation triangles (tissue elements): the paper's adaptively reduced size


def simulation_mesh(vertices: F64, faces: I64, target_triangles: int | None) -> tuple[F64, I64]:
    """The simulation surface: the input welded (UV seams closed) and, if it has more than
    ``target_triangles`` (+5 %), decimated to about that many by quadric error decimation with the
    border held (pipeline.recon.reduce). vertices (N, 3) model frame mm, faces (M, 3)."""
    wv, weld = weld_vertices(vertices)
    wf = weld[np.asarray(faces, dtype=np.int64)]
    wf = wf[(wf[:, 0] != wf[:, 1]) & (wf[:, 1] != wf[:, 2]) & (wf[:, 2] != wf[:, 0])]
    if target_triangles is None or len(wf) <= 1.05 * target_triangles:
        return wv, wf
    if target_triangles < 100:
        raise AnimationError(f"simulation mesh of {target_triangles} triangles is too coarse for a face; "
                             "use at least 100 (the paper used about 7,200)")
    # reduce_mesh aims at a vertex count; with the border and the topology kept, 2V - F is nearly
    # invariant (Euler), so the vertex target for the wanted triangle count follows from the input,
    # corrected by what the decimation actually gave (held borders make it miss by a few per cent).
    # The reconstruction's Hausdorff-bounded repair (max_error_mm) is off: a simulation mesh is meant to
    # be coarse, and the render mesh keeps the full detail through the embedding.
    n_used = len(np.unique(wf))
    v_target = 0.5 * (target_triangles + 2 * n_used - len(wf))
    red = reduce_mesh(wv, wf, ReduceConfig(reduction=1.0 - v_target / n_used, max_error_mm=0.0))
    for _ in range(3):
        miss = len(red.faces) - target_triangles
        if abs(miss) <= 0.02 * target_triangles:
            break
        v_target -= 0.5 * miss
        red = reduce_mesh(wv, wf, ReduceConfig(reduction=1.0 - v_target / n_used, max_error_mm=0.0))
    return red.vertices, red.faces


def _snap(points: F64, vertices: F64, faces: I64) -> F64:
    """Closest points (L, 3) mm on the triangle mesh."""
    return MeshDistance(vertices, faces, k=8).closest(points)[0]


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


def render_views(model: FaceModel, mesh: RenderMesh, positions: Sequence[F64],
                 yaws: Sequence[float]) -> list[list[NDArray[np.uint8]]]:
    """Renders [frame][view] (RGB uint8) of the textured render ``mesh`` at each set of its vertex
    positions (N, 3) mm, with cameras framed on the ``model``."""
    from pipeline.render import Lighting, Renderer

    faces = mesh.faces
    r = Renderer(RENDER_SIZE, RENDER_SIZE)
    out: list[list[NDArray[np.uint8]]] = []
    try:
        uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], 1)
        gpu = r.upload_mesh(positions[0], faces, uv=uv, texture=mesh.texture)
        cams = [_camera(model, y) for y in yaws]
        for pos in positions:
            r.update_vertices(gpu, pos, vertex_normals(pos, faces))
            row = []
            for K, T in cams:
                res = r.draw(gpu, K, T_cam_from_mesh=T, lighting=Lighting(), outputs=("color",),
                             background=(255, 255, 255))
                assert res.color is not None
                row.append(res.color)
            out.append(row)
        r.free_mesh(gpu)
    finally:
        r.release()
    return out


def _png(path: Path, rgb: NDArray[np.uint8]) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise AnimationError(f"could not encode {path.name}")
    write_atomic(path, buf.tobytes())


@dataclass
class Simulation:
    """The physics on its simulation mesh and the embeddings that carry its motion to the render mesh
    (the input's full-resolution mesh cut along the lip line, with the mouth bag: ``mesh``) and to the
    input landmarks (``face.landmark_names`` order)."""

    face: Face
    mesh: RenderMesh
    render: Embedding
    landmarks: Embedding
    landmark_snap_mm: float      # largest landmark move when snapped to the simulation surface
    decimate_s: float
    build_s: float
    bind_s: float

    def render_positions(self, x: F64) -> F64:
        """Render vertices (len(mesh.vertices), 3) mm for node positions ``x`` (all nodes, or the
        epidermis (nv, 3)); the first ``mesh.n_input`` are the input's vertices."""
        return deform(self.render, x[: self.face.skin.nv], self.face.skin.surface_faces)

    def landmark_positions(self, x: F64) -> F64:
        """Input landmarks (L, 3) mm carried by node positions ``x``."""
        return deform(self.landmarks, x[: self.face.skin.nv], self.face.skin.surface_faces)


def prepare_simulation(model: FaceModel, sim_elements: int | None = SIM_ELEMENTS,
                       config: FaceConfig | None = None) -> Simulation:
    """Decimate the model to the simulation mesh, snap the landmarks to it, build the face, cut the
    full-resolution mesh along the same lip line and add the mouth bag (pipeline.anim.mouth), and bind
    its vertices (each to its own lip) and the landmarks to the epidermis."""
    t0 = time.perf_counter()
    sim_v, sim_f = simulation_mesh(model.vertices, model.faces, sim_elements)
    t1 = time.perf_counter()
    names = sorted(model.landmarks)
    pts = np.array([model.landmarks[k] for k in names]).reshape(-1, 3)
    snapped = _snap(pts, sim_v, sim_f) if len(pts) else pts
    face = build_face(sim_v, sim_f, dict(zip(names, snapped, strict=True)), config)
    t2 = time.perf_counter()
    epi, sf = face.skin.rest[: face.skin.nv], face.skin.surface_faces
    mesh = build_render_mesh(model.vertices, model.faces, model.uv, model.texture,
                             face.frame.to_local(model.vertices), face.frame.to_local(epi[face.lip_cut.chain]),
                             -face.frame.z, LIP_BAND_MM)
    render = bind(mesh.vertices, epi, sf, point_side=mesh.side, face_side=face.slit_side)
    lm_in = np.array([model.landmarks[k] for k in face.landmark_names]).reshape(-1, 3)
    lm = bind(lm_in, epi, sf, point_side=face.point_sides(lm_in), face_side=face.slit_side)
    snap = float(np.linalg.norm(snapped - pts, axis=1).max()) if len(pts) else 0.0
    return Simulation(face, mesh, render, lm, snap, t1 - t0, t2 - t1, time.perf_counter() - t2)


def _embedding_report(emb: Embedding, n_surface: int, seconds: float) -> dict[str, float]:
    """How far the first ``n_surface`` render vertices (the textured surface; the mouth bag after them
    is set back into the mouth on purpose) sit from the simulation surface (mm), and the binding time (s)."""
    off = np.abs(emb.offset[:n_surface])
    return {"max_offset_mm": round(float(off.max()), 3) if len(off) else 0.0,
            "rms_offset_mm": round(float(np.sqrt(np.mean(off**2))), 3) if len(off) else 0.0,
            "max_residual_mm": round(float(np.abs(emb.residual[:n_surface]).max()), 6) if len(off) else 0.0,
            "bind_s": round(seconds, 3)}


def animate_model(model_dir: Path | str, out_dir: Path | str, expressions: Sequence[str] = ALL_BASIC, *,
                  timeline: Path | str | None = None, config: FaceConfig | None = None,
                  render: bool = True, max_steps: int = 240,
                  sim_elements: int | None = SIM_ELEMENTS) -> dict[str, Any]:
    """Animate the face model in ``model_dir`` (load_face_model) and write results to ``out_dir``.

    The physics runs on the input decimated to ``sim_elements`` triangles (None: the input as is);
    landmarks are snapped to that surface, and the full-resolution mesh is driven by an embedding.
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
    sim = prepare_simulation(model, sim_elements, config)
    face, sf, mesh = sim.face, sim.face.skin.surface_faces, sim.mesh
    summary: dict[str, Any] = {"model": str(model_dir), "vertices": int(face.skin.nv),
                               "tissue_elements": int(len(sf)),
                               "nodes": int(face.n), "springs": int(len(face.skin.springs)),
                               "simulation_mesh": {"target_triangles": sim_elements, "triangles": int(len(sf)),
                                                   "vertices": int(face.skin.nv),
                                                   "decimate_s": round(sim.decimate_s, 3),
                                                   "landmark_snap_max_mm": round(sim.landmark_snap_mm, 3)},
                               "render_mesh": {"vertices": int(len(mesh.vertices)),
                                               "triangles": int(len(mesh.faces)),
                                               "input_vertices": int(mesh.n_input),
                                               "input_triangles": int(len(model.faces)),
                                               "lip_cut_copies": int(len(mesh.seam)),
                                               "mouth_bag_triangles": int(mesh.bag_faces.sum())},
                               "embedding": _embedding_report(sim.render, mesh.n_surface, sim.bind_s),
                               "skull_fit": face.skull.params(), "build_s": round(sim.build_s, 3),
                               "expressions": {}}
    targets: dict[str, F64] = {}
    names = face.landmark_names
    lm0 = sim.landmark_positions(face.skin.rest)
    first_traj: list[F64] = []
    for name in expressions:
        t_expr = time.perf_counter()
        act, jaw = controls_from_aus(BASIC_EXPRESSIONS[name])
        res = run_to_equilibrium(face, act, jaw, max_steps=max_steps, record_every=2 if not first_traj else 0)
        if not first_traj:
            first_traj = res.trajectory
        if not np.all(np.isfinite(res.x)):
            raise AnimationError(f"expression {name}: the simulation produced non-finite positions")
        targets[name] = sim.render_positions(res.x)
        d = sim.landmark_positions(res.x) - lm0
        summary["expressions"][name] = {
            "aus": {f"AU{k}": v for k, v in BASIC_EXPRESSIONS[name].items()}, "steps": res.steps,
            "at_equilibrium": res.at_equilibrium, "max_displacement_mm": round(res.max_displacement_mm, 2),
            "max_render_displacement_mm": round(float(
                np.linalg.norm(targets[name] - mesh.vertices, axis=1).max()), 2),
            "inverted_elements": res.inverted, "inverted_border_elements": res.inverted_border,
            "kinetic_energy_uJ": res.info.kinetic_energy_uJ, "residual_mN": round(res.info.residual_mN, 1),
            "seconds": round(time.perf_counter() - t_expr, 2),
            "landmark_displacement_mm": {n: [round(float(c), 2) for c in d[i]] for i, n in enumerate(names)}}
    tl = None
    if keys is not None:
        times, frames, infos = run_timeline(face, keys)
        sel = slice(None, None, 2)                       # 30 frames/s in the file
        tl = (times[sel], [sim.render_positions(f) for f in frames[sel]])
        summary["timeline"] = {"file": str(timeline), "frames": len(frames), "duration_s": float(times[-1]),
                               "final_kinetic_energy_uJ": infos[-1].kinetic_energy_uJ}
    write_atomic(out / "face_animated.glb", build_glb(mesh.vertices, mesh.faces, mesh.uv, mesh.texture,
                                                      targets, tl))
    files = ["face_animated.glb"]
    if render:
        shots = render_views(model, mesh, [mesh.vertices, *targets.values()], (0.0, 60.0))
        for name, row in zip(["neutral", *targets], shots, strict=True):
            _png(out / f"expression_{name}.png", np.concatenate(row, axis=1))
            files.append(f"expression_{name}.png")
        seq = tl[1] if tl is not None else [mesh.vertices] + [sim.render_positions(f) for f in first_traj]
        if seq:
            frames_rgb = [row[0] for row in render_views(model, mesh, seq, (30.0,))]
            write_atomic(out / "dynamics.png", encode_apng(frames_rgb, 30.0))
            files.append("dynamics.png")
    summary["files"] = files
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["frame_s"] = FRAME_S
    write_atomic(out / SUMMARY_NAME, (json.dumps(summary, indent=2) + "\n").encode())
    return summary
