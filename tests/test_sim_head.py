"""Virtual head: identity variation, landmarks, symmetry, the fine wrinkle, texture registration."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.geometry import Intrinsics, homogeneous, project_points
from pipeline.landmarks import LANDMARKS, MIRROR
from pipeline.render import Renderer
from simulator.head import HeadModel, Identity, build_head, sample_identity, symmetric


@pytest.fixture(scope="module")
def head() -> HeadModel:
    return build_head(sample_identity(11))


@pytest.fixture(scope="module")
def sym_head() -> HeadModel:
    return build_head(symmetric(sample_identity(12).replace(asymmetry_mm=1.5)))


def test_identity_is_seeded_and_varies_plausibly() -> None:
    assert sample_identity(4) == sample_identity(4)
    assert sample_identity(4) != sample_identity(5)
    men = [sample_identity(s, sex="male") for s in range(40)]
    women = [sample_identity(s, sex="female") for s in range(40)]
    assert np.mean([p.face_height for p in men]) > np.mean([p.face_height for p in women]) + 5
    assert np.mean([p.brow_ridge for p in men]) > np.mean([p.brow_ridge for p in women]) + 1.5
    afr = [sample_identity(s, ancestry="african") for s in range(40)]
    eur = [sample_identity(s, ancestry="european") for s in range(40)]
    assert np.mean([p.nose_width for p in afr]) > np.mean([p.nose_width for p in eur]) + 5
    assert np.mean([p.skin_rgb[0] for p in afr]) < np.mean([p.skin_rgb[0] for p in eur]) - 0.2
    old = [sample_identity(s, age=75) for s in range(40)]
    young = [sample_identity(s, age=20) for s in range(40)]
    assert np.mean([p.eye_opening for p in old]) < np.mean([p.eye_opening for p in young]) - 1
    with pytest.raises(ValueError, match="ancestry"):
        sample_identity(1, ancestry="martian")


def test_mesh_is_a_closed_surface_within_the_triangle_budget(head: HeadModel) -> None:
    assert 15_000 < len(head.faces) < 40_000
    m = trimesh.Trimesh(head.vertices, head.faces, process=False)
    m.merge_vertices()                          # the texture seam duplicates one column
    assert m.is_watertight
    assert m.volume > 0                         # outward (counter-clockwise) faces
    assert head.uv.min() >= 0 and head.uv.max() <= 1
    assert head.albedo.shape[2] == 3 and head.albedo.dtype == np.uint8


def test_every_landmark_lies_on_the_mesh_in_anatomical_order(head: HeadModel) -> None:
    lm = head.landmarks
    assert set(lm) == set(LANDMARKS)
    for name, p in lm.items():
        a, b, c = head.vertices[head.faces[head.landmark_faces[name]]]
        n = np.cross(b - a, c - a)
        assert abs(np.dot(p - a, n / np.linalg.norm(n))) < 1e-6, name
    front = [n for n in LANDMARKS if "tragus" not in n]
    assert max(front, key=lambda n: lm[n][2]) == "nose_tip"
    assert lm["menton"][1] == min(p[1] for p in lm.values())
    assert lm["right_eye_outer"][0] < lm["right_eye_inner"][0] < 0 < lm["left_eye_inner"][0] < lm["left_eye_outer"][0]
    assert lm["right_mouth_corner"][0] < 0 < lm["left_mouth_corner"][0]
    assert lm["glabella"][1] > lm["nasion"][1] > lm["nose_tip"][1] > lm["subnasale"][1] \
        > lm["upper_lip_mid"][1] > lm["lower_lip_mid"][1] > lm["chin"][1] > lm["menton"][1]
    assert lm["nasion"][2] < lm["glabella"][2]           # the nasal bridge is a concavity
    assert lm["subnasale"][2] < lm["upper_lip_mid"][2]
    assert abs(lm["right_alar"][0] - lm["left_alar"][0]) == pytest.approx(head.identity.nose_width, abs=3)


def test_added_anthropometric_landmarks_sit_where_their_definitions_put_them(head: HeadModel) -> None:
    lm = head.landmarks
    for nm, sx in (("right", -1.0), ("left", 1.0)):
        def x(name: str, nm: str = nm, sx: float = sx) -> float:
            return float(sx * lm[f"{nm}_{name}"][0])   # distance from the midline on its own side
        # every bilateral landmark lies on its own side of the face
        for name in LANDMARKS:
            if name.startswith(nm + "_"):
                assert sx * lm[name][0] > 2.0, name
        # alar base: subalare below and medial of the alar curvature point, both below alare
        assert lm[f"{nm}_subalare"][1] < lm[f"{nm}_alar_curvature"][1] < lm[f"{nm}_alar"][1]
        assert x("subalare") < x("alar_curvature") <= x("alar") + 1.0
        assert lm["subnasale"][1] - 3 < lm[f"{nm}_subalare"][1] < lm["subnasale"][1] + 3
        # philtral column: beside the midline, just above labrale superius, below subnasale
        assert 3.0 < x("crista_philtri") < 7.0
        assert lm["upper_lip_mid"][1] < lm[f"{nm}_crista_philtri"][1] < lm["subnasale"][1]
        # orbit: orbitale below the pupil, orbitale superius and superciliare above it on the brow
        pupil = lm[f"{nm}_pupil"]
        assert abs(x("orbitale") - sx * pupil[0]) < 1.0 and 8.0 < pupil[1] - lm[f"{nm}_orbitale"][1] < 14.0
        assert lm[f"{nm}_eye_inner"][1] < lm[f"{nm}_orbitale_superius"][1] < lm[f"{nm}_superciliare"][1] \
            < lm["metopion"][1]
        assert x("maxillofrontale") < x("eye_inner") and lm[f"{nm}_maxillofrontale"][1] > lm[f"{nm}_eye_inner"][1]
        assert x("lateral_orbit") > x("eye_outer") and lm[f"{nm}_lateral_orbit"][2] < lm[f"{nm}_eye_outer"][2] + 3
        # forehead: frontal eminence medial of frontotemporale, both above the brows
        assert 15.0 < x("frontal_eminence") < x("frontotemporale") < 70.0
        assert min(lm[f"{nm}_frontal_eminence"][1], lm[f"{nm}_frontotemporale"][1]) > lm[f"{nm}_brow_outer"][1]
        # cheek and jaw: lateral to the mouth corner, from the malar down to the mandible body
        assert lm[f"{nm}_inferior_malar"][1] < lm[f"{nm}_cheekbone"][1]
        for name in ("supra_m2", "occlusal_line", "sub_m2"):
            assert x(name) > x("mouth_corner") + 5.0, name
        assert lm[f"{nm}_supra_m2"][1] > lm[f"{nm}_occlusal_line"][1] > lm[f"{nm}_sub_m2"][1] > lm["menton"][1]
        assert x("zygomatic_arch") > x("cheekbone") and lm[f"{nm}_zygomatic_arch"][2] < lm[f"{nm}_cheekbone"][2]
        # gonion: on the side of the jaw, the widest point of the lower face, behind the face
        assert x("gonion") > max(x("mouth_corner"), x("sub_m2")) + 5.0
        assert lm[f"{nm}_gonion"][2] < lm[f"{nm}_cheekbone"][2] - 20.0
        assert lm["menton"][1] < lm[f"{nm}_gonion"][1] < lm[f"{nm}_mouth_corner"][1]
    # midline: the chin from the labiomental fold down, and the forehead above the glabella
    assert lm["lower_lip_mid"][1] > lm["sublabiale"][1] > lm["chin"][1] > lm["gnathion"][1] > lm["menton"][1]
    li, sl, pg = lm["lower_lip_mid"], lm["sublabiale"], lm["chin"]
    assert sl[2] < li[2] + (pg[2] - li[2]) * (sl[1] - li[1]) / (pg[1] - li[1])   # the fold is a concavity
    assert lm["menton"][2] < lm["gnathion"][2] < lm["chin"][2]
    assert lm["metopion"][1] > lm["supraglabella"][1] > lm["glabella"][1] + 5.0
    assert lm["metopion"][1] > lm["glabella"][1] + 20.0
    assert lm["nasion"][1] > lm["rhinion"][1] > lm["nose_tip"][1]
    assert lm["nasion"][2] < lm["rhinion"][2] < lm["nose_tip"][2]
    assert lm["subnasale"][1] > lm["mid_philtrum"][1] > lm["upper_lip_mid"][1]
    for name in ("metopion", "supraglabella", "rhinion", "mid_philtrum", "sublabiale", "gnathion"):
        assert abs(lm[name][0]) < 1e-6 + 2 * abs(head.layout.asym), name


def test_symmetric_variant_is_an_exact_mirror(sym_head: HeadModel) -> None:
    v = sym_head.vertices
    mirrored = v[sym_head.mirror_index] * np.array([-1.0, 1.0, 1.0])
    assert np.max(np.abs(mirrored - v)) < 1e-9
    # Faces map onto faces (with reversed winding) under the vertex mirror.
    faces = {tuple(sorted(f)) for f in sym_head.faces.tolist()}
    mf = {tuple(sorted(f)) for f in sym_head.mirror_index[sym_head.faces].tolist()}
    assert faces == mf
    for name, other in MIRROR.items():
        a, b = sym_head.landmarks[name], sym_head.landmarks[other]
        assert np.allclose(a * np.array([-1, 1, 1]), b, atol=1e-6), name


def test_asymmetric_identity_is_not_mirror_symmetric() -> None:
    h = build_head(sample_identity(12).replace(asymmetry_mm=1.5))
    d = np.abs(h.vertices[h.mirror_index] * np.array([-1.0, 1.0, 1.0]) - h.vertices).max()
    assert d > 0.5


def test_wrinkle_is_a_fine_groove_of_the_requested_depth() -> None:
    p = sample_identity(13)
    flat = build_head(p)
    wr = build_head(p.replace(wrinkle_depth_mm=0.3))
    d = flat.vertices[:, 2] - wr.vertices[:, 2]
    assert d.max() == pytest.approx(0.3, abs=0.02)
    assert d.min() > -1e-9                              # only inwards
    deep = d > 0.15
    ys = wr.vertices[deep, 1]
    assert ys.max() - ys.min() < 8.0                    # a narrow horizontal band on the forehead
    assert np.all(np.abs(wr.vertices[deep, 1] - wr.layout.wrinkle_y) < 4.0)


def test_texture_pupils_sit_on_the_pupil_landmarks(head: HeadModel) -> None:
    # Render the albedo unlit, zoomed on the eyes, and find the dark pupil discs.
    size = 400
    K = Intrinsics.for_field_of_view(10.0, size)
    T = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 12.0, 600.0]))   # head +Z → camera −Z
    r = Renderer(size, size)
    try:
        res = r.render(head.vertices, head.faces, K, T_cam_from_mesh=T, uv=head.uv, texture=head.albedo,
                       outputs=("albedo",))
    finally:
        r.release()
    assert res.albedo is not None
    dark = res.albedo.astype(int).sum(axis=2) < 30
    for name in ("right_pupil", "left_pupil"):
        p = (T[:3, :3] @ head.landmarks[name]) + T[:3, 3]
        u, v = project_points(p[None], K)[0]
        vv, uu = np.mgrid[0:size, 0:size]
        near = dark & (np.hypot(uu - u, vv - v) < 12)
        assert near.sum() > 40, name
        assert np.hypot(uu[near].mean() - u, vv[near].mean() - v) < 0.5, name


def test_identity_replace_keeps_type() -> None:
    p = Identity().replace(nose_length=55.0)
    assert isinstance(p, Identity) and p.nose_length == 55.0
