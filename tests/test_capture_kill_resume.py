"""SIGKILL the capture process at random moments, many times, and resume: nothing lost, nothing doubled.

Each run is the real ``station capture --simulate`` subprocess (pyusb-backend scanner emulator,
pty GRBL emulator). After every kill the session on disk must read back with every checksum
verified, and every view accepted before must still be there, byte for byte.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.session_format import MANIFEST, read_session
from station.sim_rig import CACHE_ENV

REPO = Path(__file__).resolve().parents[1]
KILLS = 8
SEED = 20261213
PLAN = ["right45", "front", "left45"]


def accepted_files(root: Path) -> dict[str, tuple[str, str, str]]:
    """view id → (name, range sha256, rgb sha256) of every accepted view; verifies all checksums."""
    s = read_session(root, verify=True)
    names = [v.name for v in s.accepted_views()]
    assert len(names) == len(set(names)), f"a view is accepted twice: {names}"
    ids = [v.id for v in s.views]
    assert len(ids) == len(set(ids))
    return {v.id: (v.name, s.file_sha256(v.range_file), s.file_sha256(v.rgb_file)) for v in s.accepted_views()}


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    cfg = tmp_path / "station.json"
    cfg.write_text(json.dumps({"settle_s": 0.0, "scanner_timeout_s": 5.0}))
    env = {**os.environ, "PYTHONPATH": str(REPO), CACHE_ENV: str(tmp_path / "sim-cache")}
    base = [sys.executable, "-m", "station", "capture", "--simulate", "--non-interactive",
            "--config", str(cfg), "--time-scale", "50"]
    # Build the virtual head once so kills land in the session, not in start-up.
    warm = subprocess.run([*base, "--out", str(tmp_path / "warm"), "--views", "front"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert warm.returncode == 0, warm.stderr

    kills = 0
    sessions = 0
    log: list[str] = []
    while kills < KILLS:
        root = tmp_path / f"s{sessions}"
        sessions += 1
        seen: dict[str, tuple[str, str, str]] = {}
        while True:
            resume = (root / MANIFEST).is_file()
            p = subprocess.Popen([*base, "--resume" if resume else "--out", str(root)], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            # Start-up takes about a second, then each missing view about one more.
            missing = len(PLAN) - len(seen)
            delay = rng.uniform(0.8, 1.8 + 1.0 * missing) if kills < KILLS and missing else None
            if delay is not None:
                try:
                    p.wait(timeout=delay)
                except subprocess.TimeoutExpired:
                    p.send_signal(signal.SIGKILL)
                    p.wait()
                    kills += 1
                    log.append(f"{root.name}: killed after {delay:.2f} s")
            if p.returncode != -signal.SIGKILL:
                rc = p.wait(timeout=120)
                err = p.stderr.read() if p.stderr else ""
                assert rc == 0, err
            if p.stderr:
                p.stderr.close()
            if (root / MANIFEST).is_file():
                now = accepted_files(root)
                for vid, files in seen.items():
                    assert now.get(vid) == files, f"{vid} was lost or changed after: {log[-1]}"
                seen = now
                if p.returncode == -signal.SIGKILL:
                    log[-1] += f": accepted {sorted(now)}"
            if p.returncode == 0:
                break
        s = read_session(root, verify=True)
        assert s.manifest["state"] == "complete"
        assert sorted(v.name for v in s.accepted_views()) == sorted(PLAN)
        # Partial writes left by a kill (folders the manifest does not list) never count.
        for w in s.warnings:
            assert "is not listed in the manifest and is ignored" in w
        log.append(f"{root.name}: complete with {[v.id for v in s.views]}")
    assert kills == KILLS
    print("\n".join(log))  # shown with -s: where each kill landed
