"""Spike tests on analytic surfaces: the crease line away from edges, the registered image's
reflectance edges as the place where spikes can be (beside depth edges and away from them), the
free-space test's fallback surface where the other view has too few samples for its ICP quadric,
the put-back of removals another view confirms as surface, and the recheck that finds the rest of
a run of spikes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.geometry import apply, homogeneous, rot_y
from pipeline.recon.freespace import FreeSpaceConfig, free_space_violations, remove_free_space_spikes, target_quadrics
from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, range_to_mesh
from pipeline.recon.register import RegistrationConfig, prepare_icp_view
from pipeline.recon.spikes import SpikeConfig, edge_samples, recheck_beside, reflectance_contrast, remove_spikes
from tests.test_recon_stages import K, sphere_depth


def test_crease_line_away_from_edges_needs_a_wide_margin() -> None:
    """Away from any edge the crease line flags a sample only by ``crease_interior_mm``: a 2 mm spike
    at the bottom of a V-shaped groove (across it no grid line is straight, along it one is) is
    found; good samples on a fine one-pixel ridge (0.8 mm proud, the scale of a wrinkle: across it
    the grid line is straight and the sample 0.8 mm in front of it) are not. The 5×5 test is
    switched off (k_sigma = inf) to see the crease test alone."""
    z = sphere_depth()
    rng = np.random.default_rng(11)
    zn = z + rng.normal(0, 0.1, z.shape)
    zn[70:130, 99:102] += [0.75, 1.5, 0.75]  # a groove, 1.5 mm deep at column 100
    zn[70:130, 115] -= 0.8  # a ridge one column wide, 0.8 mm high
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[[80, 95, 120], 100] = True
    zn[spikes] -= 2.0
    assert not edge_samples(zn, SpikeConfig().edge_jump_mm)[70:130, 95:120].any()
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    crease_only = SpikeConfig(k_sigma=np.inf)
    plain = remove_spikes(mesh, RangeMeshConfig(), dataclasses.replace(crease_only, crease_interior_mm=np.inf))
    assert not plain.removed.any()
    r = remove_spikes(mesh, RangeMeshConfig(), crease_only)
    assert r.removed[spikes].all()
    assert not r.removed[~spikes].any()  # the ridge and the groove's sides stay
    # refilled onto the groove's line, back at the groove's depth
    assert np.abs(r.mesh.points[..., 2][spikes] - (z[spikes] + 1.5)).max() < 0.4


def test_a_sample_the_rescan_confirms_needs_a_spikes_margin() -> None:
    """One-pixel bumps 0.5 mm proud (fine relief, over the 5×5 test's 0.4 mm) are flagged in a single
    scan but stay where the re-scan confirms them; 1.2 mm spikes repeated in the re-scan at a like
    offset (confirmed too) are still removed."""
    z = sphere_depth()
    rng = np.random.default_rng(12)
    zn = z + rng.normal(0, 0.03, z.shape)
    bumps = np.zeros(z.shape, dtype=bool)
    spikes = np.zeros(z.shape, dtype=bool)
    bumps[60:141:10, 85] = True
    spikes[60:141:10, 115] = True
    zn[bumps] -= 0.5
    zn[spikes] -= 1.2
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    single = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig())
    assert single.removed[bumps].all() and single.removed[spikes].all()
    confirmed = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), confirmed=np.isfinite(zn))
    assert not confirmed.removed[bumps].any()
    assert confirmed.removed[spikes].all()
    assert not confirmed.removed[~spikes].any()


def test_a_sample_leaning_on_its_rescan_needs_less_margin() -> None:
    """0.45 mm spikes that the re-scan agrees with (within its threshold, so held to ``confirmed_mm``)
    stay, but are removed where the re-scan says the scan leans forward: in front of the 5×5 fit by
    ``leaning_mm`` is then enough. Nothing else is removed."""
    z = sphere_depth()
    rng = np.random.default_rng(13)
    zn = z + rng.normal(0, 0.03, z.shape)
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[60:141:10, 85] = spikes[60:141:10, 115] = True
    zn[spikes] -= 0.45
    leaning = np.zeros(z.shape, dtype=bool)
    leaning[:, 80:90] = True  # the spikes of column 85 lean; those of column 115 do not
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    confirmed = np.isfinite(zn)
    assert not remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), confirmed=confirmed).removed.any()
    r = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), confirmed=confirmed, leaning=leaning)
    np.testing.assert_array_equal(r.removed, spikes & leaning)
    assert np.abs(r.mesh.points[..., 2] - z)[spikes & leaning].max() < 0.15


def two_views_with_a_strip() -> tuple[dict[str, RangeMesh], dict[str, np.ndarray], np.ndarray, np.ndarray,
                                       np.ndarray]:
    """A sphere seen from the front and from 30° to the side; the side view has lost everything in
    a rectangle but a strip two rows high (as between a nostril and the nose side), so no sample
    there has the 12 neighbours of an ICP quadric. Returns meshes, poses (model_from_scanner), the
    true front depth, the front mask whose surface the side view sees only through the strip, and
    the side view's strip."""
    rng = np.random.default_rng(4)
    z = sphere_depth()
    poses: dict[str, np.ndarray] = {}
    zs: dict[str, np.ndarray] = {}
    strip = np.zeros(z.shape, dtype=bool)
    for name, ang in (("front", 0.0), ("right45", 30.0)):
        zn = z + rng.normal(0, 0.1, z.shape)
        if name == "right45":
            zn[90:130, 80:120] = np.nan
            zn[110:112, 80:120] = (z + rng.normal(0, 0.1, z.shape))[110:112, 80:120]
            strip[110:112, 82:118] = True
        zs[name] = zn
        T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
            rot_y(ang), np.zeros(3))
        poses[name] = np.linalg.inv(T_s_m)
    # front samples whose true point projects between the strip's samples in the side view
    v, u = np.mgrid[0:200, 0:200].astype(float)
    pts = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], -1).reshape(-1, 3)
    pb = apply(np.linalg.inv(poses["right45"]) @ poses["front"], pts)
    with np.errstate(invalid="ignore"):
        ub = pb[:, 0] / pb[:, 2] * K.fx + K.cx
        vb = pb[:, 1] / pb[:, 2] * K.fy + K.cy
    through = (np.nan_to_num(vb) > 110.05) & (np.nan_to_num(vb) < 110.95) & (np.nan_to_num(ub) > 86) \
        & (np.nan_to_num(ub) < 114)
    meshes = {name: range_to_mesh(zn, K, RangeMeshConfig()) for name, zn in zs.items()}
    return meshes, poses, z, through.reshape(z.shape), strip


