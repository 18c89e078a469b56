"""One contract for every GRBL turntable: the pty GRBL 1.1h emulator, and real hardware when
``--hardware-turntable PORT`` is given (skipped otherwise).

The first group talks raw bytes and checks what GRBL 1.1h is observed to send; the second drives
the table through drivers.turntable. Emulator-only checks come last.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator

import pytest
import serial

from drivers.errors import DeviceReportedError, TurntableAlarm
from drivers.turntable import Turntable, move_duration_s
from simulator.grbl_emulator import GrblEmulator

BANNER_RE = re.compile(rb"\r\nGrbl 1\.1[a-z] \['\$' for help\]\r\n$")
SLOW_FEED = 120.0  # deg/min: slow enough to hold or abort mid-move on any table


@pytest.fixture(params=["emulator", pytest.param("hardware", marks=pytest.mark.hardware)])
def port(request: pytest.FixtureRequest) -> Iterator[str]:
    if request.param == "hardware":
        yield request.getfixturevalue("hardware_turntable")
        return
    with GrblEmulator(time_scale=10.0) as emu:
        yield emu.port


@pytest.fixture
def raw(port: str) -> Iterator[serial.SerialBase]:
    ser = serial.serial_for_url(port, baudrate=115200, timeout=2.0)
    try:
        yield ser
    finally:
        ser.close()


@pytest.fixture
def table(port: str) -> Iterator[Turntable]:
    t = Turntable.open(port, timeout_s=5.0)
    try:
        yield t
    finally:
        t.close()


def reset(ser: serial.SerialBase) -> bytes:
    ser.reset_input_buffer()
    ser.write(b"\x18")
    return ser.read_until(b"help]\r\n")


def exchange(ser: serial.SerialBase, line: bytes) -> bytes:
    """Send one line, return everything up to and including its ok/error:N."""
    ser.write(line)
    out = b""
    while not re.search(rb"(ok|error:\d+)\r\n$", out):
        chunk = ser.read_until(b"\r\n")
        assert chunk, f"no ok/error after {out!r}"
        out += chunk
    return out


# --- raw bytes ---------------------------------------------------------------------------------------


def test_soft_reset_answers_with_banner_preceded_by_empty_line(raw: serial.SerialBase) -> None:
    assert BANNER_RE.search(reset(raw))


def test_build_info(raw: serial.SerialBase) -> None:
    reset(raw)
    reply = exchange(raw, b"$I\n")
    assert re.fullmatch(rb"\[VER:1\.1[a-z]\.\d{8}:[^\]]*\]\r\n\[OPT:[A-Z*+]*,\d+,128\]\r\nok\r\n", reply)


@pytest.mark.parametrize("line,reply", [(b"G7\n", b"error:20\r\n"), (b"G1 X\n", b"error:2\r\n"),
                                        (b"$999=1\n", b"error:3\r\n"), (b"\n", b"ok\r\n")])
def test_error_replies(raw: serial.SerialBase, line: bytes, reply: bytes) -> None:
    reset(raw)
    assert exchange(raw, line) == reply


def test_realtime_status_query_gets_one_report_and_no_ok(raw: serial.SerialBase) -> None:
    reset(raw)
    raw.write(b"?")
    first = raw.read_until(b"\r\n")
    assert re.fullmatch(rb"<(Idle|Alarm)\|[MW]Pos:-?\d+\.\d{3},-?\d+\.\d{3},-?\d+\.\d{3}(\|Bf:\d+,\d+)?"
                        rb"\|FS:\d+,\d+(\|Pn:[A-Z]+)?\|WCO:[-\d.,]+>\r\n", first), first  # first after reset: WCO
    raw.write(b"?")
    assert b"|Ov:100,100,100>" in raw.read_until(b"\r\n")  # the next one the overrides
    raw.timeout = 0.3
    assert raw.read(100) == b""  # no ok for real-time bytes


def test_reset_while_moving_reports_alarm_3(raw: serial.SerialBase) -> None:
    reset(raw)
    assert exchange(raw, b"G91 G1 X30 F120\n") == b"ok\r\n"
    time.sleep(0.5)
    raw.reset_input_buffer()
    raw.write(b"\x18")
    got = raw.read_until(b"unlock]\r\n")
    assert re.fullmatch(rb"ALARM:3\r\n\r\nGrbl 1\.1[a-z] \['\$' for help\]\r\n\[MSG:'\$H'\|'\$X' to unlock\]\r\n",
                        got), got
    raw.write(b"?")
    assert raw.read_until(b"\r\n").startswith(b"<Alarm|")
    assert exchange(raw, b"G1 X0\n") == b"error:9\r\n"  # G-code locked out
    assert exchange(raw, b"$X\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"


# --- driver ------------------------------------------------------------------------------------------


def test_connects_and_reads_settings(table: Turntable) -> None:
    assert table.version.startswith("1.1")
    s = table.settings
    assert s.steps_per_deg > 0 and s.max_rate_deg_per_min > 0 and s.accel_deg_per_s2 > 0
    assert table.rx_buffer_bytes == 128
    assert table.status().state == "Idle"


def test_setting_write_is_verified(table: Turntable) -> None:
    old = table.settings.accel_deg_per_s2
    try:
        assert table.configure(accel_deg_per_s2=old + 1).accel_deg_per_s2 == pytest.approx(old + 1)
        assert table.read_settings().raw[120] == pytest.approx(old + 1)
    finally:
        table.configure(accel_deg_per_s2=old)
    with pytest.raises(DeviceReportedError, match="Invalid statement"):
        table.write_setting(199, 1.0)


def test_zero_and_absolute_moves_are_verified(table: Turntable) -> None:
    table.zero()
    assert table.position() == pytest.approx(0.0, abs=table.tol)
    for target in (45.0, -45.0, 0.0, 10.001):
        assert table.move_to(target) == pytest.approx(target, abs=table.tol)
        assert table.position() == pytest.approx(target, abs=table.tol)
    assert table.move_to(10.001) == pytest.approx(10.001, abs=table.tol)  # already there: done at once
    table.move_to(0.0)


def test_bad_commands_map_to_grbl_messages(table: Turntable) -> None:
    with pytest.raises(DeviceReportedError, match=r"error:20 \(Unsupported command\)"):
        table.command("G7")
    with pytest.raises(DeviceReportedError, match=r"error:2 \(Bad number format\)"):
        table.command("G1 X")
    assert table.command("$G")[0].startswith("[GC:")
    assert table.status().state == "Idle"  # nothing was left half-done


def test_home_needs_homing_configured(table: Turntable) -> None:
    if table.settings.homing:
        pytest.skip("this table has homing configured")
    with pytest.raises(DeviceReportedError, match="homing is not configured"):
        table.home()


def test_floating_inputs_are_not_limit_hits(table: Turntable) -> None:
    st = table.status()
    if not table.settings.hard_limits:
        assert not st.limit_triggered


def run_in_thread(fn: object) -> tuple[threading.Thread, dict[str, object]]:
    result: dict[str, object] = {}

    def body() -> None:
        try:
            result["value"] = fn()  # type: ignore[operator]
        except Exception as exc:  # handed to the test thread
            result["error"] = exc

    th = threading.Thread(target=body)
    th.start()
    return th, result


def wait_for_run(table: Turntable) -> None:
    for _ in range(50):
        if table.status().state == "Run":
            return
    raise AssertionError("table never reported Run")


def test_hold_and_resume_mid_move(table: Turntable) -> None:
    table.zero()
    th, result = run_in_thread(lambda: table.move_to(30.0, feed_deg_per_min=SLOW_FEED, timeout_s=60))
    wait_for_run(table)
    held = table.hold()
    assert (held.state, held.substate) == ("Hold", 0)
    assert held.position_deg is not None and 0.0 < held.position_deg < 30.0
    again = table.status()
    assert (again.state, again.substate, again.position_deg) == ("Hold", 0, held.position_deg)
    table.resume()
    th.join(60)
    assert "error" not in result, result
    assert result["value"] == pytest.approx(30.0, abs=table.tol)
    table.move_to(0.0)


def test_abort_mid_move_marks_the_angle_lost(table: Turntable) -> None:
    table.zero()
    th, result = run_in_thread(lambda: table.move_to(60.0, feed_deg_per_min=SLOW_FEED, timeout_s=60))
    wait_for_run(table)
    assert table.abort() is False  # ALARM:3: position lost
    th.join(10)
    assert isinstance(result.get("error"), TurntableAlarm)
    assert not table.position_known
    if table.settings.homing:
        return
    assert table.status().state == "Idle"  # unlocked: no switches, so $X was safe
    with pytest.raises(TurntableAlarm, match="unknown"):
        table.move_to(0.0)
    table.zero()
    assert table.position_known
    assert table.move_to(5.0) == pytest.approx(5.0, abs=table.tol)
    table.move_to(0.0)


# --- emulator only -----------------------------------------------------------------------------------


def test_reference_45_degree_move_profile_in_real_time() -> None:
    angles: list[float] = []
    with GrblEmulator(time_scale=1.0, on_position=angles.append) as emu, Turntable.open(emu.port) as t:
        assert t.move_to(45.0, feed_deg_per_min=3600) == pytest.approx(45.0, abs=t.tol)
        move = emu.moves[-1]
    # The firmware's profile for $110=3600, $120=360: 1/6 s + 35/60 s + 1/6 s.
    assert move.planned_s == pytest.approx(0.9167, abs=0.001)
    assert move.planned_s == pytest.approx(move_duration_s(45.0, 3600.0, 360.0))
    assert move.measured_s >= move.planned_s - 0.005  # the emulator never arrives early
    assert angles[-1] == 45.0 and angles == sorted(angles) and len(angles) > 20


def test_status_polls_stay_at_or_below_5_hz() -> None:
    with GrblEmulator(time_scale=10.0) as emu, Turntable.open(emu.port) as t:
        start = time.monotonic()
        t.move_to(20.0)
        for _ in range(5):
            t.position()
        elapsed = time.monotonic() - start
        polls = [q for q in emu.status_query_times if q >= start]
    assert len(polls) <= elapsed * 5 + 1
    assert emu.rx_overflow_bytes == 0  # one line in flight never overflows the 128-byte buffer


def test_receive_buffer_drops_bytes_beyond_128_while_planner_is_full() -> None:
    with GrblEmulator(time_scale=1.0) as emu:
        ser = serial.serial_for_url(emu.port, baudrate=115200, timeout=1.0)
        try:
            reset(ser)
            ser.write(b"".join(b"G91 G1 X1 F6\n" for _ in range(16)))  # 16 slow blocks fill the planner
            time.sleep(0.2)
            ser.write(b"G4 P0 (a comment line, 64 bytes long, to fill the rx ring)\n" * 4)
            time.sleep(0.3)
        finally:
            ser.close()
        assert emu.rx_overflow_bytes > 0


def test_wco_and_overrides_refresh_like_the_firmware() -> None:
    # GRBL 1.1 config.h: WCO and Ov refresh every 10 reports when idle (30 / 20 when busy); after a
    # report with WCO the overrides follow in the next one.
    with GrblEmulator() as emu:
        ser = serial.serial_for_url(emu.port, baudrate=115200, timeout=1.0)
        try:
            reset(ser)
            reports = []
            for _ in range(40):
                ser.write(b"?")
                reports.append(ser.read_until(b"\r\n"))
        finally:
            ser.close()
    assert [i for i, r in enumerate(reports) if b"|WCO:" in r] == [0, 10, 20, 30]
    assert [i for i, r in enumerate(reports) if b"|Ov:" in r] == [1, 11, 21, 31]
