"""End-to-end capture sessions: real drivers against the pyusb-backend scanner emulator (or TCP)
and the pty GRBL emulator, a simulated subject, non-interactive and interactive operators."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.session_format import read_session
from station.capture import CaptureStopped
from station.cmd_capture import run_capture
from station.config import StationConfig
from station.errors import StationError
from station.progress import OperatorUI

FAST = {"time_scale": 50.0}
REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("sim_head_cache")


def fast_config(**kw: object) -> StationConfig:
    return dataclasses.replace(StationConfig(settle_s=0.0, scanner_timeout_s=5.0), **kw)  # type: ignore[arg-type]


def quiet() -> OperatorUI:
    return OperatorUI(interactive=False, out=io.StringIO())


@pytest.mark.slow
def test_full_session_over_the_pyusb_backend(tmp_path: Path) -> None:
    out = tmp_path / "s"
    ui = quiet()
    res = run_capture(fast_config(), out, simulate=True, sim_options=FAST, ui=ui)
    assert res.complete and res.accepted == {"right45": "right45-1", "front": "front-1", "left45": "left45-1"}

    s = read_session(out, verify=True)  # every checksum verified
    assert s.manifest["state"] == "complete"
    assert s.manifest["devices"]["scanner"].startswith("FACESCAN,VIVID-E1,VV000001,")
    assert s.manifest["devices"]["turntable"].startswith("Grbl 1.1h")
    assert s.calibration.source == "simulator" and s.calibration.id
    views = s.accepted_views()
    assert [v.name for v in views] == ["right45", "front", "left45"]
    for v, planned in zip(views, (45.0, 0.0, -45.0), strict=True):
        assert v.planned_angle_deg == planned
        assert abs(v.measured_angle_deg - planned) <= 0.05
        assert v.quality["passed"] is True and set(v.quality["gates"]) >= {
            "valid_fraction", "largest_hole", "depth_noise", "motion", "standoff", "focus", "exposure"}
        assert v.scan_settings["focus_mm"] == 1000.0
        rng = s.load_range_mm(v)
        assert np.isfinite(rng).mean() > 0.1 and 850 < np.nanmedian(rng) < 1000
        # The motion re-scan is kept with the view: the same surface, within the noise.
        again = s.load_rescan_mm(v)
        assert v.rescan_file == f"views/{v.id}/rescan.png" and again is not None and again.shape == rng.shape
        both = np.isfinite(rng) & np.isfinite(again)
        assert both.mean() > 0.1 and np.median(np.abs(again - rng)[both]) < 0.3
        # Simulated operator clicks are stored, and agree with the frame's truth within the click noise.
        assert v.landmark_source == "simulated" and len(v.landmarks) >= 10
        truth = json.loads(s.path(f"truth/{v.id}.json").read_text())
        for name, (u, vv) in v.landmarks.items():
            tu, tv = truth["landmarks_px"][name]
            assert np.hypot(u - tu, vv - tv) < 6.0
        png = cv2.imread(str(s.path(f"previews/{v.id}.png")))
        assert png.shape == (400, 800, 3)
    log = (out / "capture.log").read_text()
    assert all(f"{vid} written: accepted" in log for vid in res.accepted.values())
    text = ui.console.file.getvalue()  # type: ignore[attr-defined]
    assert "Tell the subject:" in text and "Session complete" in text
    assert text.count("→ previews/") == 3  # one summary line per view


@pytest.mark.slow
def test_motion_during_a_scan_gives_an_automatic_retake(tmp_path: Path) -> None:
    out = tmp_path / "s"
    ui = quiet()
    res = run_capture(fast_config(views=(StationConfig().views[1],)), out, simulate=True,
                      sim_options={"scan_motion": {0: 4.0}, **FAST}, ui=ui)
    assert res.complete and res.rejected == ["front-1"] and res.accepted == {"front": "front-2"}
    s = read_session(out)
    first = s.view("front-1")
    assert first.status == "rejected" and first.reason.startswith("the subject moved")
    assert all(s.load_rescan_mm(v) is not None for v in s.views)  # a rejected attempt keeps its re-scan too
    moved = first.quality["gates"]["motion"]["value"]
    assert 1.5 < moved < 4.5  # the subject moved 4 mm during the sweep; the face saw most of it
    assert s.view("front-2").quality["gates"]["motion"]["value"] < 0.5
    assert "retaking it" in ui.console.file.getvalue()  # type: ignore[attr-defined]


@pytest.mark.slow
def test_session_over_tcp(tmp_path: Path) -> None:
    cfg = fast_config(views=(StationConfig().views[1],), motion_rescan=False)
    res = run_capture(cfg, tmp_path / "s", simulate=True, sim_options={"transport": "tcp", **FAST}, ui=quiet())
    assert res.complete
    s = read_session(tmp_path / "s")
    assert [v.id for v in s.accepted_views()] == ["front-1"]
    assert "motion" not in s.view("front-1").quality["gates"]  # no re-scan asked for
    assert s.view("front-1").rescan_file is None and s.load_rescan_mm(s.view("front-1")) is None


@pytest.mark.slow
def test_interactive_operator_retakes_and_stops(tmp_path: Path) -> None:
    # right45: Enter, accept; front: Enter, "r" (retake), Enter, accept; then "q" before left45.
    answers = io.StringIO("\na\n\nr\n\n\nq\n")
    ui = OperatorUI(interactive=True, out=io.StringIO(), inp=answers)
    out = tmp_path / "s"
    with pytest.raises(CaptureStopped, match="stopped by the operator before left45.*--resume"):
        run_capture(fast_config(), out, simulate=True, sim_options=FAST, ui=ui)
    s = read_session(out)
    assert [(v.id, v.status) for v in s.views] == [("right45-1", "accepted"), ("front-1", "retaken"),
                                                    ("front-2", "accepted")]
    assert s.view("front-1").reason == "the operator asked for a retake"
    assert s.manifest["state"] == "capturing"
    # Resume takes only the missing view.
    res = run_capture(fast_config(), out, simulate=True, resume=True, sim_options=FAST, ui=quiet())
    assert res.complete and res.accepted["left45"] == "left45-1"
    assert read_session(out).manifest["state"] == "complete"
    # Resuming a complete session opens no device and changes nothing.
    ui2 = quiet()
    assert run_capture(fast_config(), out, simulate=True, resume=True, sim_options=FAST, ui=ui2).complete
    assert "nothing to capture" in ui2.console.file.getvalue()  # type: ignore[attr-defined]


@pytest.mark.slow
def test_failing_gates_leave_the_view_missing_and_resume_takes_it(tmp_path: Path) -> None:
    out = tmp_path / "s"
    cfg = fast_config(max_retakes=0)
    res = run_capture(cfg, out, simulate=True, sim_options={"scan_motion": {2: 4.0}, **FAST}, ui=quiet())
    assert not res.complete and res.missing == ["front"] and "moved" in res.failed_gates["front"]
    before = read_session(out)
    kept = {v.id: (before.file_sha256(v.range_file), before.file_sha256(v.rgb_file))
            for v in before.accepted_views()}
    assert set(kept) == {"right45-1", "left45-1"}
    res2 = run_capture(cfg, out, simulate=True, resume=True, sim_options=FAST, ui=quiet())
    assert res2.complete and res2.accepted["front"] == "front-2"
    after = read_session(out, verify=True)
    for vid, sums in kept.items():
        v = after.view(vid)
        assert (after.file_sha256(v.range_file), after.file_sha256(v.rgb_file)) == sums
    assert [v.id for v in after.accepted_views()] == ["right45-1", "left45-1", "front-2"]


def test_refuses_to_overwrite_or_resume_nothing(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(StationError, match="holds no session to resume.*--out"):
        run_capture(fast_config(), tmp_path / "empty", simulate=True, resume=True, sim_options=FAST, ui=quiet())


@pytest.mark.slow
def test_cli_non_interactive_run(tmp_path: Path) -> None:
    cfg = tmp_path / "station.json"
    cfg.write_text(json.dumps({"settle_s": 0.0, "views": [{"name": "front", "angle_deg": 0}],
                               "subject_id": "volunteer-7"}))
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "station", "capture", "--simulate", "--non-interactive", "--config", str(cfg),
           "--time-scale", "50"]
    p = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, env=env, timeout=90)
    assert p.returncode == 0, p.stderr
    assert "front-1" in p.stdout and "Session complete" in p.stdout
    assert read_session(out).manifest["subject_id"] == "volunteer-7"
    again = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, env=env, timeout=90)
    assert again.returncode == 2 and "already holds a session" in again.stderr
    assert "Traceback" not in again.stderr