def test_free_space_falls_back_to_a_sparse_fit_of_the_other_view() -> None:
    """Where the other view's samples are too few for its ICP quadric, the robust fit from fewer
    neighbours is its surface: a front spike seen only through the side view's strip is flagged
    with the fallback and not without, and no good sample there is."""
    meshes, poses, z, through, strip = two_views_with_a_strip()
    side = prepare_icp_view(meshes["right45"], RegistrationConfig())
    assert side.quadric is not None
    assert not np.isfinite(side.quadric[..., 0][strip]).any()  # no ICP quadric anywhere on the strip
    q, fallback = target_quadrics(side, 7)
    assert q is not None and np.isfinite(q[..., 0][strip]).all() and fallback[strip].all()
    # the fallback fits lie on the sphere (their constant term is the sample's fitted depth)
    assert np.abs(q[..., 0][strip] - z[strip]).max() < 0.3
    keep = np.isfinite(side.quadric[..., 0])
    assert np.array_equal(q[keep], side.quadric[keep])
    # spikes on the front samples seen through the strip
    assert through.sum() >= 20
    spikes = through.copy()
    spikes[np.nonzero(through)[0][::2], np.nonzero(through)[1][::2]] = False  # every other one stays good
    zf = meshes["front"].points[..., 2].copy()
    zf[spikes] -= 2.0
    meshes["front"] = range_to_mesh(zf, K, RangeMeshConfig())
    cfg = FreeSpaceConfig(edges_only=False)
    with_fb = free_space_violations(meshes, poses, K, cfg)["front"]
    without = free_space_violations(meshes, poses, K, FreeSpaceConfig(edges_only=False, fallback_support=0))["front"]
    assert not without[through].any()
    assert with_fb[spikes].mean() >= 0.9
    assert not with_fb[through & ~spikes].any()


