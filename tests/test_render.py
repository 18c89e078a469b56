"""The shared headless renderer: pixel-centre convention, exact depth, ids, texture orientation, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from pipeline.geometry import Intrinsics, homogeneous, project_points, rot_y
from pipeline.render import Lighting, Renderer


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    r = Renderer(200, 200)
    yield r
    r.release()


def _squares(centres: np.ndarray, half_px: float, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Fronto-parallel squares of ±half_px pixels around camera-frame points (two triangles each)."""
    v, f = [], []
    for i, c in enumerate(centres):
        h = half_px * c[2] / K.fx
        corners = c + np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])
        v.append(corners)
        f += [[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]]
    return np.concatenate(v), np.array(f)


def test_projected_point_lands_on_its_rendered_pixel(renderer: Renderer) -> None:
    # Squares of ±0.6 px cover exactly the pixels whose centres lie within 0.6 px of the projected
    # point; with the OpenCV integer-centre convention their centroid is within 0.4 px of it. A
    # half-pixel convention error would put it up to 0.7 px away.
    K = Intrinsics(fx=310.0, fy=305.0, cx=99.3, cy=101.7)
    rng = np.random.default_rng(5)
    uv = rng.uniform(10, 190, (150, 2))
    z = rng.uniform(600, 1500, 150)
    centres = np.stack([(uv[:, 0] - K.cx) / K.fx * z, (uv[:, 1] - K.cy) / K.fy * z, z], axis=1)
    assert np.allclose(project_points(centres, K), uv)
    v, f = _squares(centres, 0.6, K)
    res = renderer.render(v, f, K, outputs=("tri_id",))
    assert res.tri_id is not None
    errs = []
    rows, cols = np.nonzero(res.tri_id >= 0)
    square = res.tri_id[rows, cols] // 2
    for i in range(len(uv)):
        m = square == i
        # Pixels whose centres fall inside the square; skip squares partly hidden by nearer ones.
        nx = np.sum(np.abs(np.arange(200) - uv[i, 0]) < 0.6)
        ny = np.sum(np.abs(np.arange(200) - uv[i, 1]) < 0.6)
        if m.sum() != nx * ny:
            continue
        errs.append((abs(cols[m].mean() - uv[i, 0]), abs(rows[m].mean() - uv[i, 1])))
    assert len(errs) > 120
    assert np.max(errs) <= 0.41


def test_depth_is_exact_z_of_a_tilted_plane(renderer: Renderer) -> None:
    K = Intrinsics.for_field_of_view(20.0)
    R = rot_y(35.0)
    n = R @ np.array([0.0, 0.0, -1.0])          # plane normal (towards the camera side)
    p0 = np.array([10.0, -5.0, 1000.0])
    s = 400.0
    local = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], float)
    v = local @ R.T + p0
    res = renderer.render(v, np.array([[0, 1, 2], [0, 2, 3]]), K, outputs=("depth", "tri_id", "normal"))
    assert res.depth_mm is not None and res.tri_id is not None and res.normal is not None
    hit = res.tri_id >= 0
    assert hit.mean() > 0.9
    vv, uu = np.nonzero(hit)
    rays = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones(len(uu))], axis=1)
    z_true = (n @ p0) / (rays @ n)
    assert np.max(np.abs(res.depth_mm[hit] - z_true)) < 2e-3   # mm, float32 at ~1 m
    assert np.all(np.isnan(res.depth_mm[~hit]))
    # Vertex normals of a flat quad are its face normal (up to half-float precision).
    face_n = np.cross(v[1] - v[0], v[2] - v[0])
    face_n /= np.linalg.norm(face_n)
    assert np.allclose(res.normal[hit], face_n, atol=2e-3)


def test_triangle_ids_and_background(renderer: Renderer) -> None:
    K = Intrinsics.for_field_of_view(30.0)
    near = np.array([[-50, -50, 800], [50, -50, 800], [0, 50, 800]], float)
    far = near * np.array([4.0, 4.0, 1.0]) + np.array([0, 0, 200.0])
    res = renderer.render(np.concatenate([far, near]), np.array([[0, 1, 2], [3, 4, 5]]), K,
                          outputs=("tri_id", "depth"))
    assert res.tri_id is not None and res.depth_mm is not None
    assert res.tri_id[100, 100] == 1                  # the near triangle wins the depth test
    assert res.depth_mm[100, 100] == pytest.approx(800.0, abs=1e-3)
    assert res.tri_id[0, 0] == -1 and np.isnan(res.depth_mm[0, 0])
    assert set(np.unique(res.tri_id)) == {-1, 0, 1}


