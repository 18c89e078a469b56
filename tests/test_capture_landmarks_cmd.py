"""``station landmarks``: templates per view, accepting operator files (validated), proposals."""

from __future__ import annotations

import dataclasses
import io
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.landmarks import LANDMARKS
from pipeline.session_format import read_session
from station.cli import main
from station.cmd_capture import run_capture
from station.config import StationConfig
from station.progress import OperatorUI
from station.sim_rig import CACHE_ENV


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    old = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.getbasetemp() / "sim-cache")
    out = tmp_path_factory.mktemp("lm") / "s"
    cfg = dataclasses.replace(StationConfig(settle_s=0.0), views=(StationConfig().views[1],))
    assert run_capture(cfg, out, simulate=True, sim_options={"time_scale": 50.0},
                       ui=OperatorUI(False, out=io.StringIO())).complete
    yield out
    if old is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = old


@pytest.mark.slow
def test_template_accept_and_propose(session_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tdir = tmp_path / "t"
    assert main(["landmarks", str(session_dir), "--templates", str(tdir)]) == 0
    doc = json.loads((tdir / "front-1.json").read_text())
    assert doc["view_id"] == "front-1" and set(doc["landmarks"]) == set(LANDMARKS)
    assert doc["image_size"] == [400, 400] and Path(doc["image"]).is_file()

    # The operator corrects two points, marks one as not visible, and leaves the rest.
    doc["landmarks"]["nose_tip"] = [201.0, 197.5]
    doc["landmarks"]["chin"] = [200.0, 252.0]
    doc["landmarks"]["menton"] = None
    (tdir / "front-1.json").write_text(json.dumps(doc))
    assert main(["landmarks", str(session_dir), "--accept", str(tdir)]) == 0
    v = read_session(session_dir, verify=True).view("front-1")
    assert v.landmark_source == "operator"
    assert v.landmarks["nose_tip"] == (201.0, 197.5) and "menton" not in v.landmarks

    # Proposals never overwrite operator landmarks unless forced.
    assert main(["landmarks", str(session_dir), "--propose"]) == 0
    assert read_session(session_dir).view("front-1").landmark_source == "operator"
    assert main(["landmarks", str(session_dir), "--propose", "--force"]) == 0
    v = read_session(session_dir).view("front-1")
    assert v.landmark_source == "proposed" and "nose_tip" in v.landmarks and "right_pupil" in v.landmarks
    assert "stored" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize(("edit", "message"), [
    ({"landmarks": {"nose_tipp": [1, 2]}}, "unknown landmark 'nose_tipp'"),
    ({"landmarks": {"nose_tip": [400.0, 10]}}, "outside the 400x400 image"),
    ({"landmarks": {"nose_tip": "here"}}, "must be [u, v]"),
    ({"view_id": "back-1"}, "no view 'back-1'"),
    ({"session_id": "other"}, "written for session other"),
])
def test_bad_landmark_files_are_refused(session_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        edit: dict, message: str) -> None:
    doc = {"view_id": "front-1", "landmarks": {"nose_tip": [200.0, 200.0]}, **edit}
    f = tmp_path / "lm.json"
    f.write_text(json.dumps(doc))
    assert main(["landmarks", str(session_dir), "--accept", str(f)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
