"""The animation on a real reconstruction output (simulated session → pipeline.recon): the physics runs
on a decimated simulation mesh of the requested size, the full-resolution textured mesh follows it
through the embedding, the landmarks move in their FACS directions, and every output is written.

The test simulates 3,000 tissue elements (not the default 7,200) so it stays within the suite's time
budget; the benchmark tests/benchmarks/bench_animate_model.py runs the default size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pipeline.anim.animate import prepare_simulation
from pipeline.anim.embed import deform
from pipeline.face_model import FaceModel, load_face_model
from pipeline.gltf import accessor_array, read_glb
from pipeline.recon.run import reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session

SIM_ELEMENTS = 3000
EXPRESSIONS = ("happiness", "surprise")


@pytest.fixture(scope="module")
def animated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, FaceModel, dict[str, Any]]:
    from pipeline.anim.animate import animate_model

    root = tmp_path_factory.mktemp("anim-real")
    write_simulated_session(root / "session", seed=1)
    reconstruct(read_session(root / "session"), root / "model")
    summary = animate_model(root / "model", root / "out", EXPRESSIONS, max_steps=40, sim_elements=SIM_ELEMENTS)
    return root, load_face_model(root / "model"), summary


@pytest.mark.slow
def test_physics_runs_on_the_decimated_mesh(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    _, model, s = animated
    assert len(model.faces) > 5 * SIM_ELEMENTS                    # the input really is the fine mesh
    assert abs(s["tissue_elements"] - SIM_ELEMENTS) <= 0.05 * SIM_ELEMENTS
    assert s["render_mesh"] == {"vertices": len(model.vertices), "triangles": len(model.faces)}
    assert s["simulation_mesh"]["landmark_snap_max_mm"] < 1.0
    assert s["embedding"]["max_offset_mm"] < 2.0                  # decimation error, not a misbinding


@pytest.mark.slow
def test_landmarks_move_in_facs_directions(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    _, _, s = animated
    happy = {k: np.array(v) for k, v in s["expressions"]["happiness"]["landmark_displacement_mm"].items()}
    surprise = {k: np.array(v) for k, v in s["expressions"]["surprise"]["landmark_displacement_mm"].items()}
    for side in ("right", "left"):
        assert happy[f"{side}_mouth_corner"][1] >= 2.0, side     # AU12: lip corners up
        assert surprise[f"{side}_brow_inner"][1] >= 2.0, side    # AU1+2: brows up
        assert surprise[f"{side}_brow_outer"][1] >= 1.0, side
    # AU12 pulls each corner outwards towards its cheekbone (model X = subject's left)
    assert happy["right_mouth_corner"][0] < 0 < happy["left_mouth_corner"][0]
    for e in s["expressions"].values():
        assert e["inverted_elements"] == 0


@pytest.mark.slow
def test_render_mesh_motion_is_bounded(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    root, model, _ = animated
    doc, binchunk = read_glb((root / "out" / "face_animated.glb").read_bytes())
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor_array(doc, binchunk, prim["attributes"]["POSITION"])
    assert len(pos) == len(model.vertices) and np.allclose(pos, model.vertices, atol=1e-3)
    assert doc["meshes"][0]["extras"]["targetNames"][:2] == list(EXPRESSIONS)
    for t in prim["targets"][:2]:
        d = np.linalg.norm(accessor_array(doc, binchunk, t["POSITION"]), axis=1)
        assert 2.0 < d.max() <= 20.0
    # UV-seam duplicates of a vertex move together, so the texture does not tear
    key = np.round(model.vertices / 1e-4).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    dup = cnt[inv.ravel()] > 1
    if dup.any():
        d0 = accessor_array(doc, binchunk, prim["targets"][0]["POSITION"])
        for g in np.unique(inv.ravel()[dup])[:200]:
            members = np.nonzero(inv.ravel() == g)[0]
            assert np.abs(d0[members] - d0[members[0]]).max() < 1e-4


@pytest.mark.slow
def test_outputs_are_written(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    root, _, s = animated
    out = root / "out"
    for name in ("neutral", *EXPRESSIONS):
        img = cv2.imread(str(out / f"expression_{name}.png"))
        assert img is not None and img.shape[1] == 2 * img.shape[0]
    assert (out / "dynamics.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "animation.json").is_file()
    assert set(s["files"]) >= {"face_animated.glb", "dynamics.png", "expression_neutral.png"}


@pytest.mark.slow
def test_embedding_reproduces_the_rest_mesh(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    _, model, _ = animated
    sim = prepare_simulation(model, SIM_ELEMENTS)
    face = sim.face
    epi = face.skin.rest[: face.skin.nv]
    assert np.abs(sim.render_positions(face.skin.rest) - model.vertices).max() < 1e-6
    lm = np.array([model.landmarks[k] for k in face.landmark_names])
    assert np.abs(deform(sim.landmarks, epi, face.skin.surface_faces) - lm).max() < 1e-6
    # a rigid motion of the simulation carries the fine mesh rigidly
    c, sn = np.cos(0.2), np.sin(0.2)
    R = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
    t = np.array([3.0, -2.0, 1.0])
    moved = sim.render_positions(epi @ R.T + t)
    assert np.abs(moved - (model.vertices @ R.T + t)).max() < 1e-6
