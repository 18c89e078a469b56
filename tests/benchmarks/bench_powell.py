"""Powell's landmark minimisation compiled (pipeline.recon.powell) against scipy's Powell on the same
compiled energy (the former implementation, two starts). Prints JSON.
Run: ``.venv/bin/python tests/benchmarks/bench_powell.py [--seed 2] [--calls 50] [--reps 3] [--command-runs 0]``.

On one simulated session (0.1 mm depth noise, 1 px clicks, 0.3 mm wrinkle, as bench_reconstruction)
it records the landmark sets that registration hands `powell_landmarks` (MAP, landmarks alone, the
Kabsch cross-check's scalar weights; per side view), then reports per implementation: the mean time
per call over ``--calls`` calls cycling through those sets (warm: numba's compile and cache load
excluded), the largest rotation (rad) and centroid (mm) differences between them, the time of the
registration stage (`register`: landmarks + ICP, warm, median of ``--reps``), and the first calls in a
fresh process (numba's cache loaded; the import of scipy.optimize timed apart, and numba's start-up on
a process's first dispatch of any kernel, which registration pays either way), which is what the
command pays. ``--command-runs N`` also times `station reprocess` launch to exit N times per
implementation, alternating (the former one patched in), with the registration stage's time from
each run's report.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from reconstructed import registration_inputs  # noqa: E402

from pipeline.geometry import apply  # noqa: E402
from pipeline.recon import register as reg  # noqa: E402
from tests.powell_reference import scipy_powell_landmarks  # noqa: E402

F64 = np.ndarray


IMPLEMENTATIONS = {"compiled": reg.powell_landmarks, "scipy": scipy_powell_landmarks}

# a fresh interpreter's first calls (run in the repository); argv: implementation, the .npz of one landmark set.
# numba starts up (≈ 0.2 s) on the first dispatch of any kernel in a process: timed apart, on
# rotvec_matrix, as registration's other kernel would pay it anyway
FIRST_CALL = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np
from pipeline.recon import register
t1 = time.perf_counter()
if sys.argv[1] == "scipy":
    from tests.powell_reference import scipy_powell_landmarks as f
else:
    f = register.powell_landmarks
t2 = time.perf_counter()
d = np.load(sys.argv[2])
args = (d["src"], d["dst"], d["w"], d["prior"])
t3 = time.perf_counter()
register.rotvec_matrix(np.zeros(3))
t4 = time.perf_counter()
f(*args)
t5 = time.perf_counter()
f(*args)
t6 = time.perf_counter()
import pipeline.recon.run
print(json.dumps({"import_register_s": t1 - t0, "import_scipy_optimize_s": t2 - t1,
                  "numba_startup_ms": 1e3 * (t4 - t3), "first_call_ms": 1e3 * (t5 - t4),
                  "second_call_ms": 1e3 * (t6 - t5),
                  "scipy_optimize_loaded_by_recon_run": "scipy.optimize" in sys.modules}))
"""

# `station reprocess`, the former implementation patched in with argv[1] "scipy"; then the CLI's
# arguments. At exit, whether the command's process imported scipy.optimize (stderr's last line)
COMMAND = """
import atexit, sys
atexit.register(lambda: print("scipy.optimize" in sys.modules, file=sys.stderr))
if sys.argv[1] == "scipy":
    from tests.powell_reference import scipy_powell_landmarks
    from pipeline.recon import register
    register.powell_landmarks = scipy_powell_landmarks
from station.cli import main
sys.exit(main(sys.argv[2:]))
"""


def rotation_rad(A: F64, B: F64) -> float:
    """Angle (rad) of A·Bᵀ, from its skew part (arccos of the trace loses precision near 0)."""
    D = A[:3, :3] @ B[:3, :3].T
    s = 0.5 * np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    return float(np.arctan2(s, (np.trace(D) - 1.0) / 2.0))


def session_inputs(root: Path, seed: int) -> dict[str, Any]:
    """Stages 1–2 of a simulated session, as the pipeline runs them."""
    from pipeline.recon.run import ReconConfig
    from pipeline.session_format import read_session
    from simulator.sessions import write_simulated_session

    write_simulated_session(root, seed=seed, noise_sigma_mm=0.1, landmark_noise_px=1.0, wrinkle_depth_mm=0.3)
    cfg = ReconConfig()
    r = registration_inputs(read_session(root), cfg)
    return {"meshes": r.meshes, "landmarks": r.landmarks, "T0": r.T0, "K": r.K, "config": cfg.registration}


def record_sets(inp: dict[str, Any]) -> list[tuple[F64, F64, F64, F64]]:
    """The (src, dst, weights, prior) of every `powell_landmarks` call of the landmark registration."""
    sets: list[tuple[F64, F64, F64, F64]] = []
    inner = reg.powell_landmarks

    def recording(src: F64, dst: F64, w: F64 | None = None, prior: F64 | None = None) -> Any:
        sets.append((src.copy(), dst.copy(), np.ones(len(src)) if w is None else np.array(w),
                     np.zeros(6) if prior is None else np.array(prior)))
        return inner(src, dst, w, prior)

    reg.powell_landmarks = recording
    try:
        reg.register_landmarks(inp["meshes"], inp["landmarks"], inp["T0"], inp["config"])
    finally:
        reg.powell_landmarks = inner
    return sets


