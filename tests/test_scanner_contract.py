"""One contract for every scanner: the pyusb-backend emulator (whole and 4 kB USBTMC
transfers), the TCP emulator, and real hardware with ``--hardware-scanner URI``.

The contract only uses what any compliant device must do (docs/scanner-protocol.md); the
emulator-only tests at the end also check the decoded frames against the scene's geometry.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers import scanner_protocol as sp
from drivers.errors import DeviceReportedError
from drivers.scanner import InvalidArgument, Scanner, ScanSettings
from pipeline.geometry import range_to_points
from simulator.scanner_device import ScannerDevice
from tests.scanner_scenes import TRANSPORTS, SphereWallScene, emulated_scanner

CASES = [*TRANSPORTS, "tcp-process", "hardware"]


@pytest.fixture(scope="module")
def tcp_process_uri() -> Iterator[str]:
    """`python -m simulator.tcp_server` as its own process, looking at SimWorld's sphere target."""
    pytest.importorskip("simulator.world")
    proc = subprocess.Popen([sys.executable, "-m", "simulator.tcp_server", "--port", "0", "--scan-time", "0",
                             "--target", "sphere"], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("scanner listening on tcp://"), line
        yield line.split()[-1]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()


@pytest.fixture(params=CASES)
def scanner(request: pytest.FixtureRequest) -> Iterator[Scanner]:
    if request.param in ("hardware", "tcp-process"):
        uri = request.getfixturevalue("hardware_scanner" if request.param == "hardware" else "tcp_process_uri")
        with Scanner.open(uri, timeout_s=5.0) as sc:
            sc.reset()
            yield sc
        return
    with emulated_scanner(request.param, ScannerDevice(SphereWallScene(), serial="VV000042")) as sc:
        yield sc


def test_identify(scanner: Scanner) -> None:
    ident = scanner.identify()
    assert ident.manufacturer and ident.model and ident.serial
    assert scanner.identify() == ident


def test_configure_reads_back_every_setting(scanner: Scanner) -> None:
    wanted = {"laser_power_pct": 75.5, "focus_mm": 1100.0, "fov_deg": 20.0, "exposure_ms": 4.25, "gain_db": 6.0}
    got = scanner.configure(**wanted)
    assert got == ScanSettings.from_mapping(wanted)
    assert scanner.settings() == got
    assert scanner.errors() == []


def test_configure_rejects_out_of_range_before_sending(scanner: Scanner) -> None:
    before = scanner.settings()
    for name, (lo, hi) in sp.SETTING_LIMITS.items():
        with pytest.raises(InvalidArgument, match=name):
            scanner.configure(**{name: hi + 1.0})
        with pytest.raises(InvalidArgument):
            scanner.configure(**{name: lo - 1.0})
    with pytest.raises(InvalidArgument, match="unknown"):
        scanner.configure(zoom=2.0)
    assert scanner.settings() == before


def test_device_reports_errors_with_queue_text(scanner: Scanner) -> None:
    scanner.write_text("SENS:FOC 99999")
    scanner.write_text("NO:SUCH:COMMAND")
    codes = [e.code for e in scanner.errors()]
    assert codes == [-222, -113]
    assert scanner.errors() == []


def test_scan_returns_validated_frames(scanner: Scanner) -> None:
    settings = scanner.configure(focus_mm=1000.0, fov_deg=24.0)
    first = scanner.scan()
    second = scanner.scan()
    r, c = first.range, first.rgb
    assert r.counts.dtype == np.uint16 and r.counts.shape == (200, 200)
    assert c.pixels.dtype == np.uint8 and c.pixels.shape == (400, 400, 3)
    assert r.sequence == c.sequence and second.range.sequence == r.sequence + 1
    assert r.settings == settings == c.settings
    assert r.complete_us >= r.trigger_us and second.range.trigger_us > r.trigger_us
    mm = r.mm()
    assert mm.dtype == np.float32
    assert np.array_equal(np.isnan(mm), r.counts == r.missing_value)
    valid = mm[~np.isnan(mm)]
    assert valid.size and valid.min() > r.offset_mm and valid.max() < r.offset_mm + 65536 * r.scale_mm
    assert scanner.errors() == []


def test_reset_restores_defaults(scanner: Scanner) -> None:
    scanner.configure(gain_db=12.0)
    scanner.reset()
    assert scanner.settings() == ScanSettings.from_mapping(sp.DEFAULT_SETTINGS)


# ---- emulator only: the frames are the scene, bit for bit ---------------------------------------

@pytest.mark.parametrize("transport", TRANSPORTS)
def test_frames_match_scene_geometry(transport: str) -> None:
    scene = SphereWallScene()
    with emulated_scanner(transport, ScannerDevice(scene)) as sc:
        settings = sc.configure(focus_mm=1000.0, fov_deg=30.0, laser_power_pct=80.0)
        result = sc.scan()
    truth = scene.capture(settings.as_dict())
    mm = result.range.mm()
    assert np.array_equal(np.isnan(mm), np.isnan(truth.range_mm))
    assert np.array_equal(mm[~np.isnan(mm)], truth.range_mm[~np.isnan(truth.range_mm)])
    assert np.array_equal(result.rgb.pixels, truth.rgb)
    # back-projected sphere pixels lie on the sphere (within the 1/64 mm quantisation)
    pts = range_to_points(mm, scene.intrinsics(settings.as_dict()))
    on_sphere = np.abs(np.linalg.norm(pts - scene.center, axis=-1) - scene.radius) < 0.05
    assert 2000 < on_sphere.sum() < 40000
    assert mm[100, 100] == pytest.approx(880.0, abs=0.02)  # sphere front along the optical axis


def test_laser_off_gives_all_missing() -> None:
    with emulated_scanner("usb", ScannerDevice(SphereWallScene())) as sc:
        sc.configure(laser_power_pct=0.0)
        assert not sc.scan().range.valid.any()


def test_fetch_before_any_scan_is_a_device_error() -> None:
    with emulated_scanner("tcp", ScannerDevice(SphereWallScene())) as sc:
        sc.write_text("FETC:RANG?")
        errors = sc.errors()
        assert [e.code for e in errors] == [-230] and "INIT:SCAN" in errors[0].message


def test_refused_setting_raises_with_error_queue_text() -> None:
    with emulated_scanner("usb", ScannerDevice(SphereWallScene(), scan_time_s=2.0)) as sc:
        sc.write_text("INIT:SCAN")  # settings are locked while the laser sweeps
        with pytest.raises(DeviceReportedError, match=r'-221,"Settings conflict; settings cannot change'):
            sc.configure(gain_db=3.0)


class Recording:
    """A FrameSource that passes captures through and keeps the last one to compare with."""

    def __init__(self, source: Any) -> None:
        self.source = source
        self.last: Any = None

    def capture(self, settings: Mapping[str, float]) -> Any:
        self.last = self.source.capture(settings)
        return self.last


@pytest.fixture(scope="module")
def sim_world() -> Iterator[Any]:
    world_module = pytest.importorskip("simulator.world")
    world = world_module.SimWorld(seed=3, target="sphere")
    yield world
    world.close()


@pytest.mark.parametrize("transport", ["usb", "tcp"])
def test_simworld_frames_arrive_bit_exact(sim_world: Any, transport: str) -> None:
    """The simulated optics (simulator.world.SimWorld) as the emulator's FrameSource."""
    source = Recording(sim_world)
    with emulated_scanner(transport, ScannerDevice(source), timeout_s=5.0) as sc:
        settings = sc.configure(focus_mm=1000.0, fov_deg=24.0)
        result = sc.scan(timeout_s=60.0)
    sent = source.last
    assert sent is not None and sent.truth.settings == settings.as_dict()
    mm = result.range.mm()
    assert result.range.valid.sum() > 500
    assert np.array_equal(np.isnan(mm), np.isnan(sent.range_mm))
    assert np.array_equal(mm[~np.isnan(mm)], sent.range_mm[~np.isnan(sent.range_mm)])
    assert np.array_equal(result.rgb.pixels, sent.rgb)


@pytest.mark.parametrize("uri", ["usb://1209", "usb://1209:FACE/", "serial:///dev/ttyUSB0", "tcp://host:99999", ""])
def test_bad_uri_is_refused(uri: str) -> None:
    with pytest.raises(InvalidArgument, match="URI|port"):
        Scanner.open(uri)
