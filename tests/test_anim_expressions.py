"""Each FACS action unit moves the landmarks its way; expressions combine their AUs; mirror symmetry."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.anim.face import Face, build_face
from pipeline.anim.facs import AU_JAW, AU_MUSCLES, BASIC_EXPRESSIONS, controls_from_aus
from pipeline.anim.muscles import MUSCLE_INDEX, MUSCLE_NAMES, mirror_muscle
from pipeline.anim.simulate import run_to_equilibrium
from tests.test_anim_fixtures import small_face

MAX_STEPS = 240


@pytest.fixture(scope="module")
def face() -> Face:
    v, f, lm, _ = small_face(False, 1500)
    return build_face(v, f, lm)


def _local_moves(face: Face, aus: dict[int, float]) -> tuple[dict[str, np.ndarray], float, int]:
    act, jaw = controls_from_aus(aus)
    res = run_to_equilibrium(face, act, jaw, max_steps=MAX_STEPS)
    assert np.all(np.isfinite(res.x))
    # at rest by speed; force equilibrium (res.at_equilibrium) is not reached yet, see docs/animation.md
    assert res.at_rest, f"not at rest in {MAX_STEPS} frames"
    d = face.landmark_positions(res.x) - face.landmark_positions(face.skin.rest)
    R = face.frame.R()
    return {n: d[i] @ R for i, n in enumerate(face.landmark_names)}, res.max_displacement_mm, res.inverted


@pytest.mark.slow
def test_au12_lifts_the_lip_corners_up_and_back(face: Face) -> None:
    m, dmax, inv = _local_moves(face, {12: 1.0})
    for side in ("right", "left"):
        c = m[f"{side}_mouth_corner"]
        assert c[1] >= 2.0, f"{side} corner rises only {c[1]:.2f} mm"
        assert c[2] < 0.0, "corner must move back (towards the cheekbone)"
    assert dmax <= 20.0 and inv == 0


@pytest.mark.slow
def test_au1_au2_raise_the_brows(face: Face) -> None:
    m, dmax, inv = _local_moves(face, {1: 1.0, 2: 1.0})
    for n in ("right_brow_inner", "left_brow_inner", "right_brow_outer", "left_brow_outer"):
        assert m[n][1] >= 2.0, f"{n} rises only {m[n][1]:.2f} mm"
    assert dmax <= 20.0 and inv == 0


@pytest.mark.slow
def test_au4_lowers_and_draws_together_the_inner_brows(face: Face) -> None:
    m, dmax, inv = _local_moves(face, {4: 1.0})
    r, left = m["right_brow_inner"], m["left_brow_inner"]
    assert r[1] < 0 and left[1] < 0
    together = r[0] - left[0]         # right moves to +x, left to -x
    assert np.hypot(r[1], r[0]) >= 2.0 and together > 0
    assert dmax <= 20.0 and inv == 0


@pytest.mark.slow
def test_au15_lowers_the_lip_corners(face: Face) -> None:
    m, dmax, inv = _local_moves(face, {15: 1.0})
    for side in ("right", "left"):
        assert m[f"{side}_mouth_corner"][1] <= -2.0
    assert dmax <= 20.0 and inv == 0


@pytest.mark.slow
@pytest.mark.parametrize("au", [9, 10])
def test_au9_au10_raise_the_upper_lip(face: Face, au: int) -> None:
    m, dmax, inv = _local_moves(face, {au: 1.0})
    assert m["upper_lip_mid"][1] >= 2.0, f"upper lip rises only {m['upper_lip_mid'][1]:.2f} mm"
    assert dmax <= 20.0 and inv == 0


@pytest.mark.slow
def test_au26_opens_the_mouth(face: Face) -> None:
    m, dmax, inv = _local_moves(face, {26: 1.0})
    opening = (m["upper_lip_mid"] - m["lower_lip_mid"])[1]
    assert opening >= 2.0, f"lips part by only {opening:.2f} mm"
    assert m["chin"][1] < -2.0
    assert dmax <= 20.0 and inv == 0


def test_expressions_are_the_sum_of_their_aus() -> None:
    for name, aus in BASIC_EXPRESSIONS.items():
        act, jaw = controls_from_aus(aus)
        expect = np.zeros(len(MUSCLE_NAMES))
        for au, val in aus.items():
            for m, w in AU_MUSCLES[au].items():
                expect[MUSCLE_INDEX[m]] += val * w
        assert np.allclose(act, np.minimum(expect, 1.0)), name
        assert jaw == max([val * AU_JAW.get(au, 0.0) for au, val in aus.items()] + [0.0])
    assert set(BASIC_EXPRESSIONS) == {"neutral", "happiness", "sadness", "surprise", "fear", "anger", "disgust"}
    assert np.all(controls_from_aus({})[0] == 0)


@pytest.mark.slow
def test_happiness_and_sadness_move_the_mouth_corners_their_way(face: Face) -> None:
    happy, _, _ = _local_moves(face, BASIC_EXPRESSIONS["happiness"])
    sad, _, _ = _local_moves(face, BASIC_EXPRESSIONS["sadness"])
    for side in ("right", "left"):
        assert happy[f"{side}_mouth_corner"][1] > 1.0
        assert sad[f"{side}_mouth_corner"][1] < -1.0


@pytest.mark.slow
def test_mirrored_activations_give_mirrored_motion() -> None:
    v, f, lm, mirror = small_face(True, 1500)
    face = build_face(v, f, lm)
    rng = np.random.default_rng(7)
    act = rng.uniform(0, 0.8, len(MUSCLE_NAMES))
    act_m = np.array([act[MUSCLE_INDEX[mirror_muscle(n)]] for n in MUSCLE_NAMES])
    # converged well below the 0.1 mm criterion, so the comparison tests the model, not where two
    # runs happened to stop (with 0.2 mm/s the nostrils' slow settling left 0.1 mm between them)
    a = run_to_equilibrium(face, act, 0.3, max_steps=400, speed_mm_s=0.05)
    b = run_to_equilibrium(face, act_m, 0.3, max_steps=400, speed_mm_s=0.05)
    nv = face.skin.nv
    wm = np.empty(face.lip_cut.n_uncut, dtype=np.int64)
    wm[face.skin.weld] = face.skin.weld[mirror]          # welded vertex -> welded mirror vertex
    wm = face.lip_cut.carry_map(wm)                      # ... and a lip-slit copy -> the mirror's copy
    da = a.x[:nv] - face.skin.rest[:nv]
    db = b.x[:nv] - face.skin.rest[:nv]
    # mirror across the face's sagittal plane (face x axis)
    fx = face.frame.x
    db_m = db[wm] - 2.0 * (db[wm] @ fx)[:, None] * fx[None, :]
    assert np.abs(da - db_m).max() < 0.1
    assert np.abs(da).max() > 1.0                          # something did move
