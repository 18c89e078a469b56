"""Golden cases for the GRBL 1.1 codec, written from the GRBL 1.1 interface documentation and the bytes
observed from GRBL 1.1h firmware (/work/shared/reference/grbl-1.1h-observed.md), not from code output."""

from __future__ import annotations

import pytest

from drivers import grbl
from drivers.errors import ProtocolError
from drivers.turntable import move_duration_s, unlock_decision


def lines(wire: bytes) -> list[str]:
    """Split bytes as they arrive on the wire into lines (every GRBL line ends in \\r\\n)."""
    assert wire.endswith(b"\r\n")
    return [grbl.decode_line(raw) for raw in wire.split(b"\r\n")[:-1]]


# --- every line of the reference file --------------------------------------------------------------


def test_banner_after_soft_reset_is_empty_line_then_banner() -> None:
    msgs = [grbl.parse_line(s) for s in lines(b"\r\nGrbl 1.1h ['$' for help]\r\n")]
    assert msgs == [grbl.Empty(), grbl.Banner("1.1h")]


def test_reset_during_move_sequence() -> None:
    wire = b"ALARM:3\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"
    msgs = [grbl.parse_line(s) for s in lines(wire)]
    assert msgs == [grbl.AlarmMessage(3), grbl.Empty(), grbl.Banner("1.1h"),
                    grbl.Feedback("MSG", "'$H'|'$X' to unlock")]
    assert "Reset while in motion" in grbl.alarm_message(3)


def test_unlock_reply() -> None:
    msgs = [grbl.parse_line(s) for s in lines(b"[MSG:Caution: Unlocked]\r\nok\r\n")]
    assert msgs == [grbl.Feedback("MSG", "Caution: Unlocked"), grbl.Ok()]


def test_build_info_reply() -> None:
    ver, opt, ok = (grbl.parse_line(s) for s in lines(b"[VER:1.1h.20190830:]\r\n[OPT:V,15,128]\r\nok\r\n"))
    assert isinstance(ver, grbl.Feedback) and grbl.parse_version(ver) == "1.1h.20190830"
    assert isinstance(opt, grbl.Feedback) and grbl.parse_options(opt) == ("V", 15, 128)
    assert ok == grbl.Ok()


def test_first_status_report_after_boot_carries_wco() -> None:
    rep = grbl.parse_status("<Idle|MPos:0.000,0.000,0.000|FS:0,0|Pn:PXYZRHS|WCO:0.000,0.000,0.000>")
    assert rep.state == "Idle" and rep.substate is None
    assert rep.mpos == (0.0, 0.0, 0.0) and rep.wco == (0.0, 0.0, 0.0) and rep.wpos is None
    assert rep.feed == 0.0 and rep.spindle == 0.0
    assert rep.pins == frozenset("PXYZRHS")
    assert rep.overrides is None


def test_second_status_report_carries_overrides() -> None:
    rep = grbl.parse_status("<Idle|MPos:0.000,0.000,0.000|FS:0,0|Pn:PXYZRHS|Ov:100,100,100>")
    assert rep.overrides == (100, 100, 100) and rep.wco is None


def test_plain_run_report() -> None:
    rep = grbl.parse_status("<Run|MPos:-14.338,0.000,0.000|FS:3600,0|Pn:PXYZRHS>")
    assert rep.state == "Run"
    assert rep.mpos == (-14.338, 0.0, 0.0)
    assert rep.feed == 3600.0
    # Work position needs the WCO from an earlier report: MPos − WCO.
    assert rep.work_x(10.0) == pytest.approx(-24.338)
    assert rep.work_x(None) is None


@pytest.mark.parametrize("text,state,sub", [
    ("<Hold:1|MPos:3.000,0.000,0.000|FS:1200,0>", "Hold", 1),
    ("<Hold:0|MPos:3.000,0.000,0.000|FS:0,0>", "Hold", 0),
    ("<Alarm|MPos:32.112,0.000,0.000|FS:0,0|Pn:PXYZRHS>", "Alarm", None),
    ("<Door:2|MPos:0.000,0.000,0.000|FS:0,0>", "Door", 2),
    ("<Home|MPos:0.000,0.000,0.000|FS:500,0>", "Home", None),
])
def test_states(text: str, state: str, sub: int | None) -> None:
    rep = grbl.parse_status(text)
    assert (rep.state, rep.substate) == (state, sub)