def test_texture_orientation_and_lighting(renderer: Renderer) -> None:
    # uv (0, 0) is the top-left corner of the texture's first row.
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4, :4] = (255, 0, 0)        # top-left red
    tex[:4, 4:] = (0, 255, 0)        # top-right green
    tex[4:, :4] = (0, 0, 255)        # bottom-left blue
    tex[4:, 4:] = (255, 255, 255)
    K = Intrinsics.for_field_of_view(30.0)
    s = 200.0
    v = np.array([[-s, -s, 1000], [s, -s, 1000], [s, s, 1000], [-s, s, 1000]], float)   # image top = −y
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    res = renderer.render(v, faces, K, uv=uv, texture=tex, outputs=("color", "albedo"))
    assert res.color is not None and res.albedo is not None
    assert tuple(res.color[60, 60]) == (255, 0, 0)
    assert tuple(res.color[60, 140]) == (0, 255, 0)
    assert tuple(res.color[140, 60]) == (0, 0, 255)
    lit = renderer.render(v, faces, K, uv=uv, texture=tex, outputs=("color", "albedo"),
                          lighting=Lighting(ambient=0.2, lights=(((0, 0, -1), 0.3),)))
    assert lit.color is not None and lit.albedo is not None
    assert lit.color[140, 140, 0] == pytest.approx(0.5 * 255, abs=2)       # (0.2 + 0.3·cos 0) × white
    assert tuple(lit.albedo[140, 140]) == (255, 255, 255)


def test_uploaded_mesh_pose_and_other_thread(renderer: Renderer) -> None:
    K = Intrinsics.for_field_of_view(30.0)
    tri = np.array([[-50, -50, 0], [50, -50, 0], [0, 50, 0]], float)
    mesh = renderer.upload_mesh(tri, np.array([[0, 1, 2]]), colors=np.ones((3, 3)))
    out: dict[str, float] = {}

    def work() -> None:
        res = renderer.draw(mesh, K, T_cam_from_mesh=homogeneous(np.eye(3), np.array([0, 0, 750.0])),
                            outputs=("depth",))
        assert res.depth_mm is not None
        out["z"] = float(res.depth_mm[100, 100])

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert out["z"] == pytest.approx(750.0, abs=1e-3)
    renderer.free_mesh(mesh)


def test_bad_input_is_refused(renderer: Renderer) -> None:
    K = Intrinsics.for_field_of_view(30.0)
    with pytest.raises(ValueError, match="faces"):
        renderer.render(np.zeros((3, 3)), np.array([[0, 1, 5]]), K)
    with pytest.raises(ValueError, match="outputs"):
        renderer.render(np.zeros((3, 3)), np.array([[0, 1, 2]]), K, outputs=("colour",))
    with pytest.raises(ValueError, match="pinhole"):
        renderer.render(np.zeros((3, 3)), np.array([[0, 1, 2]]), Intrinsics(100, 100, 99.5, 99.5, k1=0.1))


def test_back_face_culling_keeps_outward_faces(renderer: Renderer) -> None:
    K = Intrinsics.for_field_of_view(30.0)
    ccw_towards_camera = np.array([[-50, 50, 800], [50, 50, 800], [0, -50, 800]], float)  # CCW seen from −Z
    f = np.array([[0, 1, 2]])
    front = renderer.render(ccw_towards_camera, f, K, outputs=("tri_id",), cull_back_faces=True)
    back = renderer.render(ccw_towards_camera, f[:, ::-1], K, outputs=("tri_id",), cull_back_faces=True)
    assert front.tri_id is not None and back.tri_id is not None
    assert front.tri_id[100, 100] == 0 and (back.tri_id == -1).all()


def test_update_vertices_moves_an_uploaded_mesh(renderer: Renderer) -> None:
    # Animation re-renders one mesh with new vertex positions each frame.
    K = Intrinsics.for_field_of_view(30.0)
    tri = np.array([[-50, -50, 900], [50, -50, 900], [0, 50, 900]], float)
    mesh = renderer.upload_mesh(tri, np.array([[0, 1, 2]]))
    try:
        renderer.update_vertices(mesh, tri - np.array([0.0, 0.0, 100.0]))
        res = renderer.draw(mesh, K, outputs=("depth",))
        assert res.depth_mm is not None
        assert res.depth_mm[100, 100] == pytest.approx(800.0, abs=1e-3)
        with pytest.raises(ValueError, match="vertices"):
            renderer.update_vertices(mesh, tri[:2])
    finally:
        renderer.free_mesh(mesh)
