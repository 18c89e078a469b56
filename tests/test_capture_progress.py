"""Operator output: a step longer than a second shows progress; a short one prints nothing extra."""

from __future__ import annotations

import io
import time

from station.progress import OperatorUI


def test_long_step_shows_progress_and_short_step_does_not() -> None:
    out = io.StringIO()
    ui = OperatorUI(interactive=False, out=out)
    with ui.step("Quick thing"):
        time.sleep(0.05)
    assert out.getvalue() == ""
    with ui.step("Turning the table to +45°"):
        time.sleep(1.2)
    text = out.getvalue()
    assert "Turning the table to +45° …" in text and "Turning the table to +45°: done in 1." in text


def test_non_interactive_never_reads_input_and_interactive_takes_answers() -> None:
    quiet = OperatorUI(interactive=False, out=io.StringIO(), inp=io.StringIO("r\n"))
    assert quiet.ask("Accept?", ("a", "r"), "a") == "a" and quiet.wait_ready("Ready?")
    ui = OperatorUI(interactive=True, out=io.StringIO(), inp=io.StringIO("x\nr\n\nq\n"))
    assert ui.ask("Accept?", ("a", "r"), "a") == "r"  # "x" is refused and asked again
    assert ui.wait_ready("Ready?") is True
    assert ui.wait_ready("Ready?") is False  # q stops
    assert ui.ask("Accept?", ("a", "r"), "a") == "a"  # end of input: the default
