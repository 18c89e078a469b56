"""Operator-facing output: messages, prompts, and a progress line for any step longer than a second."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

from rich.console import Console

SHOW_AFTER_S = 1.0


class OperatorUI:
    """Talks to the operator (and through them to the subject) on a terminal.

    ``interactive`` sessions wait for Enter before each view and ask for accept/retake after
    it; non-interactive ones (scripts, CI) never read input.
    """

    def __init__(self, interactive: bool, out: TextIO | None = None, inp: TextIO | None = None) -> None:
        self.interactive = interactive
        self.console = Console(file=out or sys.stdout, highlight=False, soft_wrap=True)
        self._in = inp or sys.stdin

    def say(self, text: str) -> None:
        """A plain line for the operator."""
        self.console.print(text, markup=False)

    def tell_subject(self, text: str) -> None:
        """What the operator should tell the subject, shown distinctly."""
        self.console.print(f"  [bold]Tell the subject:[/bold] {text}")

    def ask(self, prompt: str, choices: tuple[str, ...], default: str) -> str:
        """One-letter choice; non-interactive sessions take ``default`` without reading input."""
        if not self.interactive:
            return default
        while True:
            self.console.print(f"{prompt} [{'/'.join(choices)}] (default {default}): ", end="", markup=False)
            line = self._in.readline()
            if line == "":  # end of input: nothing more will come, take the default
                self.console.print("", markup=False)
                return default
            answer = line.strip().lower() or default
            if answer in choices:
                return answer
            self.console.print(f"  please answer one of {', '.join(choices)}", markup=False)

    def wait_ready(self, prompt: str) -> bool:
        """Wait for Enter (interactive only); False when the operator typed q to stop."""
        if not self.interactive:
            return True
        self.console.print(f"{prompt} — press Enter to start, q to stop: ", end="", markup=False)
        line = self._in.readline()
        return line.strip().lower() != "q"

    @contextmanager
    def step(self, text: str) -> Iterator[None]:
        """Run a step; if it takes longer than a second, show a live spinner with elapsed time.

        On a terminal the spinner is animated; otherwise one line "text … (still running)"
        is printed once, and the step's duration is printed when it ends.
        """
        done = threading.Event()
        shown = threading.Event()
        start = time.monotonic()
        status_box: list[object] = []

        def watch() -> None:
            if done.wait(SHOW_AFTER_S):
                return
            shown.set()
            if self.console.is_terminal:
                st = self.console.status(f"{text} …", spinner="dots")
                st.start()
                status_box.append(st)
                while not done.wait(0.2):
                    st.update(f"{text} … {time.monotonic() - start:.1f} s")
            else:
                self.console.print(f"  {text} …", markup=False)

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        try:
            yield
        finally:
            done.set()
            t.join()
            for st in status_box:
                st.stop()  # type: ignore[attr-defined]
            if shown.is_set():
                self.console.print(f"  {text}: done in {time.monotonic() - start:.1f} s", markup=False)
