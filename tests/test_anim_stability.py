"""Stability sweep: random activations and timelines never give NaN, blow-up, inversion or skull
penetration, and the face comes to rest after the muscles relax. Also: the compiled kernels equal
their definitions (finite differences, direct sparse solve) and equilibrium is a force test."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from pipeline.anim.dynamics import ImplicitEuler, Prefactored, Springs, SymplecticEuler, stable_symplectic_dt
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import Face, build_face
from pipeline.anim.facs import controls_at, controls_from_aus, parse_timeline
from pipeline.anim.simulate import EQUILIBRIUM_MM, FRAME_S, run_to_equilibrium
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


def test_elastic_gradient_is_the_derivative_of_the_energy(face: Face) -> None:
    """Central differences of the fused spring + volume energy along random directions, at a state
    with stretched and compressed tetrahedra, and at one nearly flat tetrahedron."""
    springs = Springs(face)
    rng = np.random.default_rng(3)
    x = face.skin.rest + rng.normal(0.0, 0.15, face.skin.rest.shape)
    _, g = springs.elastic(x)
    ratio = springs.last_ratio
    assert (ratio > 1.0).any() and (ratio < 1.0).any()
    for _ in range(3):
        u = rng.normal(size=x.shape)
        eps = 1e-6
        fd = (springs.elastic(x + eps * u)[0] - springs.elastic(x - eps * u)[0]) / (2 * eps)
        assert fd == pytest.approx(float((g * u).sum()), rel=1e-5)
    # one tetrahedron squeezed nearly flat
    t = springs.tets[0]
    y = face.skin.rest.copy()
    apex = y[t[3]] - y[t[0]]
    normal = np.cross(y[t[1]] - y[t[0]], y[t[2]] - y[t[0]])
    normal /= np.linalg.norm(normal)
    y[t[3]] -= 0.97 * float(apex @ normal) * normal
    springs.elastic(y)
    assert 0.0 < springs.last_ratio[0] < 0.1
    u = np.zeros_like(y)
    u[t[3]] = normal
    fd = (springs.elastic(y + 1e-6 * u)[0] - springs.elastic(y - 1e-6 * u)[0]) / 2e-6
    assert fd == pytest.approx(float((springs.elastic(y)[1] * u).sum()), rel=1e-5)


def test_inverting_a_tissue_element_has_infinite_energy(face: Face) -> None:
    springs = Springs(face)
    k = int(np.nonzero(springs.tissue)[0][0])
    t = springs.tets[k]
    x = face.skin.rest.copy()
    x[t[3]] = x[t[0]] - (x[t[3]] - x[t[0]])            # apex reflected through the base vertex
    none = np.zeros(len(springs.V0), dtype=bool)
    assert springs.inverts(x, none)
    assert springs.elastic(x, none)[0] == np.inf
    assert np.isfinite(springs.elastic(x)[0])              # without the check the energy is finite


def test_prefactored_solve_equals_a_direct_sparse_solve(face: Face) -> None:
    sim = ImplicitEuler(face, FRAME_S)
    A = (sim.springs.laplacian() + sp.diags(sim.minert)).tocsc()
    rows = sim.fi
    q = np.random.default_rng(1).normal(size=(face.n, 3))
    got = Prefactored(A, rows).solve(q)
    want = np.zeros_like(q)
    want[rows] = sla.spsolve(A[rows][:, rows].tocsc(), q[rows])
    assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max()
    assert np.all(got[~sim.free] == 0.0)


def test_skull_contact_gradient_and_inside_value(face: Face) -> None:
    skull = face.skull
    skull.jaw_deg = 6.0
    rng = np.random.default_rng(2)
    p = face.skin.rest[rng.choice(face.n, 300, replace=False)] + rng.normal(0.0, 2.0, (300, 3))
    q, qj = skull._local(p)
    want = np.min([((((qj if j else q) - c) / a) ** 2).sum(1)
                   for c, a, j in zip(skull.centres, skull.axes, skull.jaw_part, strict=True)], axis=0)
    assert np.allclose(skull.inside_value(p), want, rtol=1e-12, atol=1e-12)
    near = want < 1.3
    pts = p[near]
    e, g = skull.contact(pts, 200.0)
    assert e > 0.0
    u = rng.normal(size=pts.shape)
    fd = (skull.contact(pts + 1e-6 * u, 200.0)[0] - skull.contact(pts - 1e-6 * u, 200.0)[0]) / 2e-6
    assert fd == pytest.approx(float((g * u).sum()), rel=1e-5)
    skull.jaw_deg = 0.0


@pytest.mark.slow
def test_equilibrium_is_reached_and_is_a_force_test(face: Face) -> None:
    act, jaw = controls_from_aus({12: 1.0})
    res = run_to_equilibrium(face, act, jaw, max_steps=240)
    assert res.at_equilibrium and res.steps < 240
    assert res.correction_mm < EQUILIBRIUM_MM and res.inverted == 0
    # "at rest" by a lax speed test after two frames, but the force test still says no
    early = run_to_equilibrium(face, act, jaw, max_steps=2, speed_mm_s=1e9, hold=1)
    assert early.at_rest and not early.at_equilibrium and early.correction_mm > EQUILIBRIUM_MM
