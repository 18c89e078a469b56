"""The commands that are real from day one: --version, session validate, doctor."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from station import __version__
from station.cli import main
from tests.session_fixtures import make_session

SAMPLE = Path(__file__).resolve().parent / "data" / "sample-session"


def station(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "station", *args], capture_output=True, text=True)


def test_version() -> None:
    r = station("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"station {__version__}"


def test_validate_sample_session_human(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["session", "validate", str(SAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "valid session" in out and "all checksums match" in out


def test_validate_json_reports_every_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_session(tmp_path / "s")
    (root / "views/front-1/rgb.png").unlink()
    (root / "views/left45-1/range.png").write_bytes(b"x")
    assert main(["session", "validate", str(root), "--json"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["valid"] is False
    assert any("views/front-1/rgb.png is missing" in e for e in result["errors"])
    assert any("views/left45-1/range.png is 1 bytes" in e for e in result["errors"])


def test_bad_session_gives_message_not_traceback(tmp_path: Path) -> None:
    r = station("session", "validate", str(tmp_path / "nowhere"))
    assert r.returncode == 1
    assert "not a session directory" in r.stdout and "Traceback" not in r.stdout + r.stderr


def test_doctor_json_reports_each_check(tmp_path: Path) -> None:
    r = station("doctor", "--json", "--sessions", str(tmp_path))
    report = json.loads(r.stdout)
    names = [c["name"] for c in report["checks"]]
    assert names == ["packages", "libusb", "scanner (USB)", "serial ports", "headless OpenGL (EGL)",
                     "reconstruction kernels", "disk"]
    egl = report["checks"][4]
    assert egl["ok"], egl  # CI renders headless, so EGL must open here
    assert "llvmpipe" in egl["detail"] or "OpenGL" in egl["detail"]
    assert report["checks"][5]["detail"].startswith("built ahead of time"), report["checks"][5]  # .ci/setup built them
    assert all(c["ok"] or c["fix"] for c in report["checks"]), "every failure needs a fix line"
    assert r.returncode == (0 if report["ok"] else 1)


def test_doctor_lists_a_matching_scanner_through_a_pyusb_backend() -> None:
    from drivers.environment import matching_usb_devices
    from simulator.scanner_device import ScannerDevice
    from simulator.usb_backend import EmulatedUsbBackend
    from tests.scanner_scenes import SphereWallScene

    found = matching_usb_devices(EmulatedUsbBackend(ScannerDevice(SphereWallScene(), serial="VV123456")))
    assert len(found) == 1 and "serial VV123456" in found[0]