def test_reflectance_contrast_is_relative_and_registered() -> None:
    """The red channel's edge strength per range pixel, relative to the view's red level: zero on
    uniform skin, the same at half the exposure, and on the range pixels beside an edge."""
    valid = np.ones((200, 200), dtype=bool)
    rgb = np.full((400, 400, 3), 160, dtype=np.uint8)
    assert not reflectance_contrast(rgb, valid).any()
    rgb[:, 300:, 0] = 40  # red drops from range column 150 on (the median red stays 160)
    c = reflectance_contrast(rgb, valid)
    assert np.allclose(c[1:-1, 149:151], 120 / 160) and not c[1:-1, :148].any() and not c[1:-1, 152:].any()
    half = (rgb // 2).astype(np.uint8)
    assert np.allclose(reflectance_contrast(half, valid), c, atol=0.01)
    with pytest.raises(ValueError, match="registered"):
        reflectance_contrast(rgb[:399], valid)


def test_marginal_verdicts_need_the_median_where_the_image_has_no_edge() -> None:
    """Spikes come at reflectance edges. Where the registered image has none, a sample only just
    in front of its 5×5 surface (good samples on a fine one-pixel ridge, noise) is a spike only if
    it is also in front of its 3×3 median: fewer false alarms, the same spikes found; beside an
    edge in the image the verdict stays as without the image."""
    z = sphere_depth()
    rng = np.random.default_rng(1)
    zn = z + rng.normal(0, 0.1, z.shape)
    ridge = np.zeros(z.shape, dtype=bool)
    ridge[70:130, 100] = True
    zn[ridge] -= 0.5
    spikes = (rng.random(z.shape) < 0.01) & np.isfinite(z)
    spikes[:, 95:106] = False
    zn[spikes] -= rng.uniform(1.0, 4.0, spikes.sum())
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    blind = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig())
    flat = np.full((400, 400, 3), 150, dtype=np.uint8)
    seen = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), flat)
    assert np.array_equal((seen.removed | seen.excluded)[spikes], (blind.removed | blind.excluded)[spikes])
    assert ((seen.removed | seen.excluded) & spikes).sum() >= 0.98 * spikes.sum()
    assert seen.removed[~spikes].sum() < blind.removed[~spikes].sum()
    assert not (seen.removed & ~blind.removed).any()
    edge = flat.copy()
    edge[:, 200:, 0] = 40  # a reflectance edge along the ridge
    at_edge = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), edge)
    assert np.array_equal(at_edge.removed[ridge], blind.removed[ridge])


def test_weaker_verdicts_count_at_an_image_edge_beside_a_depth_edge() -> None:
    """Beside a depth edge that is also a reflectance edge (a fifth of such samples are spikes), a
    sample in front of its 5×5 surface by less than one threshold is a spike when its 3×3 median and
    its straightest grid line agree; with no edge in the image it is not, and no good sample is."""
    z = sphere_depth()
    rng = np.random.default_rng(2)
    zn = z + rng.normal(0, 0.01, z.shape)
    zn[80:100, 80:120] = np.nan  # a hole (a nostril, the mouth)
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[100, 84:117:4] = True  # on its lower border
    zn[spikes] -= 0.34  # 0.85 of the 0.4 mm threshold
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    flat = np.full((400, 400, 3), 150, dtype=np.uint8)
    dark = flat.copy()
    dark[160:200, 160:240] = 30  # the hole is dark in the image
    blind = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig())
    plain = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), flat)
    seen = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), dark)
    assert not blind.removed[spikes].any() and not plain.removed[spikes].any()
    assert seen.removed[spikes].all()
    assert not (seen.removed & ~blind.removed & ~spikes).any()


def test_grid_line_verdict_counts_at_a_smaller_margin_at_an_image_edge_away_from_depth_edges() -> None:
    """Away from depth edges, at a reflectance edge (a lip border along a groove), a sample in front
    of the straight grid line along the groove by 0.8 mm (under ``crease_interior_mm``) and of its
    5×5 surface by less than one threshold (0.4 mm) is a spike when its 3×3 median leans the same
    way; with no edge in the image, or the rule off, it is not, and no good sample is removed."""
    z = sphere_depth()
    rng = np.random.default_rng(3)
    zn = z + rng.normal(0, 0.01, z.shape)
    zn[60:140, 99:102] += [0.6, 1.2, 0.6]  # a V-shaped groove, 1.2 mm deep at column 100
    spikes = np.zeros(z.shape, dtype=bool)
    spikes[[80, 95, 110, 125], 100] = True
    zn[spikes] -= 0.8  # 0.8 mm in front of the line along the groove, 0.39 mm in front of the 5×5 fit
    assert not edge_samples(zn, SpikeConfig().edge_jump_mm)[60:140, 95:106].any()
    mesh = range_to_mesh(zn, K, RangeMeshConfig())
    flat = np.full((400, 400, 3), 150, dtype=np.uint8)
    border = flat.copy()
    border[:, 200:, 0] = 60  # the image's red drops at the groove
    plain = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), flat)
    seen = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(), border)
    assert not plain.removed.any()
    assert seen.removed[spikes].all()
    assert not (seen.removed & ~spikes).any()
    off = remove_spikes(mesh, RangeMeshConfig(), SpikeConfig(interior_contrast=np.inf), border)
    assert not off.removed[spikes].any()


