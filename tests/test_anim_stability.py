"""Stability sweep: random activations and timelines never give NaN, blow-up, inversion or skull
penetration, and the face comes to rest after the muscles relax."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.anim.dynamics import ImplicitEuler, SymplecticEuler, stable_symplectic_dt
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import Face, build_face
from pipeline.anim.facs import controls_at, parse_timeline
from pipeline.anim.simulate import FRAME_S
from tests.test_anim_fixtures import small_face


@pytest.fixture(scope="module")
def face() -> Face:
    v, f, lm, _ = small_face(False, 1500)
    return build_face(v, f, lm)


def _check(face: Face, sim: ImplicitEuler) -> None:
    assert np.all(np.isfinite(sim.x))
    assert np.abs(sim.x - face.skin.rest).max() < 40.0
    face.skull.jaw_deg = sim.jaw_now
    assert face.skull.inside_value(sim.x).min() >= 1.0 - 1e-6, "a node is inside the skull"


@pytest.mark.slow
def test_random_activations_stay_sane_and_come_to_rest(face: Face) -> None:
    rng = np.random.default_rng(11)
    cases = [(rng.uniform(0, 1, 23), float(rng.uniform())) for _ in range(2)] + [(np.ones(23), 1.0)]
    for act, jaw in cases:
        sim = ImplicitEuler(face, FRAME_S)
        sim.set_controls(act, jaw)
        peak = 0.0
        for _ in range(40):
            peak = max(peak, sim.step().kinetic_energy_uJ)
            _check(face, sim)
        assert face.inverted(sim.x) == 0
        sim.set_controls(np.zeros(23), 0.0)
        kes = []
        for _ in range(90):
            kes.append(sim.step().kinetic_energy_uJ)
            _check(face, sim)
        assert kes[-1] < 0.05 * max(kes), "kinetic energy must decay after the muscles relax"
        assert np.abs(sim.x - face.skin.rest).max() < 5.0, "the face must return towards rest"


@pytest.mark.slow
def test_random_timeline_is_stable(face: Face) -> None:
    rng = np.random.default_rng(5)
    doc = {"keyframes": [{"time_s": 0.25 * k, "muscles": {"zygomaticus_major_left": float(rng.uniform()),
                                                          "corrugator_supercilii_right": float(rng.uniform())},
                          "aus": {"26": float(rng.uniform()), "AU1": float(rng.uniform())}} for k in range(5)]}
    keys = parse_timeline(doc)
    sim = ImplicitEuler(face, FRAME_S)
    for k in range(80):
        act, jaw = controls_at(keys, k * FRAME_S)
        sim.set_controls(act, jaw)
        sim.step()
        _check(face, sim)
    assert face.inverted(sim.x) == 0


def test_out_of_range_controls_are_clipped(face: Face) -> None:
    sim = ImplicitEuler(face, FRAME_S)
    sim.set_controls(np.full(23, 7.0), np.nan)
    assert sim.act.max() == 1.0 and sim.jaw_deg == 0.0 and sim.act.min() == 1.0


def test_semi_implicit_reference_is_stable_only_below_its_limit(face: Face) -> None:
    dt = stable_symplectic_dt(face)
    assert dt < FRAME_S / 10            # frame-sized steps are far beyond the explicit limit
    sim = SymplecticEuler(face, dt)
    sim.set_controls(np.full(23, 0.5), 0.0)
    for _ in range(200):
        sim.step()
    assert np.all(np.isfinite(sim.x)) and np.abs(sim.x - face.skin.rest).max() < 40.0


@pytest.mark.parametrize(("doc", "message"), [
    ({}, "keyframes"),
    ({"keyframes": [{"aus": {"12": 1}}]}, "time_s"),
    ({"keyframes": [{"time_s": 1}, {"time_s": 0.5}]}, "increase"),
    ({"keyframes": [{"time_s": 0, "aus": {"99": 1}}]}, "AU99"),
    ({"keyframes": [{"time_s": 0, "aus": {"12": 1.5}}]}, "outside 0..1"),
    ({"keyframes": [{"time_s": 0, "muscles": {"buccinator": 1}}]}, "unknown muscle 'buccinator'"),
    ({"keyframes": [{"time_s": 0, "smile": 1}]}, "unknown keys"),
])
def test_timeline_errors_name_the_problem(doc: dict[str, object], message: str) -> None:
    with pytest.raises(AnimationError, match=message):
        parse_timeline(doc)
