"""Stage 1a: scan + re-scan of one pose (pipeline.recon.rescan) on synthetic grids and simulator scans."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.recon.rescan import RescanConfig, combine_rescan, systematic_difference_mm, with_means

H = W = 200


def _surface() -> np.ndarray:
    """A smooth face-sized bump at about 1000 mm (mm along scanner +Z), missing outside a disc."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    r2 = ((u - 100) ** 2 + (v - 100) ** 2) / 80.0 ** 2
    z = 1000.0 - 60.0 * np.sqrt(np.clip(1 - r2, 0, None))
    z[r2 >= 0.95] = np.nan
    return z


def _pair(seed: int, sigma: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = _surface()
    z1 = truth + sigma * rng.standard_normal(truth.shape)
    z2 = truth + sigma * rng.standard_normal(truth.shape)
    ok = np.isfinite(truth)
    s1 = ok & (rng.random(truth.shape) < 0.01)
    s2 = ok & (rng.random(truth.shape) < 0.01)
    z1[s1] -= rng.uniform(1.0, 4.0, int(s1.sum()))  # spikes: towards the scanner
    z2[s2] -= rng.uniform(1.0, 4.0, int(s2.sum()))
    return truth, z1, z2, s1, s2


def test_spikes_of_the_scan_are_replaced_and_the_rescans_are_not() -> None:
    truth, z1, z2, s1, s2 = _pair(1)
    r = combine_rescan(z1, z2, RescanConfig())
    assert r.figures["used"]
    single = s1 & ~s2
    assert r.replaced[single].all()
    assert not r.replaced[~s1].any(), "a good scan sample was replaced"
    doubles_rescan_deeper = s1 & s2 & (z2 < z1 - r.figures["threshold_mm"])
    assert r.figures["rescan_spikes"] == int((s2 & ~s1).sum()) + int(doubles_rescan_deeper.sum())
    # the re-scan's own spikes leave the scan's sample in place
    only2 = s2 & ~s1
    np.testing.assert_array_equal(r.range_mm[only2], z1[only2])
    # replaced samples hold the re-scan's (good) depth
    np.testing.assert_array_equal(r.range_mm[single], z2[single])


def test_agreeing_samples_have_a_mean_with_lower_noise() -> None:
    truth, z1, z2, s1, s2 = _pair(2)
    r = combine_rescan(z1, z2, RescanConfig())
    good = np.isfinite(truth) & ~s1 & ~s2
    assert np.isfinite(r.mean_mm[good]).all()
    assert np.isnan(r.mean_mm[s1 ^ s2]).all(), "a spike of one scan must not enter a mean"
    before = float(np.std((z1 - truth)[good]))
    after = float(np.std((r.mean_mm - truth)[good]))
    assert after == pytest.approx(before / np.sqrt(2), rel=0.05)
    assert r.figures["difference_sigma_mm"] == pytest.approx(0.1 * np.sqrt(2), rel=0.05)
    np.testing.assert_array_equal(r.range_mm[good], z1[good])  # the spike stage judges the scan itself
    np.testing.assert_array_equal(r.agreed, np.isfinite(r.mean_mm))
    assert np.isnan(combine_rescan(z1, z2, RescanConfig(average=False)).mean_mm).all()


def test_small_spikes_within_the_threshold_are_leaning() -> None:
    """A scan sample 0.6 mm in front of its re-scan's (under the threshold, 4.5 σ_d ≈ 0.64 mm) agrees
    but leans; good pairs lean at the rate of the noise's tail beyond 3.6 σ_d, one in a few thousand."""
    truth, z1, z2, s1, s2 = _pair(7)
    ok = np.isfinite(truth) & ~s1 & ~s2
    small = np.zeros_like(ok)
    small[60:141:8, 60:141:8] = True
    small &= ok
    z1[small] = z2[small] - 0.6
    r = combine_rescan(z1, z2, RescanConfig())
    assert r.figures["threshold_mm"] > 0.6
    assert r.agreed[small].all() and r.leaning[small].all()
    good = ok & ~small
    assert 0 < r.leaning[good].sum() < 0.001 * good.sum()
    assert not (r.leaning & ~r.agreed).any()
    assert r.figures["leaning"] == int(r.leaning.sum())
    assert not combine_rescan(z1, z2, RescanConfig(lean_k_sigma=np.inf)).leaning.any()


def test_the_samples_the_spike_stage_keeps_take_the_mean() -> None:
    from pipeline.geometry import Intrinsics
    from pipeline.recon.rangemesh import RangeMeshConfig, range_to_mesh
    from pipeline.recon.spikes import SpikeConfig, remove_spikes

    truth, z1, z2, s1, s2 = _pair(7)
    K = Intrinsics(fx=470.0, fy=470.0, cx=99.5, cy=99.5)
    r = combine_rescan(z1, z2, RescanConfig())
    mc = RangeMeshConfig()
    judged = remove_spikes(range_to_mesh(r.range_mm, K, mc), mc, SpikeConfig())
    out = with_means(judged, r.mean_mm, mc)
    z_out, z_in = out.mesh.points[..., 2], judged.mesh.points[..., 2]
    kept = np.isfinite(r.mean_mm) & ~judged.removed
    np.testing.assert_allclose(z_out[kept], r.mean_mm[kept], atol=1e-9)
    gone = judged.removed | np.isnan(r.mean_mm)
    np.testing.assert_array_equal(z_out[gone], z_in[gone])
    np.testing.assert_array_equal(out.mesh.noise_mm, judged.mesh.noise_mm)
    assert out.removed is judged.removed
    assert with_means(judged, np.full(z1.shape, np.nan), mc) is judged


def test_only_the_scans_samples_are_kept() -> None:
    truth, z1, z2, _, _ = _pair(3)
    z2[:, :100] = np.nan     # the re-scan saw less: the scan's samples stay as they are
    z1[:, 150:] = np.nan     # the scan saw less: the re-scan adds nothing
    r = combine_rescan(z1, z2, RescanConfig())
    assert r.figures["used"]
    np.testing.assert_array_equal(r.range_mm[:, :100], z1[:, :100])
    assert np.isnan(r.range_mm[:, 150:]).all()


@pytest.mark.parametrize("shift", ["depth", "lateral", "tilt"])
def test_a_subject_who_moved_between_the_scans_is_not_averaged(shift: str) -> None:
    truth, z1, z2, _, _ = _pair(4)
    v, u = np.mgrid[0:H, 0:W].astype(float)
    if shift == "depth":
        z2 = z2 + 0.3
    elif shift == "lateral":
        z2 = np.roll(z2, 1, axis=1)  # one range pixel, about 2 mm at 1000 mm
    else:
        z2 = z2 + 0.004 * (u - 100)  # ±0.4 mm across the face
    r = combine_rescan(z1, z2, RescanConfig())
    assert not r.figures["used"] and "moved" in r.figures["why"]
    assert r.figures["systematic_mm"] > RescanConfig().max_motion_mm
    assert not r.replaced.any()
    np.testing.assert_array_equal(r.range_mm, z1)


def test_a_still_pair_shows_no_systematic_difference() -> None:
    truth, z1, z2, _, _ = _pair(5)
    both = np.isfinite(z1) & np.isfinite(z2) & (np.abs(z2 - z1) < 0.5)
    assert systematic_difference_mm(z2 - z1, z1, both) < 0.02


def test_no_rescan_or_disabled_or_too_little_in_common_keeps_the_scan() -> None:
    truth, z1, z2, _, _ = _pair(6)
    for r, why in ((combine_rescan(z1, None, RescanConfig()), "no re-scan"),
                   (combine_rescan(z1, z2, RescanConfig(enabled=False)), "disabled"),
                   (combine_rescan(z1, np.full_like(z2, np.nan), RescanConfig()), "in common"),
                   (combine_rescan(z1, z2[:100], RescanConfig()), "re-scan is")):
        assert not r.figures["used"] and why in r.figures["why"]
        np.testing.assert_array_equal(r.range_mm, z1)
        assert not r.replaced.any() and not r.agreed.any() and not r.leaning.any()


def test_simulated_scan_pairs_find_the_scans_spikes() -> None:
    """Two simulator scans of one pose: the comparison alone finds most injected spikes (the rest
    are spikes repeated at the same pixel, left to the spike stage) and replaces almost no good sample."""
    from simulator.head import build_head, sample_identity
    from simulator.world import SimWorld

    w = SimWorld(11, head=build_head(sample_identity(11)))
    try:
        spikes = caught = good = good_replaced = 0
        for angle in (45.0, 0.0, -45.0):
            w.set_table_angle(angle)
            a, b = w.capture(), w.capture()
            r = combine_rescan(a.range_mm, b.range_mm, RescanConfig())
            assert r.figures["used"]
            sp, present = a.truth.spike_mask, np.isfinite(a.range_mm)
            spikes += int((sp & present).sum())
            caught += int((sp & r.replaced).sum())
            good += int((~sp & present).sum())
            good_replaced += int((~sp & r.replaced).sum())
    finally:
        w.close()
    assert spikes > 100
    assert caught / spikes > 0.75
    assert good_replaced / good < 0.001
