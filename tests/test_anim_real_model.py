"""The animation on a real reconstruction output (simulated session → pipeline.recon) at the default
simulation size (animate.SIM_ELEMENTS, the paper's ~7,200 tissue elements): the physics runs on the
decimated mesh, the full-resolution textured mesh follows it through the embedding, no region a muscle
moves is held kinematic, each FACS action unit moves the landmarks its way by at least 2 mm, the
expressions combine their AUs, no node moves more than 20 mm, and the GLB passes the Khronos
validator.

To stay lean the face is built once per module, AU12 and AU26 are checked in the expressions that
animate_model writes (happiness = AU6+12, surprise = AU1+2+5+26), and AUs acting on separate regions
share one simulation: AU1+2 with AU10 and AU15, AU4 with AU9."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pipeline.anim.animate import SIM_ELEMENTS, Simulation, prepare_simulation
from pipeline.anim.embed import deform
from pipeline.anim.facs import controls_from_aus
from pipeline.anim.simulate import RunResult, run_to_equilibrium
from pipeline.face_model import FaceModel, load_face_model
from pipeline.gltf import accessor_array, read_glb
from pipeline.recon.run import reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session
from tests.test_anim_outputs import assert_valid_gltf, khronos_validate

EXPRESSIONS = ("happiness", "surprise")
MAX_STEPS = 40
# landmarks of regions the muscles move: none may have a kinematic node this close (mm)
MOVED = ("right_mouth_corner", "left_mouth_corner", "upper_lip_mid", "lower_lip_mid", "right_alar", "left_alar",
         "subnasale", "nose_tip", "chin", "right_brow_inner", "left_brow_inner", "right_brow_outer",
         "left_brow_outer", "right_cheekbone", "left_cheekbone", "glabella")
FREE_RADIUS_MM = 8.0


@pytest.fixture(scope="module")
def animated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, FaceModel, dict[str, Any]]:
    from pipeline.anim.animate import animate_model

    root = tmp_path_factory.mktemp("anim-real")
    write_simulated_session(root / "session", seed=1)
    reconstruct(read_session(root / "session"), root / "model")
    summary = animate_model(root / "model", root / "out", EXPRESSIONS, max_steps=MAX_STEPS)
    return root, load_face_model(root / "model"), summary


@pytest.fixture(scope="module")
def sim(animated: tuple[Path, FaceModel, dict[str, Any]]) -> Simulation:
    return prepare_simulation(animated[1])


AU_RUNS = {"1+2+10+15": {1: 1.0, 2: 1.0, 10: 1.0, 15: 1.0}, "4+9": {4: 1.0, 9: 1.0}}


@pytest.fixture(scope="module")
def au_runs(sim: Simulation) -> dict[str, tuple[dict[str, np.ndarray], RunResult]]:
    """Per AU set: landmark motion (mm) in the face frame (x subject's left, y up, z forward) after
    MAX_STEPS frames, and the run."""
    face = sim.face
    out = {}
    for key, aus in AU_RUNS.items():
        act, jaw = controls_from_aus(aus)
        res = run_to_equilibrium(face, act, jaw, max_steps=MAX_STEPS)
        d = (sim.landmark_positions(res.x) - sim.landmark_positions(face.skin.rest)) @ face.frame.R()
        out[key] = ({n: d[i] for i, n in enumerate(face.landmark_names)}, res)
    return out


@pytest.mark.slow
def test_physics_runs_on_the_decimated_mesh(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    _, model, s = animated
    assert len(model.faces) > 5 * SIM_ELEMENTS                    # the input really is the fine mesh
    assert abs(s["tissue_elements"] - SIM_ELEMENTS) <= 0.05 * SIM_ELEMENTS
    r = s["render_mesh"]
    assert (r["input_vertices"], r["input_triangles"]) == (len(model.vertices), len(model.faces))
    assert r["lip_cut_copies"] > 0 and r["mouth_bag_triangles"] > 0 and r["vertices"] > len(model.vertices)
    assert s["simulation_mesh"]["landmark_snap_max_mm"] < 1.0
    assert s["embedding"]["max_offset_mm"] < 2.0                  # decimation error, not a misbinding


@pytest.mark.slow
def test_only_the_mesh_border_is_kinematic(sim: Simulation) -> None:
    """Tight folds (nostrils, lip corners) are repaired in the inner layers, never held."""
    face = sim.face
    nv = face.skin.nv
    assert np.array_equal(face.kinematic[:nv], face.skin.boundary)
    epi = face.skin.rest[:nv]
    lm = face.landmark_positions(face.skin.rest)
    for name in MOVED:
        d = np.linalg.norm(epi[face.kinematic[:nv]] - lm[face.landmark_names.index(name)], axis=1)
        assert d.min() > FREE_RADIUS_MM, f"a kinematic node {d.min():.1f} mm from the {name}"


@pytest.mark.slow
def test_expressions_move_the_landmarks_their_way(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    """Happiness = AU6+12: both lip corners up, outwards and back, alike on both sides; surprise =
    AU1+2+5+26: brows up and the mouth opens (model frame: X subject's left, Y up, Z forward)."""
    _, _, s = animated
    happy = {k: np.array(v) for k, v in s["expressions"]["happiness"]["landmark_displacement_mm"].items()}
    surprise = {k: np.array(v) for k, v in s["expressions"]["surprise"]["landmark_displacement_mm"].items()}
    r, left = happy["right_mouth_corner"], happy["left_mouth_corner"]
    for c in (r, left):
        assert c[1] >= 2.0 and c[2] < 0                            # AU12: lip corners up and back
    assert r[0] < 0 < left[0]                                      # outwards (model X = subject's left)
    assert 0.75 < np.linalg.norm(r) / np.linalg.norm(left) < 1.33  # the two corners move alike
    assert abs(r[1] - left[1]) < 0.25 * (r[1] + left[1]) / 2 + 0.5
    for side in ("right", "left"):
        assert surprise[f"{side}_brow_inner"][1] >= 2.0, side       # AU1+2: brows up
        assert surprise[f"{side}_brow_outer"][1] >= 1.0, side
    assert (surprise["upper_lip_mid"] - surprise["lower_lip_mid"])[1] >= 2.0   # AU26: the mouth opens
    for e in s["expressions"].values():
        assert e["inverted_elements"] == 0 and e["max_displacement_mm"] <= 20.0


@pytest.mark.slow
def test_au1_2_raise_the_brows_au10_the_upper_lip_and_au15_lowers_the_lip_corners(
        au_runs: dict[str, tuple[dict[str, np.ndarray], RunResult]]) -> None:
    m, _ = au_runs["1+2+10+15"]
    for side in ("right", "left"):
        assert m[f"{side}_brow_inner"][1] >= 2.0 and m[f"{side}_brow_outer"][1] >= 2.0, side
        assert m[f"{side}_mouth_corner"][1] <= -2.0, side
    assert m["upper_lip_mid"][1] >= 2.0


@pytest.mark.slow
def test_au4_draws_the_inner_brows_down_and_together_and_au9_raises_the_upper_lip(
        au_runs: dict[str, tuple[dict[str, np.ndarray], RunResult]]) -> None:
    m, _ = au_runs["4+9"]
    r, left = m["right_brow_inner"], m["left_brow_inner"]
    assert r[1] < 0 and left[1] < 0 and r[0] - left[0] > 0       # down, and towards the midline
    assert np.hypot(r[0], r[1]) >= 2.0 and np.hypot(left[0], left[1]) >= 2.0
    assert m["upper_lip_mid"][1] >= 2.0


@pytest.mark.slow
def test_au_runs_stay_within_20_mm(au_runs: dict[str, tuple[dict[str, np.ndarray], RunResult]]) -> None:
    for key, (_, res) in au_runs.items():
        assert np.all(np.isfinite(res.x)), key
        assert res.max_displacement_mm <= 20.0, f"AU{key}: a node moves {res.max_displacement_mm:.1f} mm"


@pytest.mark.slow
def test_no_tissue_element_inverts_in_the_au_runs(
        au_runs: dict[str, tuple[dict[str, np.ndarray], RunResult]]) -> None:
    for key, (_, res) in au_runs.items():
        assert res.inverted == 0, f"AU{key}: {res.inverted} tissue elements inverted"


@pytest.mark.slow
def test_render_mesh_motion_is_bounded(animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    root, model, _ = animated
    doc, binchunk = read_glb((root / "out" / "face_animated.glb").read_bytes())
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor_array(doc, binchunk, prim["attributes"]["POSITION"])
    n = len(model.vertices)                  # then the lip cut's copies and the mouth bag
    assert len(pos) > n and np.allclose(pos[:n], model.vertices, atol=1e-3)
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
def test_glb_of_the_real_face_passes_the_khronos_validator(
        animated: tuple[Path, FaceModel, dict[str, Any]]) -> None:
    root, _, s = animated
    report = khronos_validate(root / "out" / "face_animated.glb")
    assert_valid_gltf(report)
    assert report["info"]["totalVertexCount"] == s["render_mesh"]["vertices"]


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
def test_embedding_reproduces_the_rest_mesh(animated: tuple[Path, FaceModel, dict[str, Any]],
                                            sim: Simulation) -> None:
    _, model, _ = animated
    face = sim.face
    epi = face.skin.rest[: face.skin.nv]
    mesh = sim.mesh
    assert np.array_equal(mesh.vertices[: len(model.vertices)], model.vertices)
    assert np.abs(sim.render_positions(face.skin.rest) - mesh.vertices).max() < 1e-6
    lm = np.array([model.landmarks[k] for k in face.landmark_names])
    assert np.abs(deform(sim.landmarks, epi, face.skin.surface_faces) - lm).max() < 1e-6
    # a rigid motion of the simulation carries the fine mesh rigidly
    c, sn = np.cos(0.2), np.sin(0.2)
    R = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
    t = np.array([3.0, -2.0, 1.0])
    moved = sim.render_positions(epi @ R.T + t)
    assert np.abs(moved - (mesh.vertices @ R.T + t)).max() < 1e-6
