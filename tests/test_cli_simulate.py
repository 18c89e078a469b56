"""`station simulate` serves both emulators to the real drivers from a separate process."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.scanner import Scanner
from drivers.turntable import Turntable
from station.cli import main


@pytest.mark.slow
def test_simulate_serves_scanner_and_turntable_until_stopped() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "station", "simulate", "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
        scanner_uri = re.search(r"(tcp://\S+)", lines[0])
        port = re.search(r"turntable: (\S+)", lines[1])
        assert scanner_uri and port, lines
        with Turntable.open(port.group(1)) as table:
            table.zero()
            assert table.move_to(45.0) == pytest.approx(45.0, abs=0.02)
        with Scanner.open(scanner_uri.group(1)) as scanner:
            assert scanner.identify().serial
            result = scanner.scan()
        depth = result.range.mm()
        assert depth.shape == (200, 200) and np.isfinite(depth).mean() > 0.05
        assert result.rgb.pixels.shape == (400, 400, 3)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "simulated devices stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_simulate_preview_writes_a_gallery(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--preview", str(tmp_path), "--subjects", "1"]) == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    for view in ("right45", "front", "left45"):
        assert f"seed0-{view}-range.png" in names and f"seed0-{view}-rgb.png" in names
    assert "wrote" in capsys.readouterr().out


def test_simulate_rejects_a_busy_port() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "station", "simulate", "--port", str(busy), "--duration", "1"],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "choose another --port" in r.stderr and "Traceback" not in r.stderr
