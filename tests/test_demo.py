"""`station demo`, the README's main job, runs capture → reconstruction → animation into one folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.face_model import load_face_model
from pipeline.session_format import read_session
from station.cli import main
from station.cmd_demo import run_demo


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_runs_every_stage_into_one_folder(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    summary = run_demo(out, seed=0, time_scale=20.0, expressions=("happiness",))
    session = read_session(out / "session")
    assert session.manifest["state"] == "complete"
    assert [v.name for v in session.accepted_views()] == ["right45", "front", "left45"]
    model = load_face_model(out / "model")
    assert len(model.vertices) == summary["reconstruction"]["vertices"] > 1000
    assert {"nose_tip", "right_mouth_corner", "left_mouth_corner"} <= set(model.landmarks)
    for rel in ("model/face.glb", "model/report.md", "animation/face_animated.glb",
                "animation/expression_happiness.png"):
        assert (out / rel).is_file(), rel
    written = json.loads((out / "summary.json").read_text())
    assert written["animation"]["expressions"]["happiness"]["max_displacement_mm"] > 2.0
    assert set(written["times_s"]) == {"capture", "reconstruction", "animation", "total"}


def test_demo_refuses_a_folder_that_is_not_an_earlier_demo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "precious.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    assert "is not an earlier demo folder" in capsys.readouterr().err
    assert (tmp_path / "precious.txt").read_text() == "keep me"
