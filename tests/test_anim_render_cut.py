"""The render mesh cut along the lip line, with the mouth bag (pipeline.anim.mouth): on a test face whose
render mesh is finer than its simulation mesh and UV-split along the midline (a seam across the lip
line), no render triangle joins the two lips, so at AU26 none stretches across the opening (uncut, the
same binding stretches them); the cut's two copies coincide at rest and the rest mesh is reproduced; a
front render at AU26 shows the dark mouth interior in the opening, not the background and not lip
texture; the dark texel and the bag's orientation on their own."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from pipeline.anim.animate import Simulation, prepare_simulation
from pipeline.anim.embed import bind, deform
from pipeline.anim.facs import controls_from_aus
from pipeline.anim.mouth import BAG_RGB, RenderMesh, dark_texel, mouth_bag
from pipeline.anim.simulate import run_to_equilibrium
from pipeline.face_model import FaceModel, load_face_model, save_face_model
from pipeline.geometry import Intrinsics, homogeneous, vertex_normals
from tests.test_anim_fixtures import save_test_model

F64 = NDArray[np.float64]
RENDER_TRIANGLES = 6000      # the render mesh ...
SIM_TRIANGLES = 2000         # ... is about 3× finer than the simulation mesh (7× on a reconstruction)
AU26_STEPS = 40              # enough for the lips to part by a few mm
NEAR_MOUTH_MM = 5.0          # triangles within this of the lip line (face-local y) are "near the mouth"
VIEW_PX = 240                # side of the close front render of the mouth


@dataclass
class Opened:
    model: FaceModel
    sim: Simulation
    rest: F64        # render positions at rest (N, 3) mm
    au26: F64        # render positions at AU26 (N, 3) mm
    x: F64           # simulation node positions at AU26


def _split_along_midline(model: FaceModel) -> FaceModel:
    """The model with a UV seam down the face's midline: the triangles right of it (model -x) get
    their own copies of the midline vertices, with the same position and texture coordinates."""
    v, f = model.vertices, model.faces.copy()
    mid_x = 0.5 * (model.landmarks["right_mouth_corner"][0] + model.landmarks["left_mouth_corner"][0])
    d = np.abs(v[:, 0] - mid_x)
    on = np.zeros(len(v), dtype=bool)
    on[np.argsort(d)[: max(8, int(0.01 * len(v)))]] = True
    right = v[f].mean(1)[:, 0] < mid_x
    dup = np.unique(f[right][on[f[right]]])
    new = np.full(len(v), -1)
    new[dup] = len(v) + np.arange(len(dup))
    fr = f[right]
    f[right] = np.where(on[fr], new[fr], fr)
    return FaceModel(np.concatenate([v, v[dup]]), f, np.concatenate([model.uv, model.uv[dup]]),
                     model.texture, model.landmarks)


@pytest.fixture(scope="module")
def opened(tmp_path_factory: pytest.TempPathFactory) -> Opened:
    root = tmp_path_factory.mktemp("render-cut")
    save_test_model(root / "m", RENDER_TRIANGLES)
    model = _split_along_midline(load_face_model(root / "m"))
    save_face_model(root / "split", model)
    model = load_face_model(root / "split")
    sim = prepare_simulation(model, SIM_TRIANGLES)
    act, jaw = controls_from_aus({26: 1.0})
    res = run_to_equilibrium(sim.face, act, jaw, max_steps=AU26_STEPS)
    assert res.inverted == 0
    return Opened(model, sim, sim.render_positions(sim.face.skin.rest), sim.render_positions(res.x), res.x)


def _longest_edge(p: F64, f: NDArray[np.int64]) -> F64:
    out: F64 = np.linalg.norm(p[f] - p[np.roll(f, 1, axis=1)], axis=2).max(1)
    return out


def _near_mouth(o: Opened, faces: NDArray[np.int64], positions: F64) -> NDArray[np.bool_]:
    """Triangles within NEAR_MOUTH_MM of the lip line, at rest, from that far beyond one mouth corner
    to as far beyond the other."""
    frame = o.sim.face.frame
    chain = frame.to_local(o.sim.mesh.chain)
    c = frame.to_local(positions[faces].mean(1))
    line_y = np.interp(c[:, 0], chain[:, 0], chain[:, 1])
    out: NDArray[np.bool_] = ((c[:, 0] > chain[0, 0] - NEAR_MOUTH_MM) & (c[:, 0] < chain[-1, 0] + NEAR_MOUTH_MM)
                              & (np.abs(c[:, 1] - line_y) < NEAR_MOUTH_MM))
    return out


@pytest.mark.slow
def test_the_seam_crosses_the_lip_line_and_the_cut_keeps_it_continuous(opened: Opened) -> None:
    mesh = opened.sim.mesh
    copies = mesh.seam[:, 1]
    assert len(mesh.seam) > len(opened.sim.face.lip_cut.chain)       # finer than the simulation cut
    assert np.array_equal(mesh.vertices[: mesh.n_input], opened.model.vertices)
    assert np.array_equal(mesh.vertices[copies], mesh.vertices[mesh.seam[:, 0]])
    assert np.array_equal(mesh.uv[copies], mesh.uv[mesh.seam[:, 0]])  # same texels
    # the midline seam's split vertices on the lip line were each copied: both UV charts are cut
    key = np.round(mesh.vertices[mesh.seam[:, 0]] / 1e-4).astype(np.int64)
    assert len(np.unique(key, axis=0)) < len(key)


@pytest.mark.slow
def test_no_render_triangle_joins_the_lips(opened: Opened) -> None:
    mesh, face = opened.sim.mesh, opened.sim.face
    lip = mesh.faces[~mesh.bag_faces]
    side = mesh.side[lip]
    assert not ((side.max(1) > 0) & (side.min(1) < 0)).any()
    # nor follows both: the simulation triangles its vertices are bound to are on one lip (the
    # corners, side 0, join both lips in both meshes)
    bound = face.slit_side[opened.sim.render.tri][lip]
    sided = (side != 0).all(1)
    assert not ((bound.max(1) > 0) & (bound.min(1) < 0))[sided].any()


@pytest.mark.slow
def test_at_au26_no_triangle_stretches_across_the_opening(opened: Opened) -> None:
    mesh, face = opened.sim.mesh, opened.sim.face
    gap = np.linalg.norm(opened.au26[mesh.seam[:, 0]] - opened.au26[mesh.seam[:, 1]], axis=1)
    assert gap.max() > 2.0                                             # the mouth did open
    lip = mesh.faces[~mesh.bag_faces]
    near = _near_mouth(opened, lip, mesh.vertices)
    assert near.sum() > 50
    ratio = _longest_edge(opened.au26, lip[near]) / _longest_edge(mesh.vertices, lip[near])
    assert ratio.max() < 2.5, f"{(ratio >= 2.5).sum()} triangles stretched up to {ratio.max():.1f}×"
    # the same model uncut, bound by the side rule alone: its triangles across the slit do stretch
    model = opened.model
    epi, sf = face.skin.rest[: face.skin.nv], face.skin.surface_faces
    uncut = bind(model.vertices, epi, sf, point_side=face.point_sides(model.vertices), face_side=face.slit_side)
    moved = deform(uncut, opened.x[: face.skin.nv], sf)
    near0 = _near_mouth(opened, model.faces, model.vertices)
    ratio0 = _longest_edge(moved, model.faces[near0]) / _longest_edge(model.vertices, model.faces[near0])
    assert ratio0.max() > 2.0 and ratio.max() < 0.6 * ratio0.max()


@pytest.mark.slow
def test_at_rest_the_cut_is_closed_and_the_mesh_reproduced(opened: Opened) -> None:
    mesh = opened.sim.mesh
    assert np.abs(opened.rest - mesh.vertices).max() < 1e-6
    assert np.linalg.norm(opened.rest[mesh.seam[:, 0]] - opened.rest[mesh.seam[:, 1]], axis=1).max() < 1e-6
    # the bag lies folded behind the closed lips: no part of it in front of the lip line
    frame = opened.sim.face.frame
    bag = np.unique(mesh.faces[mesh.bag_faces])
    assert frame.to_local(opened.rest[bag])[:, 2].max() <= frame.to_local(mesh.chain)[:, 2].max() + 1e-9


def _front_view(mesh: RenderMesh, positions: F64, centre: F64, width_mm: float) -> tuple[
        NDArray[np.uint8], Intrinsics, F64]:
    """A close front render (RGB, white background) of the mesh, ``width_mm`` wide at ``centre``."""
    from pipeline.render import Lighting, Renderer

    K = Intrinsics.for_field_of_view(10.0, VIEW_PX)
    dist = width_mm / (2 * np.tan(np.radians(5.0)))
    R = np.diag([1.0, -1.0, -1.0])                                      # camera on +Z looking back
    T = homogeneous(R, -R @ centre + np.array([0.0, 0.0, dist]))
    r = Renderer(VIEW_PX, VIEW_PX)
    try:
        uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], 1)
        res = r.render(positions, mesh.faces, K, T_cam_from_mesh=T, uv=uv, texture=mesh.texture,
                       normals=vertex_normals(positions, mesh.faces), lighting=Lighting(), outputs=("color",),
                       background=(255, 255, 255))
    finally:
        r.release()
    assert res.color is not None
    return res.color, K, T


def _opening_pixels(o: Opened, K: Intrinsics, T: F64) -> NDArray[np.bool_]:
    """Pixels strictly between the projected upper and lower cut edges at AU26 (1 px margin)."""
    mesh = o.sim.mesh

    def project(p: F64) -> F64:
        c = p @ T[:3, :3].T + T[:3, 3]
        return np.stack([K.fx * c[:, 0] / c[:, 2] + K.cx, K.fy * c[:, 1] / c[:, 2] + K.cy], 1)

    up, low = project(o.au26[mesh.seam[:, 0]]), project(o.au26[mesh.seam[:, 1]])
    mask = np.zeros((VIEW_PX, VIEW_PX), dtype=bool)
    for u in range(VIEW_PX):
        near = np.abs(up[:, 0] - u) < 1.0
        if near.any() and (np.abs(low[:, 0] - u) < 1.0).any():
            top, bottom = up[near, 1].max(), low[np.abs(low[:, 0] - u) < 1.0, 1].min()
            mask[int(np.ceil(top + 1.0)): int(np.floor(bottom - 1.0)) + 1, u] = True
    return mask


@pytest.mark.slow
def test_a_front_render_at_au26_shows_the_dark_mouth_interior(opened: Opened) -> None:
    mesh = opened.sim.mesh
    centre = mesh.chain.mean(0)
    width = float(np.ptp(mesh.chain[:, 0])) * 1.4
    img, K, T = _front_view(mesh, opened.au26, centre, width)
    inside = _opening_pixels(opened, K, T)
    assert inside.sum() > 50, "the opening covers too few pixels to judge"
    px = img[inside].astype(int)
    background = (px > 245).all(1)
    dark = px.max(1) < 100
    assert not background.any() and dark.mean() > 0.95, f"{background.mean():.2f} background, {dark.mean():.2f} dark"
    # without the bag the opening shows the background: the test sees the difference
    no_bag = RenderMesh(mesh.vertices, mesh.faces[~mesh.bag_faces], mesh.uv, mesh.texture, mesh.side,
                        mesh.n_input, mesh.seam, mesh.bag_faces[~mesh.bag_faces], mesh.chain)
    img2, _, _ = _front_view(no_bag, opened.au26, centre, width)
    assert (img2[inside] > 245).all(1).mean() > 0.5


def test_the_dark_texel_keeps_every_other_texel_in_place() -> None:
    rng = np.random.default_rng(0)
    tex = rng.integers(100, 255, (32, 40, 3)).astype(np.uint8)
    faces = np.array([[0, 1, 2]])

    def texel(t: NDArray[np.uint8], uv: F64) -> NDArray[np.uint8]:
        h, w = t.shape[:2]
        return t[np.floor((1 - uv[:, 1]) * h).astype(int).clip(0, h - 1), np.floor(uv[:, 0] * w).astype(int)]

    # an atlas using its left half: the spot goes into the free right half
    uv = np.array([[0.02, 0.02], [0.45, 0.02], [0.02, 0.98]])
    probe = np.array([[0.1, 0.1], [0.2, 0.5], [0.05, 0.9]])
    t1, uv1, spot1 = dark_texel(tex, uv, faces)
    assert t1.shape == tex.shape and np.array_equal(uv1, uv) and spot1[0] > 0.5
    assert np.array_equal(texel(t1, probe), texel(tex, probe))
    assert np.array_equal(texel(t1, spot1[None])[0], BAG_RGB)
    # a full atlas: a band under it, the other uvs moved so they sample the same texels
    full, square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]])
    t2, _, spot2 = dark_texel(tex, full, square)
    assert t2.shape[0] > tex.shape[0] and t2.shape[1] == tex.shape[1]
    _, moved, _ = dark_texel(tex, np.concatenate([full, probe]), square)
    assert np.array_equal(texel(t2, moved[4:]), texel(tex, probe))
    assert np.array_equal(texel(t2, spot2[None])[0], BAG_RGB)


def test_the_mouth_bag_is_a_closed_pocket_facing_into_the_mouth() -> None:
    x = np.linspace(-20.0, 20.0, 11)
    chain = np.stack([x, np.zeros_like(x), -0.01 * x**2], 1)
    v, f, side = mouth_bag(chain, np.array([0.0, 0.0, -1.0]), depth_mm=4.0)
    k = len(chain) - 2
    assert len(v) == 2 + 4 * k and side.tolist() == [0, 0] + [1] * 2 * k + [-1] * 2 * k
    # open it: the upper rows up 3 mm, the lower ones down 3 mm
    opened = v + np.c_[np.zeros(len(v)), 3.0 * side, np.zeros(len(v))]
    n = np.cross(opened[f[:, 1]] - opened[f[:, 0]], opened[f[:, 2]] - opened[f[:, 0]])
    row = np.r_[-1, -1, np.repeat(np.arange(4), k)][f]                 # -1 corner, 0..3 the rows
    roof, floor = np.isin(row, [-1, 0, 1]).all(1), np.isin(row, [-1, 2, 3]).all(1)
    back = ~roof & ~floor
    assert (n[roof, 1] < 0).all() and (n[floor, 1] > 0).all() and (n[back, 2] > 0).all()
    # closed: every edge is shared by two triangles except the two lip edges
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    assert (count == 1).sum() == 2 * (k + 1) and count.max() == 2
