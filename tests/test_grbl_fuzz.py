"""Property-based tests of the GRBL parsers: valid inputs round-trip, anything else raises only the
driver's typed errors, and absurdly long input never makes the link hold more than a bounded buffer."""

from __future__ import annotations

import contextlib
import os
import threading
import tracemalloc
import tty

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import grbl
from drivers.errors import ProtocolError
from drivers.serial_link import SerialLink

MESSAGE_TYPES = (grbl.Ok, grbl.ErrorReply, grbl.AlarmMessage, grbl.Banner, grbl.Setting, grbl.Feedback,
                 grbl.StartupEcho, grbl.Empty, grbl.StatusReport)
coords = st.decimals(min_value=-99999, max_value=99999, places=3, allow_nan=False, allow_infinity=False)
states = st.sampled_from(["Idle", "Run", "Hold:0", "Hold:1", "Jog", "Alarm", "Door:0", "Door:3", "Check",
                          "Home", "Sleep"])


@st.composite
def status_reports(draw: st.DrawFn) -> tuple[str, dict[str, object]]:
    state = draw(states)
    axes = draw(st.integers(1, 4))
    vec = [float(draw(coords)) for _ in range(axes)]
    fields: dict[str, str] = {}
    expect: dict[str, object] = {"state": state.partition(":")[0]}
    pos_key = draw(st.sampled_from(["MPos", "WPos"]))
    fields[pos_key] = ",".join(f"{v:.3f}" for v in vec)
    expect[pos_key] = tuple(vec)
    if draw(st.booleans()):
        wco = [float(draw(coords)) for _ in range(axes)]
        fields["WCO"] = ",".join(f"{v:.3f}" for v in wco)
        expect["WCO"] = tuple(wco)
    if draw(st.booleans()):
        feed = draw(st.integers(0, 100000))
        fields["FS"] = f"{feed},{draw(st.integers(0, 30000))}"
        expect["feed"] = float(feed)
    if draw(st.booleans()):
        pins = draw(st.sets(st.sampled_from("XYZPDHRS"), min_size=1))
        fields["Pn"] = "".join(sorted(pins))
        expect["pins"] = frozenset(pins)
    if draw(st.booleans()):
        fields["Ov"] = ",".join(str(draw(st.integers(10, 200))) for _ in range(3))
    if draw(st.booleans()):
        fields["Bf"] = f"{draw(st.integers(0, 15))},{draw(st.integers(0, 128))}"
    if draw(st.booleans()):
        fields["Ln"] = str(draw(st.integers(0, 99999)))
    order = draw(st.permutations(list(fields)))
    return "<" + "|".join([state, *(f"{k}:{fields[k]}" for k in order)]) + ">", expect


@settings(max_examples=300, deadline=None)
@given(status_reports())
def test_status_reports_in_any_order_parse(case: tuple[str, dict[str, object]]) -> None:
    line, expect = case
    rep = grbl.parse_line(line)
    assert isinstance(rep, grbl.StatusReport)
    assert rep.state == expect["state"]
    assert rep.mpos == expect.get("MPos") and rep.wpos == expect.get("WPos") and rep.wco == expect.get("WCO")
    assert rep.feed == expect.get("feed")
    assert rep.pins == expect.get("pins", frozenset())


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 255), st.decimals(min_value=0, max_value=1e6, places=3, allow_nan=False))
def test_setting_lines_round_trip(number: int, value: object) -> None:
    line = f"${number}={value}"
    assert grbl.parse_line(line) == grbl.Setting(number, float(str(value)))


@settings(max_examples=500, deadline=None)
@given(st.text(max_size=300))
def test_any_text_raises_only_protocol_error(text: str) -> None:
    with contextlib.suppress(ProtocolError):  # anything else escaping fails the test
        assert isinstance(grbl.parse_line(text), MESSAGE_TYPES)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_raise_only_protocol_error(raw: bytes) -> None:
    with contextlib.suppress(ProtocolError):  # anything else escaping fails the test
        assert isinstance(grbl.parse_line(grbl.decode_line(raw)), MESSAGE_TYPES)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["<", "$", "[", "error:", "ALARM:", "Grbl ", ">", "<Idle|", "<Run|MPos:"]),
       st.text(alphabet="0123456789.,:|-+<>[]$=ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz ",
               max_size=120))
def test_almost_valid_lines_raise_only_protocol_error(prefix: str, rest: str) -> None:
    with contextlib.suppress(ProtocolError):  # anything else escaping fails the test
        assert isinstance(grbl.parse_line(prefix + rest), MESSAGE_TYPES)


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True))
def test_formatting_moves_gives_valid_lines_or_protocol_error(x: float, feed: float) -> None:
    try:
        line = grbl.gcode_move(x, feed)
    except ProtocolError:
        return
    data = grbl.encode_line(line)
    assert data.endswith(b"\n") and len(data) <= grbl.LINE_MAX_CHARS + 1
    assert b"e" not in data and b"-0.000 " not in data


def test_absurdly_long_line_is_discarded_with_bounded_memory() -> None:
    """8 MB without a newline arrive on a real tty; the link keeps at most a few kB of them."""
    master, slave = os.openpty()
    tty.setraw(slave)
    link = SerialLink(os.ttyname(slave), max_line_bytes=256)
    link.open()
    total = 8 << 20

    def flood() -> None:
        block = b"<Idle|MPos:" + b"9" * 65525
        for _ in range(total // len(block)):
            os.write(master, block)
        os.write(master, b"\r\nok\r\n")

    writer = threading.Thread(target=flood)
    errors, got = 0, list[bytes]()
    try:
        tracemalloc.start()
        writer.start()
        while not got:
            try:
                line = link.read_line(10.0)
            except ProtocolError:
                errors += 1
                continue
            assert line is not None
            got.append(line)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        writer.join()
    finally:
        link.close()
        os.close(master)
        os.close(slave)
    assert got == [b"ok"]
    assert errors == 1  # the one over-long line, reported once
    assert peak < 512 * 1024  # never the 8 MB
