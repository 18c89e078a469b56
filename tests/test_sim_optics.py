"""Simulated scanner optics: determinism, exact geometry, dropouts where geometry says, truth."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from pipeline.geometry import T_scanner_from_model, apply, project_points, range_to_points
from simulator.head import HeadModel, build_head, ray_mesh, sample_identity
from simulator.optics import DARK, GRAZING, OCCLUDED_LASER, PRESENT, SCALE_MM, OpticsConfig, laser_pose
from simulator.targets import plane_target
from simulator.world import SimWorld

EXACT = OpticsConfig(noise_sigma_mm=0.0, spikes=False)


@pytest.fixture(scope="module")
def head() -> HeadModel:
    return build_head(sample_identity(21))


@pytest.fixture(scope="module")
def world(head: HeadModel) -> SimWorld:
    w = SimWorld(21, head=head)
    yield w
    w.close()


def _range_px(world: SimWorld, T_s_h: np.ndarray, p_head: np.ndarray, fov: float = 24.0) -> tuple[int, int]:
    u, v = project_points(apply(T_s_h, p_head[None]), world.intrinsics_for(fov))[0]
    return int(round(v)), int(round(u))


def test_same_seed_gives_bit_identical_frames_and_other_seeds_differ(head: HeadModel) -> None:
    a, b = SimWorld(5), SimWorld(5)
    c = SimWorld(6, head=a.head)
    try:
        for angle in (45.0, 0.0):
            for w in (a, b, c):
                w.set_table_angle(angle)
            fa, fb, fc = a.capture({}), b.capture({}), c.capture({})
            assert fa.range_mm.tobytes() == fb.range_mm.tobytes()
            assert fa.rgb.tobytes() == fb.rgb.tobytes()
            assert fa.truth.clicked_landmarks_px == fb.truth.clicked_landmarks_px
            assert fa.range_mm.tobytes() != fc.range_mm.tobytes()
            assert fa.rgb.tobytes() != fc.rgb.tobytes()
        assert a.head is not None and b.head is not None
        assert np.array_equal(a.head.vertices, b.head.vertices)
    finally:
        for w in (a, b, c):
            w.close()


def test_plane_at_known_distance_gives_that_range_everywhere() -> None:
    w = SimWorld(0, scene=plane_target(100.0), optics=EXACT)
    try:
        f = w.capture({"focus_mm": 900.0})
        assert np.isfinite(f.range_mm).all()                # a matte plane filling the view: no dropouts
        assert np.all(f.range_mm == 900.0)                  # exact: 900 is a multiple of 1/64 mm
        # Tilted by the table: depth of each pixel's ray on the known plane, to quantisation.
        w.set_table_angle(30.0)
        f = w.capture({"focus_mm": 900.0})
        T = T_scanner_from_model(30.0, w.axis_point_mm, w.axis_direction)
        n = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
        p0 = apply(T, np.array([[0.0, 0.0, 100.0]]))[0]
        ok = np.isfinite(f.range_mm)
        assert ok.mean() > 0.99
        rays = range_to_points(np.ones((200, 200)), w.intrinsics)
        z = (n @ p0) / (rays @ n)
        assert np.max(np.abs(f.range_mm[ok] - z[ok])) <= SCALE_MM / 2 + 2e-3
    finally:
        w.close()


def test_sphere_fitted_from_one_scan_recovers_its_radius() -> None:
    w = SimWorld(0, target="sphere", sphere_radius_mm=60.0, optics=EXACT)
    try:
        f = w.capture({})
        P = range_to_points(f.range_mm, w.intrinsics)[np.isfinite(f.range_mm)]
        assert len(P) > 2000
        A = np.c_[2 * P, np.ones(len(P))]
        sol = np.linalg.lstsq(A, (P ** 2).sum(axis=1), rcond=None)[0]
        c = sol[:3]
        r = np.sqrt(sol[3] + c @ c)
        assert abs(r - 60.0) < 0.1
        assert np.allclose(c, [0.0, 0.0, 1000.0], atol=0.1)
    finally:
        w.close()


def test_exact_frames_are_true_depth_quantised(head: HeadModel) -> None:
    w = SimWorld(3, head=head, optics=EXACT)
    try:
        f = w.capture({})
        ok = np.isfinite(f.range_mm)
        assert np.max(np.abs(f.range_mm[ok] - f.truth.true_depth_mm[ok])) <= SCALE_MM / 2 + 1e-3
        assert np.all(np.mod(f.range_mm[ok] * 64, 1) == 0)
        assert not f.truth.spike_mask.any()
    finally:
        w.close()


def test_dark_albedo_drops_out_where_the_texture_is_dark(world: SimWorld, head: HeadModel) -> None:
    world.set_table_angle(0.0)
    f = world.capture({})
    t = f.truth
    reason = t.missing_reason
    for name in ("right_pupil", "left_pupil"):
        r, c = _range_px(world, t.T_scanner_from_head, head.landmarks[name])
        assert np.isnan(f.range_mm[r, c]) and reason[r, c] == DARK, name
    lay = head.layout
    hair_point, _ = ray_mesh(np.array([0.0, lay.hairline_y + 30.0, 400.0]), np.array([0.0, 0.0, -1.0]),
                             head.vertices, head.faces)
    r, c = _range_px(world, t.T_scanner_from_head, hair_point)
    assert reason[r - 1:r + 2, c - 1:c + 2].tolist() == [[DARK] * 3] * 3
    for name in ("right_cheekbone", "left_cheekbone", "nose_tip", "glabella"):
        r, c = _range_px(world, t.T_scanner_from_head, head.landmarks[name])
        assert (reason[r - 1:r + 2, c - 1:c + 2] == PRESENT).sum() >= 7, name
    # Less laser power: more dark dropouts (eyebrows, dark skin go first); hair stays missing.
    weak = world.capture({"laser_power_pct": 15.0}).truth.missing_reason
    full = world.capture({"laser_power_pct": 100.0}).truth.missing_reason
    assert (weak == DARK).sum() > 2 * (full == DARK).sum() > 0


def test_hidden_surfaces_produce_no_samples(world: SimWorld, head: HeadModel) -> None:
    # Inside the nostrils, and under the chin where the surface turns away from the scanner:
    # wherever such a vertex projects, the range image holds nothing or a different surface.
    world.set_table_angle(0.0)
    f = world.capture({})
    t = f.truth
    V = head.vertices
    from pipeline.render import vertex_normals

    n = vertex_normals(V, head.faces).astype(float)
    P = apply(t.T_scanner_from_head, V)
    to_cam = -P / np.linalg.norm(P, axis=1, keepdims=True)
    cos_cam = np.einsum("ij,ij->i", n @ t.T_scanner_from_head[:3, :3].T, to_cam)
    cos_max = np.cos(np.radians(world.optics.config.max_incidence_deg))
    # Under the chin the surface turns away from the scanner (grazing or back-facing).
    under_chin = ((V[:, 1] < head.landmarks["menton"][1] + 1) & (V[:, 2] > 25) & (np.abs(V[:, 0]) < 30)
                  & (cos_cam < cos_max))
    for name, sel, max_fraction in (("nostrils", head.extras["nostril_weight"] > 0.7, 0.0),
                                    ("under chin", under_chin, 0.1)):
        assert sel.sum() >= 5, name
        uv = project_points(P[sel], t.K_range)
        r, c = np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)
        z = f.range_mm[r, c]
        sampled = np.isfinite(z) & (np.abs(z - P[sel, 2]) < 0.5)
        # (a grazing vertex right at a silhouette may share its pixel with the surface in front)
        assert sampled.mean() <= max_fraction, name


def test_laser_shadows_match_exact_ray_casting(world: SimWorld, head: HeadModel) -> None:
    world.set_table_angle(45.0)
    f = world.capture({})
    t = f.truth
    K = t.K_range
    P = range_to_points(t.true_depth_mm, K)
    V = apply(t.T_scanner_from_head, head.vertices)
    laser = np.linalg.inv(laser_pose(world.optics.config))[:3, 3]
    shadow = np.argwhere(t.missing_reason == OCCLUDED_LASER)
    lit = np.argwhere(t.missing_reason == PRESENT)
    assert len(shadow) >= 20
    rng = np.random.default_rng(0)

    def blocked(rc: np.ndarray) -> bool:
        p = P[rc[0], rc[1]]
        d = laser - p
        dist = np.linalg.norm(d)
        d /= dist
        try:
            hit, _ = ray_mesh(p + 0.5 * d, d, V, head.faces)
        except ValueError:
            return False
        return bool(np.linalg.norm(hit - p) < dist)

    s_ok = np.mean([blocked(rc) for rc in shadow])
    l_ok = np.mean([not blocked(rc) for rc in lit[rng.choice(len(lit), 40, replace=False)]])
    # The shadow map errs only at the terminator, where the laser ray is tangent to the surface.
    assert s_ok >= 0.75 and l_ok >= 0.95


def test_grazing_and_silhouette_samples_are_missing(world: SimWorld) -> None:
    world.set_table_angle(0.0)
    t = world.capture({}).truth
    assert (t.missing_reason == GRAZING).sum() > 50
    # Every head pixel next to the background is missing (grazing or shadow), never a valid sample.
    bg = np.pad(np.isnan(t.true_depth_mm), 1, constant_values=False)
    edge = ~bg[1:-1, 1:-1] & (bg[:-2, 1:-1] | bg[2:, 1:-1] | bg[1:-1, :-2] | bg[1:-1, 2:])
    assert (t.missing_reason[edge] != PRESENT).mean() > 0.9


def test_spikes_protrude_at_edges_and_are_recorded(world: SimWorld, head: HeadModel) -> None:
    world.set_table_angle(0.0)
    f = world.capture({})
    t = f.truth
    s = t.spike_mask
    assert s.sum() > 20
    assert np.all(np.isfinite(f.range_mm[s]))
    assert np.all(f.range_mm[s] - t.true_depth_mm[s] < -0.8)        # towards the scanner
    for name in ("right_cheekbone", "left_cheekbone"):
        r, c = _range_px(world, t.T_scanner_from_head, head.landmarks[name])
        assert not s[r - 3:r + 4, c - 3:c + 4].any(), name
    # Most spikes sit near the lips, brows, eyes, nostrils or hairline (edges of colour or shape).
    near = np.zeros_like(s)
    for name in ("upper_lip_mid", "lower_lip_mid", "right_brow_inner", "right_brow_outer", "left_brow_inner",
                 "left_brow_outer", "right_pupil", "left_pupil", "subnasale", "right_mouth_corner",
                 "left_mouth_corner"):
        r, c = _range_px(world, t.T_scanner_from_head, head.landmarks[name])
        near[max(r - 8, 0):r + 9, max(c - 8, 0):c + 9] = True
    hair = t.missing_reason == DARK
    hair_edge = cv2.dilate(hair.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert (s & (near | hair_edge)).sum() > 0.6 * s.sum()


def test_noise_sigma_is_as_configured(head: HeadModel) -> None:
    w = SimWorld(4, head=head, optics=OpticsConfig(noise_sigma_mm=0.3, spikes=False))
    try:
        t = w.capture({"focus_mm": 900.0})
        ok = np.isfinite(t.range_mm)
        err = (t.range_mm - t.truth.true_depth_mm)[ok]
        z = t.truth.true_depth_mm[ok]
        # σ(z) = σ0 (z/1 m)² × (1 + defocus²) × signal factor (0.6 … 3): the bulk is near σ0 (z/1 m)².
        ratio = np.std(err) / (0.3 * np.median(z / 1000.0) ** 2)
        assert 0.8 < ratio < 2.0
        assert abs(np.mean(err)) < 0.02
    finally:
        w.close()


def test_rgb_responds_to_exposure_gain_and_focus(world: SimWorld) -> None:
    world.set_table_angle(0.0)
    dim = world.capture({"exposure_ms": 4.0}).rgb.astype(float)
    bright = world.capture({"exposure_ms": 16.0}).rgb.astype(float)
    assert bright.mean() > 1.8 * dim.mean()
    hot = world.capture({"gain_db": 18.0}).rgb
    assert (hot == 255).mean() > 10 * max((world.capture({}).rgb == 255).mean(), 1e-4)
    sharp = world.capture({"focus_mm": 880.0})
    blurred = world.capture({"focus_mm": 1350.0})     # still inside the range window
    lap = [cv2.Laplacian(cv2.cvtColor(c.rgb, cv2.COLOR_RGB2GRAY), cv2.CV_64F)[100:300, 130:270].var()
           for c in (sharp, blurred)]
    assert lap[1] < 0.7 * lap[0]
    err = []
    for c in (sharp, blurred):
        ok = np.isfinite(c.range_mm) & ~c.truth.spike_mask
        err.append(np.std((c.range_mm - c.truth.true_depth_mm)[ok]))
    assert err[1] > 2 * err[0]                   # out of focus: noisier range


def test_landmarks_project_onto_their_rgb_features(head: HeadModel) -> None:
    # Zoom in (10° field) so the pupils are discs of many pixels, then find them in the RGB frame.
    w = SimWorld(8, head=head, landmark_noise_px=2.0)
    try:
        f = w.capture({"fov_deg": 10.0, "focus_mm": 880.0})
        gray = f.rgb.astype(int).sum(axis=2)
        vv, uu = np.mgrid[0:400, 0:400]
        for name in ("right_pupil", "left_pupil"):
            u, v = f.truth.landmarks_px[name]
            near = (gray < 60) & (np.hypot(uu - u, vv - v) < 10)
            assert near.sum() > 20, name
            assert np.hypot(uu[near].mean() - u, vv[near].mean() - v) < 0.5, name
        # The true pixel of every visible landmark shows that landmark's own surface depth.
        lm = f.truth.landmarks_scanner_mm
        assert sum(f.truth.landmark_visible.values()) >= 20
        clicks = np.array([np.subtract(f.truth.clicked_landmarks_px[n], f.truth.landmarks_px[n])
                           for n in f.truth.clicked_landmarks_px])
        assert 1.0 < np.sqrt(np.mean(clicks ** 2)) < 3.5               # operator noise σ = 2 px
        assert set(f.truth.clicked_landmarks_px) == {n for n, v in f.truth.landmark_visible.items() if v}
        assert all(np.isfinite(lm[n]).all() for n in lm)
    finally:
        w.close()


def test_side_view_hides_the_far_side(world: SimWorld) -> None:
    world.set_table_angle(45.0)          # the subject's right cheek faces the scanner
    t = world.capture({}).truth
    assert t.landmark_visible["right_tragus"] and not t.landmark_visible["left_tragus"]
    assert t.landmark_visible["right_eye_outer"] and not t.landmark_visible["left_eye_outer"]


def test_motion_during_scan_and_between_views(head: HeadModel) -> None:
    w = SimWorld(9, head=head, motion_mm=2.0, optics=EXACT)
    try:
        zoom = {"fov_deg": 12.0}        # the head fills the frame, so every sweep band sees it
        still = w.capture(zoom)
        w.inject_scan_motion(6.0)
        moved = w.capture(zoom)
        assert moved.truth.moved_during_scan_mm == 6.0
        first, last = slice(0, 50), slice(150, 200)
        a, b = still.truth.true_depth_mm, moved.truth.true_depth_mm
        assert np.array_equal(np.isnan(a[:, first]), np.isnan(b[:, first]))
        assert np.nanmax(np.abs(a[:, first] - b[:, first])) < 1e-3
        assert not np.array_equal(np.isnan(a[:, last]), np.isnan(b[:, last]))
        # Head motion relative to the table: fixed per angle, different between angles.
        T0, T0b, T45 = w.T_model_from_head(0.0), w.T_model_from_head(0.0), w.T_model_from_head(45.0)
        assert np.array_equal(T0, T0b)
        assert 0.1 < np.linalg.norm(T0[:3, 3] - w.mesh.T_model_from_object[:3, 3]) < 10
        assert not np.allclose(T0, T45)
    finally:
        w.close()


def test_calibration_error_and_settings_checks(head: HeadModel) -> None:
    w = SimWorld(10, head=head, calibration_error=1.0)
    try:
        true, nominal = w.calibration(), w.calibration(nominal=True)
        assert true.source == "simulator" and nominal.source == "nominal"
        assert nominal.axis_point_mm == (0.0, 0.0, 1000.0)
        assert 0.1 < np.linalg.norm(np.subtract(true.axis_point_mm, nominal.axis_point_mm)) < 15
        assert true.range_intrinsics != nominal.range_intrinsics
        f = w.capture({"fov_deg": 20.0})
        assert f.truth.K_range == w.intrinsics_for(20.0)
        with pytest.raises(ValueError, match="unknown scan setting"):
            w.capture({"laser_power": 50})
        with pytest.raises(ValueError, match="outside"):
            w.capture({"focus_mm": 100})
    finally:
        w.close()


def test_table_angle_may_change_while_capturing(world: SimWorld) -> None:
    angles = [float(a) for a in np.linspace(-45, 45, 200)]
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            for a in angles:
                world.set_table_angle(a)

    th = threading.Thread(target=spin)
    th.start()
    try:
        got = [world.capture({}).truth.table_angle_deg for _ in range(3)]
    finally:
        stop.set()
        th.join()
    assert all(a in angles for a in got)


def test_every_visible_landmark_projects_onto_its_marker_in_the_rgb_frame(head: HeadModel) -> None:
    # Paint a black disc in a white patch into the texture at each landmark's own uv (from the
    # triangle it lies on), scan the marked head, and find each disc in the simulated RGB frame.
    tex = head.albedo.copy()
    th, tw = tex.shape[:2]
    yy, xx = np.mgrid[0:th, 0:tw]
    dists = []
    for name, p in head.landmarks.items():
        f = head.faces[head.landmark_faces[name]]
        a, b, c = head.vertices[f]
        m = np.stack([b - a, c - a], axis=1)
        w1, w2 = np.linalg.lstsq(m, p - a, rcond=None)[0]
        uv = (1 - w1 - w2) * head.uv[f[0]] + w1 * head.uv[f[1]] + w2 * head.uv[f[2]]
        dists.append(np.hypot(xx - (uv[0] * tw - 0.5), yy - (uv[1] * th - 0.5)))
    for d in dists:                       # all white patches first, so none covers another's disc
        tex[d < 14] = 255
    for d in dists:
        tex[d < 3.5] = 0
    from simulator.optics import SceneMesh
    from simulator.world import head_scene_mesh

    base = head_scene_mesh(head)
    marked = SceneMesh(base.name, base.vertices, base.faces, base.uv, tex, base.T_model_from_object,
                       landmarks=base.landmarks)
    w = SimWorld(12, scene=marked, landmark_noise_px=0.0)
    try:
        errs: list[float] = []
        vv, uu = np.mgrid[0:400, 0:400]
        # Frontal view: markers on small bumps and pits seen obliquely (tragus, mouth corners at
        # 45°) are skewed by the surface under the disc, which would test the marker, not the
        # projection.
        for angle in (0.0,):
            w.set_table_angle(angle)
            f = w.capture({"fov_deg": 12.0, "focus_mm": 880.0})
            t = f.truth
            gray = f.rgb.astype(int).sum(axis=2)
            for name, (u, v) in t.landmarks_px.items():
                if not t.landmark_visible[name] or not (8 < u < 392 and 8 < v < 392):
                    continue
                # Skip discs crowded by another landmark's disc, and discs on steep or folded surface
                # (depth spread > 8 mm over ±3 range px), whose perspective image is lopsided.
                if min(np.hypot(u - u2, v - v2) for n2, (u2, v2) in t.landmarks_px.items() if n2 != name) < 10:
                    continue
                r, c = int(round((v - 0.5) / 2)), int(round((u - 0.5) / 2))
                win = t.true_depth_mm[r - 3:r + 4, c - 3:c + 4]
                if not np.isfinite(win).all() or np.ptp(win) > 8.0:
                    continue
                disc = (np.hypot(uu - u, vv - v) < 5) & (gray < 150)
                assert disc.sum() >= 4, (angle, name)
                errs.append(float(np.hypot(uu[disc].mean() - u, vv[disc].mean() - v)))
        assert len(errs) >= 10
        assert max(errs) < 0.5
    finally:
        w.close()
