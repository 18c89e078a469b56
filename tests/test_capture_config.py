"""Station configuration file: defaults, round trip, and errors that name the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from station.config import ConfigError, StationConfig, config_from_dict, load_config


def test_empty_config_is_the_default_three_view_plan() -> None:
    cfg = config_from_dict({})
    assert [(v.name, v.angle_deg) for v in cfg.views] == [("right45", 45.0), ("front", 0.0), ("left45", -45.0)]
    assert cfg == StationConfig()


def test_round_trip_and_relative_calibration_path(tmp_path: Path) -> None:
    d = StationConfig().to_dict()
    d["views"] = [{"name": "front", "angle_deg": 0}, {"name": "r30", "angle_deg": 30}]
    d["calibration_file"] = "calib.json"
    d["gates"]["max_motion_mm"] = 2.0
    d["scan_settings"] = {"focus_mm": 1200}
    p = tmp_path / "station.json"
    p.write_text(json.dumps(d))
    cfg = load_config(p)
    assert [v.name for v in cfg.views] == ["front", "r30"]
    assert cfg.calibration_file == str(tmp_path / "calib.json")
    assert cfg.gates.max_motion_mm == 2.0
    assert cfg.scan_settings["focus_mm"] == 1200.0 and cfg.scan_settings["laser_power_pct"] == 60.0


@pytest.mark.parametrize(("doc", "message"), [
    ({"views": [{"name": "front", "angle_deg": "zero"}]}, r"views\[0\]\.angle_deg must be a number"),
    ({"views": [{"name": "front", "angle_deg": 0}, {"name": "front", "angle_deg": 10}]}, "used twice"),
    ({"views": [{"name": "a b", "angle_deg": 0}]}, r"views\[0\]\.name"),
    ({"views": [{"name": "x", "angle_deg": 400}]}, "between -180 and 180"),
    ({"scan_settings": {"focus_mm": 100}}, r"scan_settings\.focus_mm must be between 600 and 2500"),
    ({"scan_settings": {"zoom": 2}}, "unknown setting 'zoom'"),
    ({"gates": {"max_noise": 1}}, "unknown gate threshold 'max_noise'"),
    ({"gates": {"standoff_min_mm": 2000}}, "standoff_min_mm must be below"),
    ({"max_retakes": -1}, "max_retakes must be a whole number"),
    ({"max_retakes": True}, "max_retakes must be a whole number"),
    ({"scaner_uri": "usb://1209:FACE"}, "unknown field 'scaner_uri'"),
    ({"motion_rescan": "yes"}, "motion_rescan must be true or false"),
])
def test_errors_name_the_field(doc: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_dict(doc)


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"views": [}')
    with pytest.raises(ConfigError, match="not valid JSON.*line 1"):
        load_config(bad)


def test_view_subset() -> None:
    cfg = StationConfig().with_views(["left45", "front"])
    assert [v.name for v in cfg.views] == ["front", "left45"]  # plan order kept
    with pytest.raises(ConfigError, match="unknown view 'back'"):
        StationConfig().with_views(["back"])


@pytest.mark.parametrize(("argv", "message"), [
    (["capture", "--resume", "x", "--views", "front"], "--views applies to a new session"),
    (["capture", "--out", "x", "--time-scale", "5"], "need --simulate"),
    (["capture", "--out", "x", "--views", "back"], "unknown view 'back'"),
    (["capture", "--out", "x", "--max-retakes", "-1"], "--max-retakes must be 0 or more"),
])
def test_capture_argument_errors(argv: list[str], message: str, capsys: pytest.CaptureFixture[str],
                                 tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from station.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err
