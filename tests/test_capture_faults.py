"""Device faults of the device layer injected during capture sessions.

Each fault is armed in the emulators (simulator.scanner_device.Faults, simulator.grbl_emulator.Faults,
unplugging the USB device or the serial port) at a chosen moment of a real session. Each one is
either recovered — the session completes — or ends with a clear message and an intact session
that ``resume`` then completes.
"""

from __future__ import annotations

import dataclasses
import io
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from pipeline.session_format import MANIFEST, read_session
from simulator.grbl_emulator import Faults as GrblFaults
from simulator.scanner_device import Faults as ScannerFaults
from station.capture import CaptureResult, CaptureSession
from station.config import StationConfig
from station.errors import StationError
from station.progress import OperatorUI
from station.sim_rig import SimRig, start_rig

FAST = 50.0


pytestmark = pytest.mark.usefixtures("sim_head_cache")


def config(**kw: Any) -> StationConfig:
    return dataclasses.replace(StationConfig(settle_s=0.0, scanner_timeout_s=1.5), **kw)


def session(rig: SimRig, out: Path, cfg: StationConfig | None = None,
            resume: bool = False) -> tuple[CaptureResult, str]:
    cfg = cfg or config()
    ui = OperatorUI(interactive=False, out=io.StringIO())
    res = CaptureSession(cfg, out, rig.openers(cfg), ui, rig.calibration(), resume=resume).run()
    return res, ui.console.file.getvalue()  # type: ignore[attr-defined]


def failing_session(rig: SimRig, out: Path, cfg: StationConfig | None = None,
                    sleep: Callable[[float], None] = time.sleep) -> tuple[str, str]:
    cfg = cfg or config()
    ui = OperatorUI(interactive=False, out=io.StringIO())
    with pytest.raises(StationError) as info:
        CaptureSession(cfg, out, rig.openers(cfg), ui, rig.calibration(), sleep=sleep).run()
    return str(info.value), ui.console.file.getvalue()  # type: ignore[attr-defined]


def resume_completes(out: Path, before: dict[str, str]) -> None:
    """The interrupted session is intact, and a resume with fresh devices completes it."""
    s = read_session(out, verify=True)
    assert {v.name: v.id for v in s.accepted_views()} == before
    with start_rig(time_scale=FAST) as rig:
        res, _ = session(rig, out, resume=True)
    assert res.complete
    after = read_session(out, verify=True)
    assert all(after.view(vid).status == "accepted" for vid in before.values())
    assert after.manifest["state"] == "complete"


def arm_at(schedule: dict[int, Callable[[], None]]) -> Callable[[int], None]:
    def hook(index: int) -> None:
        if index in schedule:
            schedule[index]()
    return hook


@pytest.mark.slow
def test_transient_scanner_faults_are_recovered(tmp_path: Path) -> None:
    """USB short/dropped transfers, stalls, a lost reply, a corrupt CRC and a busy scanner, one per scan."""
    faults = ScannerFaults()
    fired: list[str] = []

    def arm(name: str, value: Any = 1) -> Callable[[], None]:
        def go() -> None:
            fired.append(name)
            if name == "busy":
                faults.busy_for(0.3)
            else:
                setattr(faults, name, value)
        return go

    schedule = {0: arm("short_transfer"), 1: arm("stall_in"), 2: arm("corrupt_crc"), 3: arm("drop_transfer"),
                4: arm("no_reply"), 5: arm("stall_out")}
    with start_rig(time_scale=FAST, scanner_faults=faults, on_capture=arm_at(schedule)) as rig:
        faults.busy_for(0.3)  # busy (internal recalibration) while the session starts
        res, text = session(rig, tmp_path / "s")
    assert res.complete, text
    assert fired == ["short_transfer", "stall_in", "corrupt_crc", "drop_transfer", "no_reply", "stall_out"]
    assert (faults.short_transfer, faults.stall_in, faults.corrupt_crc, faults.drop_transfer, faults.no_reply,
            faults.stall_out) == (0, 0, 0, 0, 0, 0)  # every fault fired
    read_session(tmp_path / "s", verify=True)


