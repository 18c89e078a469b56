"""Stability sweep: random activations and timelines never give NaN, blow-up, inversion or skull
penetration, and the face comes to rest after the muscles relax. Also: the compiled kernels equal
their definitions (finite differences, direct sparse solve) and equilibrium is a force test."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from numpy.typing import NDArray

from pipeline.anim.dynamics import (
    DEGENERATE_FRACTION,
    ImplicitEuler,
    Prefactored,
    Springs,
    StepInfo,
    SymplecticEuler,
    corner_tets,
    guarded_elements,
    inverted_elements,
    stable_symplectic_dt,
)
from pipeline.anim.errors import AnimationError
from pipeline.anim.face import Face, build_face
from pipeline.anim.facs import controls_at, controls_from_aus, parse_timeline
from pipeline.anim.simulate import EQUILIBRIUM_MM, FRAME_S, run_to_equilibrium
from pipeline.anim.skin import tet_volumes
from tests.test_anim_fixtures import small_face

F64 = NDArray[np.float64]


@pytest.fixture(scope="module")
def face() -> Face:
    v, f, lm, _ = small_face(False, 1500)
    return build_face(v, f, lm)


@pytest.fixture(scope="module")
def skewed_face() -> Face:
    """The test face with a tissue depth that jumps between 1.2 and 7.7 mm over a few millimetres (the
    philtrum prism of the seed 1 reconstruction that inverted had depths 1.2 / 7.7 / 1.25 mm), so
    many prisms are skewed and one of their split tetrahedra falls under the volume term's sliver cut."""
    import pipeline.anim.face as face_mod

    v, f, lm, _ = small_face(False, 1500)
    table = face_mod.interpolate_depth

    def jumpy(vertices: F64, points: F64, depths: F64, power: float = 2.0) -> F64:
        d = table(vertices, points, depths, power)
        wave = np.sin(vertices[:, 0] / 3.0) * np.sin(vertices[:, 1] / 3.0)
        return np.where(wave > 0.3, 1.2, np.maximum(d, 7.7))

    face_mod.interpolate_depth = jumpy
    try:
        return build_face(v, f, lm)
    finally:
        face_mod.interpolate_depth = table


def _sliver_split(face: Face) -> np.ndarray:
    """(2, M) elements with a split tetrahedron under the volume term's sliver cut."""
    m = len(face.skin.surface_faces)
    v0 = tet_volumes(face.skin.rest, face.skin.tets).reshape(2, 6, m)
    return np.asarray((v0 <= DEGENERATE_FRACTION * np.median(np.abs(v0))).any(1))


def _check(face: Face, sim: ImplicitEuler) -> None:
    assert np.all(np.isfinite(sim.x))
    assert np.abs(sim.x - face.skin.rest).max() < 40.0
    face.skull.jaw_deg = sim.jaw_now
    assert face.skull.inside_value(sim.x).min() >= 1.0 - 1e-6, "a node is inside the skull"


@pytest.mark.slow
def test_random_activations_stay_sane_and_come_to_rest(face: Face) -> None:
    rng = np.random.default_rng(11)
    cases = [(rng.uniform(0, 1, 23), float(rng.uniform())) for _ in range(2)] + [(np.ones(23), 1.0)]
    cases.append(controls_from_aus({26: 1.0, 27: 1.0}))   # the widest jaw drop alone
    for act, jaw in cases:
        sim = ImplicitEuler(face, FRAME_S)
        sim.set_controls(act, jaw)
        peak = 0.0
        for _ in range(40):
            peak = max(peak, sim.step().kinetic_energy_uJ)
            _check(face, sim)
            # the border elements the jaw carries are guarded and counted too
            assert face.inverted(sim.x) == 0 and face.inverted_prescribed(sim.x) == 0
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


@pytest.mark.slow
def test_skewed_prisms_never_invert(skewed_face: Face) -> None:
    """Random full-strength activations on the face with skewed prisms: no guarded element inverts in
    any frame, also not by the old mean-volume count, and the elements with a sliver split tetrahedron
    (unguarded by the volume term before) are guarded."""
    face = skewed_face
    guard = guarded_elements(face)
    skew = _sliver_split(face) & guard
    assert skew.sum() >= 20, "the test face must have skewed prisms"
    m = len(face.skin.surface_faces)
    v0 = tet_volumes(face.skin.rest, face.skin.tets).reshape(2, 6, m).sum(1)
    rng = np.random.default_rng(7)
    for act, jaw in [(np.ones(23), 1.0), (rng.uniform(0, 1, 23), float(rng.uniform()))]:
        sim = ImplicitEuler(face, FRAME_S)
        sim.set_controls(act, jaw)
        for _ in range(30):
            sim.step()
            _check(face, sim)
            assert face.inverted(sim.x) == 0
        mean = tet_volumes(sim.x, face.skin.tets).reshape(2, 6, m).sum(1)
        # the mean-volume count on the free tissue (a border element the jaw squeezes flat can have
        # positive corners and a negative split-volume sum; the corner test is the definition)
        assert not ((mean <= 0) & (v0 > 0) & guard & ~face.prescribed_elements()).any()


