"""The topological lip cut (pipeline.anim.lipcut): on a small synthetic mouth the chain runs corner to
corner along the lip line, the cut adds one vertex per interior chain vertex, keeps every triangle's
orientation and leaves no triangle joining the lips; the embedding binds each side to its own lip; on
a real reconstruction every tissue element is whole and guarded and AU26 opens the slit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from pipeline.anim.embed import bind, deform
from pipeline.anim.errors import AnimationError
from pipeline.anim.lipcut import LipCut, cut_chain, lip_chain, side_of_slit

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
RIGHT, STOMION, LEFT = np.array([-14.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]), np.array([14.0, 0.0, 0.0])


def mouth_grid(nx: int = 21, ny: int = 11) -> tuple[F64, I64, NDArray[np.bool_]]:
    """A 40 × 20 mm patch in the face plane (x subject's left, y up, z out, lip line at y = 0) with a
    shallow groove along the lip line, triangles counter-clockwise from +z; and its border vertices."""
    x, y = np.meshgrid(np.linspace(-20, 20, nx), np.linspace(-10, 10, ny))
    v = np.stack([x.ravel(), y.ravel(), -np.exp(-0.5 * y.ravel() ** 2)], 1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    # quads split along the diagonal pointing away from the midline, so the grid is mirror symmetric
    left = v[a, 0] >= 0
    f = np.concatenate([np.stack([a, b, np.where(left, c, d)], 1),
                        np.stack([np.where(left, a, b), c, d], 1)])
    border = (np.abs(v[:, 0]) == 20) | (np.abs(v[:, 1]) == 10)
    return v, f, border


def face_normals(v: F64, f: I64) -> F64:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


@pytest.fixture(scope="module")
def grid_cut() -> tuple[F64, I64, LipCut]:
    v, f, border = mouth_grid()
    return v, f, cut_chain(v, f, lip_chain(v, f, RIGHT, STOMION, LEFT, border))


def test_the_chain_runs_from_corner_to_corner_along_the_lip_line(grid_cut: tuple[F64, I64, LipCut]) -> None:
    v, f, cut = grid_cut
    ch = cut.chain
    assert np.allclose(v[ch[0]], [-14, 0, -1]) and np.allclose(v[ch[-1]], [14, 0, -1])
    assert np.allclose(v[ch, 1], 0.0) and np.all(np.diff(v[ch, 0]) > 0)     # along the lip line, rightwards
    edges = {tuple(sorted(e)) for e in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).tolist()}
    assert all(tuple(sorted(e)) in edges for e in zip(ch[:-1].tolist(), ch[1:].tolist(), strict=True))


def test_the_cut_adds_one_vertex_per_interior_chain_vertex_and_keeps_orientation(
        grid_cut: tuple[F64, I64, LipCut]) -> None:
    v, f, cut = grid_cut
    assert len(cut.vertices) == len(v) + len(cut.chain) - 2 and cut.n_uncut == len(v)
    assert np.array_equal(cut.vertices[cut.source], cut.vertices)          # copies coincide with their source
    assert np.array_equal(cut.source[cut.faces], f)                        # same triangles, same winding
    assert np.allclose(face_normals(cut.vertices, cut.faces), face_normals(v, f))
    assert len(np.unique(cut.faces)) == len(cut.vertices)                  # every copy is used


def test_no_triangle_joins_the_lips(grid_cut: tuple[F64, I64, LipCut]) -> None:
    _, _, cut = grid_cut
    cy = cut.vertices[cut.faces].mean(1)[:, 1]
    above, below = np.zeros(len(cut.vertices), bool), np.zeros(len(cut.vertices), bool)
    above[cut.faces[cy > 0].ravel()] = True
    below[cut.faces[cy < 0].ravel()] = True
    mouth = np.abs(cut.vertices[:, 0]) < 14.0
    # between the corners no vertex is shared by a triangle above and one below the lip line
    assert not (above & below & mouth).any()
    assert (above & below)[cut.chain[[0, -1]]].all()                       # the corners stay joined
    # the fans of the cut: triangles touching the chain from below hold only copies, from above none
    assert np.array_equal(cut.side != 0, np.isin(cut.source[cut.faces], cut.chain[1:-1]).any(1))
    assert (cy[cut.side < 0] < 0).all() and (cy[cut.side > 0] > 0).all()
    on = np.isin(cut.faces, cut.chain[1:-1])
    assert not on[cut.side < 0].any() and not cut.is_copy[cut.faces[cut.side > 0]].any()


def test_a_mirror_map_carries_to_the_cut_mesh(grid_cut: tuple[F64, I64, LipCut]) -> None:
    v, _, cut = grid_cut
    key = {tuple(p): i for i, p in enumerate(np.round(v, 6).tolist())}
    mirror = np.array([key[tuple(p)] for p in np.round(v * [-1, 1, 1], 6).tolist()])
    assert np.array_equal(mirror[cut.chain], cut.chain[::-1])              # the chain is symmetric
    m = cut.carry_map(mirror)
    assert np.allclose(cut.vertices[m], cut.vertices * [-1, 1, 1])
    assert np.array_equal(cut.is_copy[m], cut.is_copy)                     # a copy's image is a copy


def test_unjoined_corners_and_a_border_chain_are_clear_errors() -> None:
    v, f, border = mouth_grid()
    apart = f[~((v[f][:, :, 0].min(1) < 0.5) & (v[f][:, :, 0].max(1) > -0.5))]   # a gap down the midline
    with pytest.raises(AnimationError, match="no path along the lip line"):
        lip_chain(v, apart, RIGHT, STOMION, LEFT, border)
    half = f[v[f][:, :, 1].min(1) >= 0]                                      # the lower lip missing
    chain = np.nonzero((v[:, 1] == 0) & (np.abs(v[:, 0]) <= 14))[0]
    with pytest.raises(AnimationError, match="border or a non-manifold"):
        cut_chain(v, half, chain)


def test_side_of_slit_follows_the_chain_polyline() -> None:
    line = np.array([[-15.0, 0.0], [0.0, -2.0], [15.0, 0.0]])
    p = np.array([[0, -1, 0], [0, -3, 0], [7.5, -0.5, 0], [7.5, -1.5, 0], [-14.5, 1, 0], [0, 20, 0]], float)
    assert side_of_slit(p, line, 15.0).tolist() == [1, -1, 1, -1, 0, 0]


def test_the_embedding_binds_each_lip_to_its_own_side(grid_cut: tuple[F64, I64, LipCut]) -> None:
    _, _, cut = grid_cut
    pts = np.array([[x, y, -np.exp(-0.5 * y * y)] for x in (-6.0, 0.0, 5.0) for y in (0.3, -0.3)])
    sides = side_of_slit(pts, cut.vertices[cut.chain, :2], 15.0)
    assert sides.tolist() == [1, -1] * 3
    emb = bind(pts, cut.vertices, cut.faces, point_side=sides, face_side=cut.side)
    assert np.abs(deform(emb, cut.vertices, cut.faces) - pts).max() < 1e-9
    opened = cut.vertices.copy()
    below = opened[:, 1] < 0
    below[cut.is_copy] = True
    opened[below, 1] -= 4.0                                                 # the lower lip drops 4 mm
    moved = deform(emb, opened, cut.faces) - pts
    assert np.allclose(moved[sides > 0], 0.0, atol=1e-9)
    assert np.allclose(moved[sides < 0], [0.0, -4.0, 0.0], atol=1e-9)


@pytest.mark.slow
def test_on_a_real_reconstruction_all_tissue_is_whole_and_the_mouth_opens(tmp_path: Path) -> None:
    from pipeline.anim.animate import prepare_simulation
    from pipeline.anim.dynamics import guarded_elements
    from pipeline.anim.facs import controls_from_aus
    from pipeline.anim.simulate import run_to_equilibrium
    from pipeline.face_model import load_face_model
    from pipeline.recon.run import reconstruct
    from pipeline.session_format import read_session
    from simulator.sessions import write_simulated_session

    write_simulated_session(tmp_path / "session", seed=1)
    reconstruct(read_session(tmp_path / "session"), tmp_path / "model")
    sim = prepare_simulation(load_face_model(tmp_path / "model"))
    face = sim.face
    s, cut = face.skin, face.lip_cut
    nv = s.nv
    assert guarded_elements(face).all()                                    # nothing left out for the lip line
    assert len(cut.chain) >= 8 and nv == cut.n_uncut + len(cut.chain) - 2
    # upper and lower tissue along the slit share no node but the corners'
    m = len(s.surface_faces)
    prism_nodes = np.concatenate([s.surface_faces + k * nv for k in range(3)], 1)      # (M, 9)
    up, low = set(prism_nodes[face.slit_side > 0].ravel()), set(prism_nodes[face.slit_side < 0].ravel())
    corners = {int(c) + k * nv for c in cut.chain[[0, -1]] for k in range(3)}
    assert up & low <= corners
    assert not face.kinematic[:nv][cut.chain].any() and not face.kinematic[:nv][cut.is_copy].any()
    assert (face.slit_side[:m] != 0).sum() >= 2 * (len(cut.chain) - 1)
    act, jaw = controls_from_aus({26: 1.0})
    res = run_to_equilibrium(face, act, jaw, max_steps=40)
    assert res.inverted == 0 and np.all(np.isfinite(res.x))
    d = (sim.landmark_positions(res.x) - sim.landmark_positions(s.rest)) @ face.frame.R()
    names = list(face.landmark_names)
    opening = d[names.index("upper_lip_mid"), 1] - d[names.index("lower_lip_mid"), 1]
    assert opening >= 2.0, f"the lips part by only {opening:.2f} mm"
    # the slit itself opens: at the stomion the lower copy leaves the upper one
    mid = cut.chain[1:-1]
    gap = np.linalg.norm(res.x[np.arange(cut.n_uncut, nv)] - res.x[mid], axis=1)
    assert gap.max() >= 2.0
