"""Bad input to `station reprocess`: each case gives a one-line message naming the view and the
problem, exit code 2, no traceback, and nothing written that looks like a finished result."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import Intrinsics, homogeneous
from pipeline.recon.errors import LandmarkError, RegistrationError
from pipeline.recon.rangemesh import RangeMeshConfig, range_to_mesh
from pipeline.recon.register import RegistrationConfig, icp_joint, register_landmarks
from pipeline.session_format import SessionWriter, read_session
from simulator.sessions import write_simulated_session
from station.cli import main

OUTPUT_FILES = ("report.json", "face.obj", "face.glb", "face.ply", "landmarks.json", "report.md")


@pytest.fixture(scope="module")
def base_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("recon-errors") / "session"
    write_simulated_session(root, seed=5, spikes=False)
    return root


@pytest.fixture
def session(base_session: Path, tmp_path: Path) -> Path:
    root = tmp_path / "session"
    shutil.copytree(base_session, root)
    return root


def _reprocess(session: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> str:
    rc = main(["reprocess", str(session), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.count("\n") == 1, err
    for name in OUTPUT_FILES:
        assert not (out / name).exists(), f"{name} written by a failed run"
    assert not list(out.glob(".partial-*")) if out.exists() else True
    return err


def _view_id(root: Path, name: str) -> str:
    return next(v.id for v in read_session(root).accepted_views() if v.name == name)


def _set_landmarks(root: Path, name: str, pts: dict[str, tuple[float, float]]) -> None:
    w = SessionWriter.open(root)
    try:
        w.set_landmarks(_view_id(root, name), pts, source="operator")
    finally:
        w.close()


def test_missing_view(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "two-views"
    write_simulated_session(root, seed=5, spikes=False, views=(("right45", 45.0), ("front", 0.0)))
    err = _reprocess(root, tmp_path / "out", capsys)
    assert "view left45" in err and "no accepted left45 view" in err


def test_the_command_exits_at_once_with_its_output_complete(session: Path, tmp_path: Path) -> None:
    """``python -m station reprocess`` skips the interpreter's teardown (``exit_at_once``): what it
    printed and wrote is all there, on success and on bad input."""
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout to a pipe is then buffered
    ok = subprocess.run([sys.executable, "-m", "station", "reprocess", str(session), "--out", str(out), "--json"],
                        capture_output=True, text=True, env=env)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["vertices"] > 1000
    for name in OUTPUT_FILES:
        assert (out / name).is_file(), name
    assert json.loads((out / "report.json").read_text())["times_s"]["total"] > 0
    # the reader of its stdout gone before it prints (`station reprocess … | head -0`): no traceback
    p = subprocess.Popen([sys.executable, "-m", "station", "reprocess", str(session), "--out", str(out), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()
    err = p.stderr.read()
    assert p.wait() == 0 and "Traceback" not in err and "BrokenPipe" not in err, err
    (session / read_session(session).view(_view_id(session, "left45")).range_file).write_bytes(b"not a PNG")
    bad = subprocess.run([sys.executable, "-m", "station", "reprocess", str(session), "--out", str(tmp_path / "o2")],
                         capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.count("\n") == 1 and "left45" in bad.stderr and "Traceback" not in bad.stderr


def test_corrupt_view_file(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    vid = _view_id(session, "left45")
    rec = read_session(session).view(vid)
    (session / rec.range_file).write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    err = _reprocess(session, tmp_path / "out", capsys)
    assert vid in err


def test_too_few_landmarks(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lm = read_session(session).view(_view_id(session, "right45")).landmarks
    _set_landmarks(session, "right45", dict(list(lm.items())[:2]))
    err = _reprocess(session, tmp_path / "out", capsys)
    assert "view right45" in err and "2 landmark(s)" in err


def test_landmark_outside_image(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lm = dict(read_session(session).view(_view_id(session, "front")).landmarks)
    lm["nose_tip"] = (455.0, 120.0)
    _set_landmarks(session, "front", lm)
    err = _reprocess(session, tmp_path / "out", capsys)
    assert "front-1" in err and "nose_tip" in err and "outside" in err


def test_collinear_landmarks(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = read_session(session)
    front = s.view(_view_id(session, "front")).landmarks
    side = s.view(_view_id(session, "right45")).landmarks
    # three landmarks the side view measures well, placed on one short vertical line over the
    # forehead in the front view
    names = ["right_eye_outer", "right_cheekbone", "right_mouth_corner"]
    u0, v0 = front["glabella"]
    _set_landmarks(session, "front", {n: (u0, v0 - 20.0 + 10.0 * i) for i, n in enumerate(names)})
    _set_landmarks(session, "right45", {n: side[n] for n in names})
    err = _reprocess(session, tmp_path / "out", capsys)
    assert "collinear" in err and "view right45" in err


def test_registration_not_converging(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lm = read_session(session).view(_view_id(session, "left45")).landmarks
    names = sorted(lm)
    # every click given to another landmark's name: no rigid motion fits
    _set_landmarks(session, "left45", {n: lm[names[(i + len(names) // 2) % len(names)]] for i, n in enumerate(names)})
    err = _reprocess(session, tmp_path / "out", capsys)
    assert "view left45" in err and "did not converge" in err


def test_bad_config_file(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"merge": {"spacing": 0.5}}))
    rc = main(["reprocess", str(session), "--out", str(tmp_path / "out"), "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown parameter merge.spacing" in err


def test_unknown_landmark_loss(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"registration": {"landmark_loss": "bisquare"}}))
    rc = main(["reprocess", str(session), "--out", str(tmp_path / "out"), "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2 and "registration.landmark_loss must be" in err and "'bisquare'" in err
    assert "Traceback" not in err and err.count("\n") == 1, err


def _plane_view(offset_mm: float) -> tuple[np.ndarray, Intrinsics]:
    K = Intrinsics.for_field_of_view(17.0)
    z = np.full((200, 200), 900.0)
    v, u = np.mgrid[0:200, 0:200]
    z += 8.0 * np.exp(-((u - 100.0) ** 2 + (v - 100.0) ** 2) / 400.0)
    return z, K


def test_views_that_do_not_overlap() -> None:
    z, K = _plane_view(0.0)
    cfg = RangeMeshConfig()
    meshes = {"front": range_to_mesh(z, K, cfg), "left45": range_to_mesh(z, K, cfg)}
    T = {"front": np.eye(4), "left45": homogeneous(np.eye(3), np.array([400.0, 0.0, 0.0]))}
    with pytest.raises(RegistrationError, match="view left45: only 0 overlapping samples"):
        icp_joint(meshes, T, K, RegistrationConfig())


def test_landmark_on_missing_range_is_not_used() -> None:
    z, K = _plane_view(0.0)
    z[90:110, 90:110] = np.nan
    m = range_to_mesh(z, K, RangeMeshConfig())
    lms = {"front": {"a": (201.0, 201.0), "b": (50.0, 50.0), "c": (300.0, 60.0)},
           "left45": {"a": (201.0, 201.0), "b": (50.0, 50.0), "c": (300.0, 60.0)}}
    msg = r"view left45: only 2 usable landmark\(s\).*no reliable range data under a"
    with pytest.raises(LandmarkError, match=msg):
        register_landmarks({"front": m, "left45": m}, lms, {"front": np.eye(4), "left45": np.eye(4)},
                           RegistrationConfig())