@pytest.mark.parametrize("line,code,name", [
    ("error:2", 2, "Bad number format"),  # G1 X
    ("error:20", 20, "Unsupported command"),  # G7
    ("error:3", 3, "Invalid statement"),  # $999=1
    ("error:7", 7, "EEPROM read fail"),  # blank EEPROM at boot
])
def test_error_replies_from_reference(line: str, code: int, name: str) -> None:
    assert grbl.parse_line(line) == grbl.ErrorReply(code)
    assert name in grbl.error_message(code)


# --- documentation cases beyond the reference ------------------------------------------------------


def test_status_with_every_optional_field_in_another_order() -> None:
    rep = grbl.parse_status("<Run|WPos:1.500,-2.000,0.250|Bf:15,128|Ln:99|F:500.5|Ov:120,100,90|A:SFM|"
                            "WCO:1.000,0.000,0.000|Pn:XP>")
    assert rep.wpos == (1.5, -2.0, 0.25) and rep.mpos is None
    assert rep.buffer == (15, 128) and rep.line_number == 99
    assert rep.feed == 500.5 and rep.spindle is None
    assert rep.overrides == (120, 100, 90) and rep.accessories == frozenset("SFM")
    assert rep.pins == frozenset("XP")
    assert rep.work_x(None) == 1.5 and rep.machine_x(None) == pytest.approx(2.5)


def test_state_alone_is_a_valid_report() -> None:
    assert grbl.parse_status("<Idle>").state == "Idle"


@pytest.mark.parametrize("bad", [
    "<Idle|MPos:0.000,0.000,0.000", "Idle|MPos:0,0,0>", "<Walking|MPos:0,0,0>", "<Hold:2|MPos:0,0,0>",
    "<Idle:0|MPos:0,0,0>", "<Idle|MPos:0,0,0|WPos:0,0,0>", "<Idle|MPos:0,x,0>", "<Idle|MPos:1e3,0,0>",
    "<Idle|MPos:nan,0,0>", "<Idle|FS:100>", "<Idle|Pn:Q>", "<Idle|Ov:100,100>", "<Idle|Bf:15>",
    "<Idle|MPos:0,0,0|MPos:0,0,0>", "<Idle|Foo:1>", "<Idle|MPos>", "<Idle|FS:1,2|F:1>", "<>",
])
def test_bad_status_reports_raise_protocol_error(bad: str) -> None:
    with pytest.raises(ProtocolError):
        grbl.parse_status(bad)


@pytest.mark.parametrize("line,number,value", [
    ("$100=80.000", 100, 80.0), ("$110=3600.000", 110, 3600.0), ("$120=360.000", 120, 360.0),
    ("$10=1", 10, 1.0), ("$11=0.010", 11, 0.01), ("$130=200.000", 130, 200.0), ("$0=10", 0, 10.0),
])
def test_setting_lines(line: str, number: int, value: float) -> None:
    assert grbl.parse_line(line) == grbl.Setting(number, value)


@pytest.mark.parametrize("bad", ["$100", "$100=", "$=5", "$100=abc", "$x=1", "$100=1e5", "$N0=G20"])
def test_bad_setting_lines(bad: str) -> None:
    with pytest.raises(ProtocolError):
        grbl.parse_setting(bad)


@pytest.mark.parametrize("bad", ["Grbl 0.9j ['$' for help]", "Grbl 1.1h", "grbl 1.1h ['$' for help]"])
def test_only_grbl_1_1_banners(bad: str) -> None:
    with pytest.raises(ProtocolError):
        grbl.parse_line(bad)


def test_other_push_messages() -> None:
    assert grbl.parse_line("ALARM:2") == grbl.AlarmMessage(2)
    assert grbl.parse_line("[MSG:Reset to continue]") == grbl.Feedback("MSG", "Reset to continue")
    assert grbl.parse_line(">G20G54G17:ok") == grbl.StartupEcho("G20G54G17")
    g54 = grbl.parse_line("[G54:10.000,0.000,-1.500]")
    assert isinstance(g54, grbl.Feedback) and grbl.parse_offset(g54) == (10.0, 0.0, -1.5)


@pytest.mark.parametrize("bad", ["OK", "ok ", "error:", "error:x", "ALARM", "[msg:x]", "[MSG:x", "hello"])
def test_unknown_lines_raise_protocol_error(bad: str) -> None:
    with pytest.raises(ProtocolError):
        grbl.parse_line(bad)


