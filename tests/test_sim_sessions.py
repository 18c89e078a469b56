"""Simulated sessions on disk (session format v1) with their ground truth, and the preview gallery."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pipeline.errors import SessionFormatError
from pipeline.geometry import apply, project_points
from pipeline.session_format import SessionWriter, read_session
from simulator.gallery import colorize_range, write_gallery
from simulator.sessions import TRUTH_KIND, SessionTruth, load_truth, write_simulated_session
from simulator.world import HEAD_IN_MODEL_MM
from station.cmd_capture import run_capture
from station.config import StationConfig
from station.progress import OperatorUI

SESSION_OPTIONS: dict[str, Any] = {"seed": 31, "landmark_noise_px": 0.0, "calibration_error": 1.0,
                                   "nominal_calibration": True, "motion_mm": 1.0}


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SessionTruth]:
    root = tmp_path_factory.mktemp("sim") / "session"
    truth = write_simulated_session(root, **SESSION_OPTIONS)
    return root, truth


def test_session_is_complete_and_valid(session: tuple[Path, SessionTruth]) -> None:
    root, truth = session
    s = read_session(root, verify=True)
    assert s.manifest["state"] == "complete"
    views = s.accepted_views()
    assert [v.name for v in views] == ["right45", "front", "left45"]
    assert [v.planned_angle_deg for v in views] == [45.0, 0.0, -45.0]
    assert s.calibration.source == "nominal"
    assert s.calibration.axis_point_mm == (0.0, 0.0, 1000.0)
    assert s.attachments(TRUTH_KIND) == ["truth/simulator-truth.npz"]
    for v in views:
        assert v.landmark_source == "simulated"
        assert len(v.landmarks) >= 15
        r = s.load_range_mm(v)
        vt = truth.views[v.id]
        assert vt.true_depth_mm is not None and vt.missing_reason is not None and vt.spike_mask is not None
        ok = np.isfinite(r)
        assert 0.1 < ok.mean() < 0.6
        assert np.array_equal(ok, np.isfinite(vt.true_depth_mm) & (vt.missing_reason == 0))
        # The stored range is the simulated one: noise-level agreement with the truth off the spikes.
        err = np.abs(r - vt.true_depth_mm)[ok & ~vt.spike_mask]
        assert np.median(err) < 0.2
        # With zero click noise the landmarks are the true projections of the 3-D landmarks.
        for name, (u, vv) in v.landmarks.items():
            p = apply(vt.T_scanner_from_head, truth.landmarks_head[name][None])
            assert np.allclose(project_points(p, vt.K_range.rgb())[0], (u, vv), atol=1e-6), name


def test_truth_round_trips(session: tuple[Path, SessionTruth]) -> None:
    root, truth = session
    loaded = load_truth(root)
    assert loaded.seed == 31
    assert np.array_equal(loaded.vertices_head, truth.vertices_head)
    assert np.array_equal(loaded.faces, truth.faces)
    assert np.array_equal(loaded.albedo, truth.albedo)
    assert set(loaded.landmarks_head) == set(truth.landmarks_head)
    for vid, v in truth.views.items():
        lv = loaded.views[vid]
        assert np.array_equal(lv.T_scanner_from_head, v.T_scanner_from_head)
        assert lv.spike_mask is not None and v.spike_mask is not None
        assert np.array_equal(lv.spike_mask, v.spike_mask)
        assert lv.K_range == v.K_range
        assert lv.clicked_landmarks_px == v.clicked_landmarks_px
    # Head motion between views: the per-view placement differs from the nominal one.
    assert not np.allclose(truth.views["front-1"].T_model_from_head, truth.T_model_from_head)
    assert np.allclose(loaded.vertices_model, apply(truth.T_model_from_head, truth.vertices_head))


def test_rescans_are_stored_and_leave_the_primary_scans_as_without_them(
        session: tuple[Path, SessionTruth], tmp_path: Path) -> None:
    root, truth = session
    plain_truth = write_simulated_session(tmp_path / "plain", **SESSION_OPTIONS, rescan=False)
    s, plain = read_session(root), read_session(tmp_path / "plain")
    loaded, plain_loaded = load_truth(s), load_truth(plain)
    assert [v.id for v in plain.views] == [v.id for v in s.views]
    for v in s.views:
        pv, vt = plain.view(v.id), truth.views[v.id]
        # rescan=False: no re-scan, and no re-scan spikes in the truth (like a truth file from before re-scans)
        assert pv.rescan_file is None and plain.load_rescan_mm(pv) is None
        assert plain_truth.views[v.id].rescan_spike_mask is None and plain_loaded.views[v.id].rescan_spike_mask is None
        # the primary scans come from their own random stream: the same bytes with or without re-scans
        for rel in (v.range_file, v.rgb_file):
            assert s.path(rel).read_bytes() == plain.path(rel).read_bytes(), rel
        assert vt.spike_mask is not None and np.array_equal(vt.spike_mask, plain_truth.views[v.id].spike_mask)
        assert v.rescan_file == f"views/{v.id}/rescan.png"
        assert (v.rescan_scale_mm, v.rescan_offset_mm) == (v.range_scale_mm, v.range_offset_mm)
        r, again = s.load_range_mm(v), s.load_rescan_mm(v)
        assert again is not None
        seen = np.isfinite(r)
        assert np.array_equal(seen, np.isfinite(again))  # the same pose: the same samples are seen
        d = np.abs(again - r)
        assert (d[seen] > 0).mean() > 0.5  # independent noise…
        assert np.median(d[seen]) < 0.3 and (d[seen] < 1.0).mean() > 0.9  # …of the same surface
        spikes = vt.rescan_spike_mask
        assert spikes is not None and spikes.any() and not np.array_equal(spikes, vt.spike_mask)
        lv = loaded.views[v.id].rescan_spike_mask
        assert lv is not None and np.array_equal(lv, spikes)
        # a difference beyond the noise is a spike of one scan or the other
        assert (seen & (d > 1.0) & ~(spikes | vt.spike_mask)).sum() <= 0.002 * seen.sum()


def test_existing_session_is_not_overwritten_and_truthless_session_is_refused(
        session: tuple[Path, SessionTruth], tmp_path: Path) -> None:
    root, _ = session
    with pytest.raises(SessionFormatError, match="already holds a session"):
        write_simulated_session(root, seed=1)
    plain = tmp_path / "plain"
    cal = read_session(root).calibration
    with SessionWriter.create(plain, "x", {"scanner": "s", "turntable": "t"}, cal, "0"):
        pass
    with pytest.raises(SessionFormatError, match="simulator-truth"):
        load_truth(plain)


@pytest.mark.usefixtures("sim_head_cache")
def test_load_truth_reads_the_json_truth_of_station_capture_simulate(tmp_path: Path) -> None:
    """``station capture --simulate`` writes one compact JSON truth per attempt; load_truth rebuilds the
    subject from the seed in the simulator calibration, and its landmarks project onto the recorded
    true landmark pixels through each view's true pose."""
    cfg = dataclasses.replace(StationConfig(settle_s=0.0, scanner_timeout_s=5.0),
                              views=StationConfig().views[1:])  # front and left45: two views keep it quick
    out = tmp_path / "cap"
    res = run_capture(cfg, out, simulate=True, sim_options={"seed": 4, "time_scale": 50.0},
                      ui=OperatorUI(interactive=False, out=io.StringIO()))
    assert res.complete
    s = read_session(out)
    files = s.attachments(TRUTH_KIND)
    assert files and all(f.endswith(".json") for f in files)
    truth = load_truth(out)
    assert truth.seed == 4
    assert sorted(truth.views) == sorted(v.id for v in s.accepted_views())
    for v in s.accepted_views():
        vt = truth.views[v.id]
        doc = json.loads(s.path(f"truth/{v.id}.json").read_text())
        assert np.array_equal(vt.T_scanner_from_head, np.array(doc["T_scanner_from_head"]))
        assert vt.table_angle_deg == pytest.approx(v.measured_angle_deg, abs=0.05)
        assert vt.spike_mask is None and vt.true_depth_mm is None and vt.rescan_spike_mask is None  # not in the JSON
        # the rebuilt subject is the captured one: its 3-D landmarks land on the true projections
        names = sorted(vt.landmarks_px)
        P = apply(vt.T_scanner_from_head, np.array([truth.landmarks_head[n] for n in names]))
        assert np.allclose(project_points(P, vt.K_range.rgb()), [vt.landmarks_px[n] for n in names], atol=1e-3)
        # the placement on the table: the nominal one (no motion between views was asked for)
        assert np.allclose(vt.T_model_from_head[:3, 3], HEAD_IN_MODEL_MM, atol=1e-6)
        assert set(v.landmarks) == set(vt.clicked_landmarks_px)
    assert truth.vertices_head.shape[1] == 3 and len(truth.faces) > 1000
    with pytest.raises(SessionFormatError, match="seed 5 gives"):
        load_truth(out, seed=5)


def test_gallery_writes_range_and_rgb_previews(tmp_path: Path) -> None:
    paths = write_gallery(tmp_path, seeds=(2,), views=(("front", 0.0), ("left45", -45.0)))
    names = sorted(p.name for p in paths)
    assert names == ["gallery.png", "seed2-front-range.png", "seed2-front-rgb.png",
                     "seed2-left45-range.png", "seed2-left45-rgb.png"]
    sheet = cv2.imread(str(tmp_path / "gallery.png"))
    assert sheet.shape == (400, 4 * 400, 3)
    rng = cv2.imread(str(tmp_path / "seed2-front-range.png"))
    assert rng.shape == (400, 400, 3)
    assert (rng.sum(axis=2) == 0).mean() > 0.3          # background and dropouts are black
    assert (rng.sum(axis=2) > 0).mean() > 0.1


def test_colorize_range_marks_missing_black() -> None:
    r = np.full((200, 200), np.nan, np.float32)
    r[50:150, 50:150] = np.linspace(800, 900, 100)[None, :]
    img = colorize_range(r)
    assert img.shape == (400, 400, 3)
    assert img[0, 0].tolist() == [0, 0, 0]
    assert img[200, 110].tolist() != img[200, 290].tolist()     # near and far differ in colour