def _two_sphere_views(rng: np.random.Generator) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A sphere (r 90 mm at 1000 mm) seen by a front view and one turned 30° about Y: true depth,
    noisy depths (σ 0.1 mm) and poses (model from scanner)."""
    z = sphere_depth()
    zn, poses = {}, {}
    for name, ang in (("front", 0.0), ("right45", 30.0)):
        zn[name] = z + rng.normal(0, 0.1, z.shape)
        T_s_m = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1000.0])) @ homogeneous(
            rot_y(ang), np.zeros(3))
        poses[name] = np.linalg.inv(T_s_m)
    return z, zn, poses


def test_removals_another_view_sees_on_its_surface_are_put_back() -> None:
    """The spike stage's false alarms (good samples it removed) that the other view measured as
    surface are put back as measured; its true removals (1.5-4 mm spikes) are not, and neither are
    false alarms where no other view sees the surface (the front view's far-left rim)."""
    rng = np.random.default_rng(8)
    z, zn, poses = _two_sphere_views(rng)
    # the middle of the front view's disc (r ≈ 60 px), which the other view sees within 55° of head-on
    v, u = np.mgrid[0:200, 0:200]
    inner = np.isfinite(z) & (np.abs(u - 100) < 25) & (np.abs(v - 100) < 25)
    pick = rng.random(z.shape)
    false_alarm = inner & (pick < 0.02)
    spikes = inner & (pick > 0.98)
    rim = np.isfinite(z) & (u < 30) & np.isfinite(np.roll(z, 6, axis=1)) & (pick < 0.05)
    measured = zn["front"].copy()
    measured[spikes] -= rng.uniform(1.5, 4.0, spikes.sum())
    raw = {"front": range_to_mesh(measured, K, RangeMeshConfig()), "right45": range_to_mesh(zn["right45"], K,
                                                                                           RangeMeshConfig())}
    # the spike stage's output: every removal refilled onto the surface
    meshes = {"front": range_to_mesh(zn["front"], K, RangeMeshConfig()), "right45": raw["right45"]}
    removed = {"front": false_alarm | spikes | rim, "right45": np.zeros(z.shape, dtype=bool)}
    cfg = FreeSpaceConfig(recheck_factor=0.0)
    r = remove_free_space_spikes(meshes, poses, K, RangeMeshConfig(), cfg, None, raw, removed)
    back = r.restored["front"]
    # the band (2σ behind to 1σ in front) holds 82 % of the noise's normal distribution
    assert back[false_alarm].mean() > 0.7
    assert not back[spikes].any() and not back[rim].any()
    assert not back[~removed["front"]].any() and not r.restored["right45"].any()
    assert np.array_equal(r.meshes["front"].points[back], raw["front"].points[back])
    # without the measured views nothing is put back
    plain = remove_free_space_spikes(meshes, poses, K, RangeMeshConfig(), cfg)
    assert not plain.restored["front"].any()


def test_recheck_finds_the_rest_of_a_run_of_spikes() -> None:
    """A run of spikes along a row hides itself in the fits that judge it: once one of them is
    removed, its neighbours are refitted without it and the others in front by more than the
    factor's thresholds are flagged; no good neighbour is."""
    rng = np.random.default_rng(4)
    z = sphere_depth() + rng.normal(0, 0.1, (200, 200))
    run = np.zeros(z.shape, dtype=bool)
    run[100, 98:103] = True
    z[run] -= np.array([1.6, 1.8, 1.5, 1.7, 1.9])
    removed = np.zeros(z.shape, dtype=bool)
    removed[100, 100] = True
    noise = np.full(z.shape, 0.1)
    found = recheck_beside(z, removed, noise, np.isfinite(z), SpikeConfig(), 2.0)
    assert found[run & ~removed].all()
    assert not found[~run].any()
    assert not recheck_beside(z, np.zeros_like(removed), noise, np.isfinite(z), SpikeConfig(), 2.0).any()
