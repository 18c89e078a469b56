"""Wall time and peak memory of the whole `station reprocess` command, launch to exit, on the
benchmark's sessions (bench_reconstruction.benchmark_session: 0.1 mm depth noise, spikes, 1 px
clicks, 0.3 mm wrinkle), with the kernels built ahead of time and, alternating run by run on the same
session, with numba's JIT (``FACE_RECON_JIT=1``, its cache filled), so that the machine's drift over
the series falls on both alike; or (``--compare rescan``) with the views' re-scans used and, alternating,
not used (``{"rescan": {"enabled": false}}``); or (``--compare landmarks``) with the landmarks'
robust reweighting and, alternating, without it and with the former 0.3 mm floor
(``{"registration": {"landmark_loss": "none", "landmark_floor_mm": 0.3}}``); or (``--compare doubtful``)
with the spike stage's doubtful samples resampled and used in the hole filling and, alternating, not
(``{"edit": {"doubtful_data_weight": 0}}``); the last three with the built kernels. Prints JSON.
Run: ``.venv/bin/python tests/benchmarks/bench_reprocess_command.py [--seeds 101 102 …] [--repeats 2]
[--compare jit|rescan|landmarks|doubtful]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_reconstruction import benchmark_session  # the script's folder is on sys.path

from pipeline.recon import compiled

Mode = tuple[dict[str, str], list[str]]  # extra environment, extra command arguments


def comparisons(work: Path) -> dict[str, dict[str, Mode]]:
    """The two modes of each comparison: the first is the default command."""
    single = work / "single-scan.json"
    single.write_text(json.dumps({"rescan": {"enabled": False}}))
    plain = work / "plain-landmarks.json"
    plain.write_text(json.dumps({"registration": {"landmark_loss": "none", "landmark_floor_mm": 0.3}}))
    no_doubtful = work / "no-doubtful.json"
    no_doubtful.write_text(json.dumps({"edit": {"doubtful_data_weight": 0.0}}))
    return {"jit": {"built": ({}, []), "jit": ({compiled.FORCE_JIT: "1"}, [])},
            "rescan": {"rescan": ({}, []), "single": ({}, ["--config", str(single)])},
            "landmarks": {"robust": ({}, []), "plain": ({}, ["--config", str(plain)])},
            "doubtful": {"doubtful": ({}, []), "none": ({}, ["--config", str(no_doubtful)])}}


def run_command(session: Path, out: Path, mode: Mode) -> tuple[float, float]:
    """(wall s, peak RSS MB) of one `station reprocess --no-cache` in a child process."""
    env, extra = mode
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-m", "station", "reprocess", str(session), "--out", str(out),
                              "--no-cache", *extra], stdout=subprocess.DEVNULL, stderr=err,
                             env={**os.environ, **env})
        _, status, usage = os.wait4(p.pid, 0)  # this child's own rusage
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            err.seek(0)
            raise SystemExit(f"station reprocess failed on {session}: {err.read().decode().strip()}")
    return wall, usage.ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--repeats", type=int, default=2, help="runs per mode and subject")
    ap.add_argument("--compare", choices=("jit", "rescan", "landmarks", "doubtful"), default="jit",
                    help="built kernels against the JIT, the re-scans used against not used, the "
                         "landmarks' robust reweighting against none, or the doubtful samples used in "
                         "the hole filling against not")
    args = ap.parse_args()
    if compiled.status()[1]:
        raise SystemExit("the kernels are not built for this source: python -m pipeline.recon.build_kernels")
    subjects: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        modes = comparisons(work)[args.compare]
        for seed in args.seeds:
            root = work / f"s{seed}"
            benchmark_session(root, seed)
            times: dict[str, list[float]] = {m: [] for m in modes}
            peaks: dict[str, list[float]] = {m: [] for m in modes}
            for _ in range(args.repeats):
                for mode, how in modes.items():
                    wall, peak = run_command(root, work / f"out-{seed}-{mode}", how)
                    times[mode].append(wall)
                    peaks[mode].append(peak)
            subjects[str(seed)] = {**{f"{m}_wall_s": t for m, t in times.items()},
                                   **{f"{m}_peak_mb": max(p) for m, p in peaks.items()}}
            print(f"subject {seed}: " + ", ".join(f"{m} {min(t):.2f} s" for m, t in times.items()),
                  file=sys.stderr, flush=True)
    first, second = modes
    a = [min(s[f"{first}_wall_s"]) for s in subjects.values()]
    b = [min(s[f"{second}_wall_s"]) for s in subjects.values()]
    gain = [y - x for x, y in zip(a, b, strict=True)]  # what the first mode saves over the second
    summary: dict[str, Any] = {"subjects": len(subjects), "gain_s_median": float(np.median(gain)),
                               "gain_s_min_max": [min(gain), max(gain)]}
    for m in modes:
        best = [min(s[f"{m}_wall_s"]) for s in subjects.values()]
        summary.update({f"{m}_wall_s_min_max": [min(best), max(best)],
                        f"{m}_runs_at_most_5_s": sum(t <= 5.0 for s in subjects.values() for t in s[f"{m}_wall_s"]),
                        f"{m}_runs": sum(len(s[f"{m}_wall_s"]) for s in subjects.values()),
                        f"{m}_peak_mb_max": max(s[f"{m}_peak_mb"] for s in subjects.values())})
    json.dump({"subjects": subjects, "summary": summary}, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