def per_call(sets: list[tuple[F64, F64, F64, F64]], calls: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, f in IMPLEMENTATIONS.items():
        for s in sets:  # warm: numba's compile / cache load, scipy's first use
            f(*s)
        t0 = time.perf_counter()
        for i in range(calls):
            f(*sets[i % len(sets)])
        out[f"{name}_ms_per_call"] = 1e3 * (time.perf_counter() - t0) / calls
        out[f"{name}_evaluations_per_call"] = float(np.mean([f(*s)[1]["evaluations"] for s in sets]))
    out["speedup"] = out["scipy_ms_per_call"] / out["compiled_ms_per_call"]
    rot, mm = [], []
    for s in sets:
        (Mc, ic), (Ms, i_s) = reg.powell_landmarks(*s), scipy_powell_landmarks(*s)
        assert ic["converged"] and i_s["converged"]
        c = s[0].mean(0)
        rot.append(rotation_rad(Mc, Ms))
        mm.append(float(np.linalg.norm(apply(Mc, c[None]) - apply(Ms, c[None]))))
    out["max_rotation_difference_rad"] = max(rot)
    out["max_centroid_difference_mm"] = max(mm)
    return out


def registration_stage(inp: dict[str, Any], reps: int) -> dict[str, Any]:
    """`register` (landmarks + joint ICP, the ICP views prepared beforehand as the pipeline does)."""
    views = {n: reg.prepare_icp_view(m, inp["config"]) for n, m in inp["meshes"].items()}
    out: dict[str, Any] = {}
    inner = reg.powell_landmarks
    for name, f in IMPLEMENTATIONS.items():
        reg.powell_landmarks = f
        try:
            times, lm_times = [], []
            for _ in range(reps + 1):  # the first run warms
                t0 = time.perf_counter()
                reg.register_landmarks(inp["meshes"], inp["landmarks"], inp["T0"], inp["config"])
                t1 = time.perf_counter()
                reg.register(inp["meshes"], inp["landmarks"], inp["T0"], inp["K"], inp["config"], views)
                times.append(time.perf_counter() - t1)
                lm_times.append(t1 - t0)
        finally:
            reg.powell_landmarks = inner
        out[f"{name}_register_s"] = float(np.median(times[1:]))
        out[f"{name}_landmark_registration_s"] = float(np.median(lm_times[1:]))
    return out


def first_call(sets: list[tuple[F64, F64, F64, F64]], tmp: Path) -> dict[str, Any]:
    """The first `powell_landmarks` call of a fresh interpreter (MAP set of the first side view)."""
    path = tmp / "set.npz"
    src, dst, w, prior = sets[0]
    np.savez(path, src=src, dst=dst, w=w, prior=prior)
    out: dict[str, Any] = {}
    for name in IMPLEMENTATIONS:
        r = subprocess.run([sys.executable, "-c", FIRST_CALL, name, str(path)], capture_output=True,
                           text=True, cwd=REPO, check=True)
        out[name] = json.loads(r.stdout)
    return out


def command(root: Path, tmp: Path, runs: int) -> dict[str, Any]:
    """`station reprocess` launch to exit, alternating the implementations."""
    wall: dict[str, list[float]] = {n: [] for n in IMPLEMENTATIONS}
    stage: dict[str, list[float]] = {n: [] for n in IMPLEMENTATIONS}
    loaded: dict[str, bool] = {}
    for i in range(runs):
        for name in IMPLEMENTATIONS:
            out = tmp / f"cmd-{name}-{i}"
            argv = [sys.executable, "-c", COMMAND, name, "reprocess", str(root), "--out", str(out),
                    "--no-cache"]
            t0 = time.perf_counter()
            r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=300)
            wall[name].append(time.perf_counter() - t0)
            if r.returncode != 0:
                raise SystemExit(f"station reprocess failed ({name}): {r.stderr.strip()}")
            stage[name].append(json.loads((out / "report.json").read_text())["times_s"]["registration"])
            loaded[name] = r.stderr.strip().splitlines()[-1] == "True"
    return {name: {"command_wall_s": wall[name], "command_wall_s_median": float(np.median(wall[name])),
                   "registration_stage_s": stage[name], "registration_stage_s_median": float(np.median(stage[name])),
                   "scipy_optimize_imported": loaded[name]}
            for name in IMPLEMENTATIONS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--command-runs", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        inp = session_inputs(tmp / "session", args.seed)
        sets = record_sets(inp)
        res: dict[str, Any] = {"seed": args.seed, "calls_per_session": len(sets),
                               "landmarks_per_set": [len(s[0]) for s in sets]}
        res["per_call"] = per_call(sets, args.calls)
        res["registration_stage_warm"] = registration_stage(inp, args.reps)
        res["fresh_process"] = first_call(sets, tmp)
        if args.command_runs:
            res["station_reprocess"] = command(tmp / "session", tmp, args.command_runs)
    json.dump(res, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
