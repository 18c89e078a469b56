"""A full or read-only disk during a capture: a clear error, everything captured kept, resumable.

The session lives on a real small tmpfs (ENOSPC when full) that is remounted read-only (EROFS).
Mounting needs root (CAP_SYS_ADMIN); without it the tests skip.
"""

from __future__ import annotations

import dataclasses
import io
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.session_format import read_session
from station.cmd_capture import run_capture
from station.config import StationConfig
from station.errors import StationError
from station.progress import OperatorUI

FAST = {"time_scale": 50.0}


pytestmark = pytest.mark.usefixtures("sim_head_cache")


def _mount(point: Path, options: str) -> None:
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], check=True,
                   capture_output=True, timeout=10)


def _remount(point: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(point)], check=True, capture_output=True, timeout=10)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    point = tmp_path / "disk"
    point.mkdir()
    try:
        _mount(point, "size=600k")
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc}); needs root")
    try:
        yield point
    finally:
        subprocess.run(["umount", "-l", str(point)], capture_output=True, timeout=10)


def cfg(**kw: object) -> StationConfig:
    return dataclasses.replace(StationConfig(settle_s=0.0, scanner_timeout_s=5.0), **kw)  # type: ignore[arg-type]


def quiet() -> OperatorUI:
    return OperatorUI(interactive=False, out=io.StringIO())


@pytest.mark.slow
def test_full_disk_keeps_what_was_captured_and_resumes(small_disk: Path) -> None:
    out = small_disk / "s"
    with pytest.raises(StationError) as info:
        run_capture(cfg(), out, simulate=True, sim_options=FAST, ui=quiet())
    msg = str(info.value)
    assert "the disk is full" in msg and f"station capture --resume {out}" in msg
    s = read_session(out, verify=True)  # intact, every checksum right
    kept = {v.id for v in s.accepted_views()}
    assert 1 <= len(kept) < 3 and "right45-1" in kept
    _remount(small_disk, "size=20m")  # the operator frees space
    res = run_capture(cfg(), out, simulate=True, resume=True, sim_options=FAST, ui=quiet())
    assert res.complete
    after = read_session(out, verify=True)
    assert kept <= {v.id for v in after.accepted_views()} and len(after.accepted_views()) == 3


@pytest.mark.slow
def test_read_only_disk_is_a_clear_error(small_disk: Path) -> None:
    _remount(small_disk, "size=20m")
    out = small_disk / "s"
    # The front view fails its gates (the subject moves), so the session stays incomplete.
    res = run_capture(cfg(max_retakes=0), out, simulate=True, sim_options={"scan_motion": {2: 4.0}, **FAST},
                      ui=quiet())
    assert res.missing == ["front"]
    _remount(small_disk, "ro")
    with pytest.raises(StationError, match="the disk is read-only.*--resume"):
        run_capture(cfg(), out, simulate=True, resume=True, sim_options=FAST, ui=quiet())
    assert {v.id for v in read_session(out).accepted_views()} == {"right45-1", "left45-1"}
    _remount(small_disk, "rw")
    assert run_capture(cfg(), out, simulate=True, resume=True, sim_options=FAST, ui=quiet()).complete