@pytest.mark.slow
def test_scanner_unplugged_mid_frame_then_plugged_back(tmp_path: Path) -> None:
    faults = ScannerFaults()
    with start_rig(time_scale=FAST, scanner_faults=faults) as rig:
        assert rig.scanner_backend is not None
        backend = rig.scanner_backend

        def replug_later() -> None:
            faults.disconnect_mid_frame = True
            def run() -> None:
                while not backend.function.disconnected:
                    time.sleep(0.02)
                time.sleep(0.4)  # the operator plugs the cable back in
                backend.plug()
            threading.Thread(target=run, daemon=True).start()

        rig.source.on_capture = arm_at({2: replug_later})
        res, text = session(rig, tmp_path / "s")
    assert res.complete, text
    assert "the scanner connection was lost" in text and "the scanner is back" in text
    assert len(read_session(tmp_path / "s").accepted_views()) == 3


@pytest.mark.slow
def test_scanner_unplugged_for_good_ends_clearly_and_resumes(tmp_path: Path) -> None:
    faults = ScannerFaults()
    out = tmp_path / "s"
    with start_rig(time_scale=FAST, scanner_faults=faults,
                   on_capture=arm_at({2: lambda: setattr(faults, "disconnect_mid_frame", True)})) as rig:
        # Nobody plugs it back: skip the real back-off waits (the attempts still run).
        msg, text = failing_session(rig, out, config(), sleep=lambda s: None)
    assert text.count("reconnecting") == 1
    assert "scanner connection was lost" in msg and "did not come back" in msg
    assert f"station capture --resume {out}" in msg and "right45-1" in msg
    resume_completes(out, {"right45": "right45-1"})


@pytest.mark.slow
def test_turntable_line_faults_and_a_stall_are_recovered(tmp_path: Path) -> None:
    """Garbage on the serial line, a lost ok, and a table that stops 2° short once."""
    gf = GrblFaults(garbage_lines=3, drop_ok=1, stall_short_deg=2.0)
    with start_rig(time_scale=FAST, grbl_faults=gf) as rig:
        res, text = session(rig, tmp_path / "s")
    assert res.complete, text
    assert gf.stall_short_deg == 0.0 and gf.drop_ok == 0 and gf.garbage_lines == 0
    assert "instead of" in text and "trying again" in text  # the stall was seen and the move repeated
    for v in read_session(tmp_path / "s").accepted_views():
        assert abs(v.measured_angle_deg - v.planned_angle_deg) <= 0.05


@pytest.mark.slow
def test_turntable_alarm_ends_clearly_and_resumes(tmp_path: Path) -> None:
    gf = GrblFaults()
    out = tmp_path / "s"
    with start_rig(time_scale=FAST, grbl_faults=gf,
                   on_capture=arm_at({1: lambda: setattr(gf, "alarm_during_move", 1)})) as rig:
        msg, _ = failing_session(rig, out)
    assert "turntable alarm" in msg and "Hard limit" in msg and "--resume" in msg
    resume_completes(out, {"right45": "right45-1"})


@pytest.mark.slow
def test_turntable_unplugged_and_replugged(tmp_path: Path) -> None:
    with start_rig(time_scale=FAST) as rig:
        def unplug() -> None:
            rig.grbl.unplug()
            threading.Timer(0.4, lambda: rig.grbl.replug(power_cycle=False)).start()
        rig.source.on_capture = arm_at({1: unplug})
        res, text = session(rig, tmp_path / "s")
    assert res.complete, text
    assert "the turntable connection was lost" in text and "the turntable is back" in text


def test_permission_denied_is_clear_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "s"
    with start_rig(time_scale=FAST, scanner_faults=ScannerFaults(deny_open=True)) as rig:
        msg, _ = failing_session(rig, out)
    assert "permission" in msg and "udev rule" in msg and "70-facescan-scanner.rules" in msg
    assert not (out / MANIFEST).exists()
    assert "start again with: station capture --out" in msg
