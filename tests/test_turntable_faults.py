"""One test per injected turntable fault: the driver recovers or fails with a clear typed error, and
never reports a move as done when the table did not get there."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers.errors import ConnectionLost, DeviceReportedError, TurntableAlarm
from drivers.turntable import Turntable, TurntableStalled
from simulator.grbl_emulator import GrblEmulator


@pytest.fixture
def emu() -> Iterator[GrblEmulator]:
    with GrblEmulator(time_scale=10.0) as e:
        yield e


@pytest.fixture
def table(emu: GrblEmulator) -> Iterator[Turntable]:
    with Turntable.open(emu.port, timeout_s=5.0) as t:
        yield t


def test_garbage_lines_are_skipped(emu: GrblEmulator, table: Turntable) -> None:
    emu.faults.garbage_lines = 8
    assert table.move_to(45.0) == pytest.approx(45.0, abs=table.tol)
    assert table.read_settings().steps_per_deg == 80.0
    assert table.garbage_lines >= 1
    assert emu.machine_position_deg == 45.0


def test_endless_garbage_burst_is_dropped(emu: GrblEmulator, table: Turntable) -> None:
    emu.faults.garbage_long_bytes = 200_000  # no newline for 200 kB
    assert table.position() == pytest.approx(0.0)
    assert table.move_to(10.0) == pytest.approx(10.0, abs=table.tol)
    assert table.garbage_lines >= 1


def test_lost_ok_is_recovered_by_sync_line(emu: GrblEmulator, table: Turntable) -> None:
    emu.faults.drop_ok = 1
    table.command("G90")
    assert table.lost_oks == 1
    emu.faults.drop_ok = 1  # the ok of the next G90 or of the G1 goes missing
    assert table.move_to(20.0) == pytest.approx(20.0, abs=table.tol)
    assert table.lost_oks == 2
    assert emu.faults.drop_ok == 0


def test_stall_short_of_target_is_an_error(emu: GrblEmulator, table: Turntable) -> None:
    emu.faults.stall_short_deg = 2.0
    with pytest.raises(TurntableStalled, match=r"stopped at 43\.000° instead of 45\.000°"):
        table.move_to(45.0)
    assert table.position() == pytest.approx(43.0, abs=table.tol)
    assert table.move_to(45.0) == pytest.approx(45.0, abs=table.tol)  # the next move tops it up


def test_idle_at_start_after_ok_is_not_completion(emu: GrblEmulator, table: Turntable) -> None:
    # As in 23 of 300 real moves: the first '?' after the ok still says Idle at the start.
    emu.faults.idle_after_ok_s = 3.0  # device seconds = 0.3 s wall at time_scale 10
    assert table.move_to(45.0) == pytest.approx(45.0, abs=table.tol)
    assert emu.moves[-1].end_deg == 45.0


def test_alarm_mid_move_fails_clearly_then_recovers(emu: GrblEmulator, table: Turntable) -> None:
    emu.faults.alarm_during_move = 1
    with pytest.raises(TurntableAlarm, match=r"ALARM:1 \(Hard limit\)"):
        table.move_to(90.0)
    assert table.status().state == "Alarm"
    assert table.clear_alarm() is False  # hard limit: angle lost, unlocked (no switch pressed: $21=0)
    assert table.status().state == "Idle"
    with pytest.raises(TurntableAlarm, match="zero"):
        table.move_to(0.0)
    table.zero()
    assert table.move_to(-10.0) == pytest.approx(-10.0, abs=table.tol)


def test_soft_limit_alarm_keeps_position(tmp_path: Path) -> None:
    settings = {20: 1.0, 22: 1.0, 130: 90.0}  # homing on, soft limits on, 90° of travel
    with GrblEmulator(settings=settings, time_scale=10.0) as emu, Turntable.open(emu.port) as table:
        assert table.status().state == "Alarm"  # homing lock at power-up
        assert not table.position_known
        with pytest.raises(TurntableAlarm, match="home"):
            table.move_to(-10.0)
        assert table.home() == pytest.approx(-1.0, abs=table.tol)  # pulled off the switch by $27
        table.zero()
        assert table.move_to(-30.0) == pytest.approx(-30.0, abs=table.tol)
        with pytest.raises(TurntableAlarm, match=r"ALARM:2 \(Soft limit\)"):
            table.move_to(30.0)  # machine +29°: beyond the switch
        assert table.clear_alarm() is True  # GRBL: position retained, safe to unlock
        assert table.position() == pytest.approx(-30.0, abs=table.tol)
        assert table.move_to(-40.0) == pytest.approx(-40.0, abs=table.tol)


def test_unplugged_port_raises_connection_lost_and_reconnects(emu: GrblEmulator, table: Turntable) -> None:
    table.move_to(30.0)
    emu.unplug()
    with pytest.raises(ConnectionLost, match="reconnect"):
        table.position()
    emu.replug(power_cycle=False)  # externally powered board: keeps counting
    table.reconnect()
    assert table.position_known
    assert table.position() == pytest.approx(30.0, abs=table.tol)
    assert table.move_to(0.0) == pytest.approx(0.0, abs=table.tol)


def test_replug_with_power_cycle_marks_angle_lost(emu: GrblEmulator, table: Turntable) -> None:
    table.move_to(30.0)
    emu.unplug()
    emu.replug(power_cycle=True)  # USB-powered Arduino rebooted: its step count restarted at 0
    with pytest.raises(ConnectionLost):
        table.status()
    table.reconnect()
    assert not table.position_known
    with pytest.raises(TurntableAlarm, match="zero"):
        table.move_to(10.0)


def test_unknown_port_is_a_clear_error() -> None:
    from drivers.errors import DeviceNotFound

    with pytest.raises(DeviceNotFound, match="/dev/ttyACM-does-not-exist"):
        Turntable.open("/dev/ttyACM-does-not-exist")


def test_homing_not_configured_is_reported_by_firmware_too(emu: GrblEmulator, table: Turntable) -> None:
    with pytest.raises(DeviceReportedError, match=r"error:5 \(Setting disabled\)"):
        table.command("$H")


def test_blank_eeprom_reports_error_7_then_restores_defaults(tmp_path: Path) -> None:
    eeprom = tmp_path / "eeprom.json"
    with GrblEmulator(eeprom_path=eeprom) as emu:
        ser = serial.serial_for_url(emu.port, baudrate=115200, timeout=1.0)
        try:
            assert ser.read_until(b"help]\r\n") == b"error:7\r\n\r\nGrbl 1.1h ['$' for help]\r\n"
        finally:
            ser.close()
        with Turntable.open(emu.port) as t:
            t.write_setting(120, 200.0)
    assert json.loads(eeprom.read_text())["settings"]["120"] == 200.0
    with GrblEmulator(eeprom_path=eeprom) as emu:  # power cycle: settings survive, no error:7
        ser = serial.serial_for_url(emu.port, baudrate=115200, timeout=1.0)
        try:
            assert ser.read_until(b"help]\r\n") == b"\r\nGrbl 1.1h ['$' for help]\r\n"
        finally:
            ser.close()
        with Turntable.open(emu.port) as t:
            assert t.settings.accel_deg_per_s2 == 200.0


def test_connecting_while_the_table_moves_detects_alarm_3(emu: GrblEmulator) -> None:
    # Another program left the table moving: our connect-time reset stops it mid-move.
    ser = serial.serial_for_url(emu.port, baudrate=115200, timeout=1.0)
    try:
        ser.write(b"\x18")
        ser.read_until(b"help]\r\n")
        ser.write(b"G1 X90 F600\n")
        assert ser.read_until(b"ok\r\n").endswith(b"ok\r\n")
    finally:
        ser.close()
    with Turntable.open(emu.port) as table:
        assert not table.position_known
        assert "ALARM:3" in table.unlock_reason
        assert table.status().state == "Idle"  # homing is off, so the driver unlocked with $X
        with pytest.raises(TurntableAlarm, match="unknown"):
            table.move_to(0.0)