def test_non_printable_bytes_raise_protocol_error() -> None:
    for raw in (b"o\xffk", b"\x00ok", b"ok\r"):
        with pytest.raises(ProtocolError):
            grbl.decode_line(raw)


def test_error_and_alarm_tables_are_complete() -> None:
    assert sorted(grbl.ERROR_CODES) == [*range(1, 18), *range(20, 39)]
    assert sorted(grbl.ALARM_CODES) == list(range(1, 11))
    assert grbl.error_message(9) == ("error:9 (G-code lock) G-code commands are locked out during alarm "
                                     "or jog state.")
    assert grbl.alarm_message(2).startswith("ALARM:2 (Soft limit) Soft limit alarm.")
    assert "Unknown" in grbl.error_message(99) and "Unknown" in grbl.alarm_message(99)


# --- what we send ----------------------------------------------------------------------------------


def test_gcode_lines_golden() -> None:
    assert grbl.gcode_absolute() == "G90"
    assert grbl.encode_line(grbl.gcode_move(45, 3600)) == b"G1 X45.000 F3600.0\n"
    assert grbl.gcode_move(-45.0, 1800) == "G1 X-45.000 F1800.0"
    assert grbl.gcode_move(-0.0004, 60) == "G1 X0.000 F60.0"  # never "-0.000"
    assert grbl.gcode_move(12.34567, 100.04) == "G1 X12.346 F100.0"
    assert grbl.gcode_set_work_x() == "G10 L20 P1 X0.000"
    assert grbl.setting_line(100, 80) == "$100=80"
    assert grbl.setting_line(11, 0.01) == "$11=0.010"
    assert grbl.SOFT_RESET == b"\x18" and grbl.STATUS_QUERY == b"?"
    assert grbl.FEED_HOLD == b"!" and grbl.CYCLE_START == b"~"


@pytest.mark.parametrize("x,f", [(float("nan"), 100), (float("inf"), 100), (1e9, 100), (0, 0), (0, -5),
                                 (0, float("nan"))])
def test_gcode_move_rejects_bad_numbers(x: float, f: float) -> None:
    with pytest.raises(ProtocolError):
        grbl.gcode_move(x, f)


@pytest.mark.parametrize("text", ["G1 X1?", "G1!", "~", "G1\nG1", "G1 X" + "1" * 80, "G1 X1\x18", "G1 é"])
def test_encode_line_refuses_what_grbl_would_mangle(text: str) -> None:
    with pytest.raises(ProtocolError):
        grbl.encode_line(text)


# --- motion and alarm policy ----------------------------------------------------------------------


def test_reference_move_time() -> None:
    # 45° at F3600 (60°/s), 360°/s²: 1/6 s to accelerate over 5°, 35° cruise in 0.583 s, 1/6 s braking.
    assert move_duration_s(45.0, 3600.0, 360.0) == pytest.approx(1 / 6 + 35 / 60 + 1 / 6, abs=1e-9)
    assert move_duration_s(45.0, 3600.0, 360.0) == pytest.approx(0.9167, abs=1e-4)
    # Triangle: 5° never reaches 60°/s: 2*sqrt(5/360) s.
    assert move_duration_s(5.0, 3600.0, 360.0) == pytest.approx(2 * (5 / 360) ** 0.5)


def test_unlock_policy() -> None:
    soft = unlock_decision(2, homing_enabled=True, hard_limits_enabled=True, limit_triggered=False)
    assert soft.unlock and soft.position_known
    homing = unlock_decision(3, homing_enabled=True, hard_limits_enabled=False, limit_triggered=False)
    assert not homing.unlock and not homing.position_known and "home()" in homing.reason
    reset = unlock_decision(3, homing_enabled=False, hard_limits_enabled=False, limit_triggered=False)
    assert reset.unlock and not reset.position_known and "zero()" in reset.reason
    pressed = unlock_decision(1, homing_enabled=False, hard_limits_enabled=True, limit_triggered=True)
    assert not pressed.unlock
    # Floating inputs with hard limits off are not a pressed switch.
    floating = unlock_decision(1, homing_enabled=False, hard_limits_enabled=False, limit_triggered=False)
    assert floating.unlock and not floating.position_known