def test_the_count_and_the_solver_share_one_definition(face: Face) -> None:
    """Face.inverted counts exactly the elements whose guarded corners the solver's energy rejects:
    random states, and one state with a single element's inner node pushed through its outer triangle."""
    springs = Springs(face)
    guard = guarded_elements(face)
    none = np.zeros(len(springs.C0), dtype=bool)
    rng = np.random.default_rng(4)
    for sigma in (0.05, 0.4, 1.0):
        x = face.skin.rest + rng.normal(0.0, sigma, face.skin.rest.shape)
        n_inv = face.inverted(x)
        assert n_inv == int((inverted_elements(face, x) & guard).sum())
        assert (springs.elastic(x, none)[0] == np.inf) == (n_inv > 0)
    s, k = np.argwhere(guard)[0]
    c = corner_tets(face.skin.surface_faces, face.skin.nv)[s, 0, k]        # inner corner a: (a, b, c, A)
    x = face.skin.rest.copy()
    x[c[0]] = x[c[3]] + (x[c[3]] - x[c[0]])                                  # a reflected through A
    assert face.inverted(x) >= 1 and springs.elastic(x, none)[0] == np.inf
    assert np.isfinite(springs.elastic(x)[0])                               # without the check: finite


def test_corner_test_sees_a_skewed_prism_the_sliver_cut_missed() -> None:
    """One prism with depths 1.2 / 7.7 / 1.25 mm: a split tetrahedron is a sliver (skipped by the volume
    term); squashing the prism so that its mean volume turns negative inverts a corner."""
    tri = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    depth = np.array([1.2, 7.7, 1.25])
    inner = tri - depth[:, None] * np.array([0.0, 0.0, 1.0]) + np.array([[0.0, 0.0, 0.0], [-3.0, 0.5, 0.0],
                                                                       [0.0, 0.0, 0.0]])
    x = np.concatenate([tri, 0.5 * (tri + inner), inner])       # epidermis, dermis, hypodermis
    f = np.array([[0, 1, 2]])
    corners = corner_tets(f, 3).reshape(-1, 4)
    assert (tet_volumes(x, corners) > 0).all()
    y = x.copy()
    y[7] = y[1] + np.array([0.0, 0.0, 0.6])                     # the deep node pushed above the surface
    y[4] = 0.5 * (y[1] + y[7])
    assert (tet_volumes(y, corners) <= 0).any()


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
    ratio = tet_volumes(x, springs.tets) / springs.V0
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
    assert 0.0 < tet_volumes(y, springs.tets[:1])[0] / springs.V0[0] < 0.1
    u = np.zeros_like(y)
    u[t[3]] = normal
    fd = (springs.elastic(y + 1e-6 * u)[0] - springs.elastic(y - 1e-6 * u)[0]) / 2e-6
    assert fd == pytest.approx(float((springs.elastic(y)[1] * u).sum()), rel=1e-5)
    # one guarded corner squeezed into the inversion barrier (V/V0 = 0.03)
    c = springs.corners[0]
    y = face.skin.rest.copy()
    normal = np.cross(y[c[1]] - y[c[0]], y[c[2]] - y[c[0]])
    normal /= np.linalg.norm(normal)
    y[c[3]] -= 0.97 * float((y[c[3]] - y[c[0]]) @ normal) * normal
    springs.elastic(y)
    assert springs.last_ratio[0] == pytest.approx(0.03)
    for u in (rng.normal(size=y.shape), np.where(np.arange(face.n)[:, None] == c[3], normal, 0.0)):
        fd = (springs.elastic(y + 1e-7 * u)[0] - springs.elastic(y - 1e-7 * u)[0]) / 2e-7
        assert fd == pytest.approx(float((springs.elastic(y)[1] * u).sum()), rel=1e-5)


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
    # "at rest" by a lax speed test after two one-iteration frames, but the force test still says no
    early = run_to_equilibrium(face, act, jaw, max_steps=2, speed_mm_s=1e9, hold=1,
                               solver=ImplicitEuler(face, FRAME_S, max_iterations=1))
    assert early.at_rest and not early.at_equilibrium and early.correction_mm > EQUILIBRIUM_MM


class _Diverging(ImplicitEuler):
    """A solver whose every step doubles the free nodes' distance from rest plus 50 mm: a blow-up."""

    def step(self) -> StepInfo:
        info = super().step()
        rest = self.face.skin.rest
        self.x = np.where(self.free[:, None], rest + 2.0 * (self.x - rest) + 50.0, self.x)
        self.v = np.zeros_like(self.x)     # slow by the speed test: only the blow-up check can stop it
        return info


def test_a_blow_up_is_never_reported_as_equilibrium(face: Face) -> None:
    act, jaw = controls_from_aus({12: 1.0})
    res = run_to_equilibrium(face, act, jaw, max_steps=40, solver=_Diverging(face, FRAME_S))
    assert not res.at_equilibrium
    assert res.steps < 40 and res.max_displacement_mm > 1000.0
