"""CPU time of the registration stage (stage 3) and its parts on one simulated subject. Prints JSON.
Run: ``.venv/bin/python tests/benchmarks/bench_registration.py [--seed 2] [--repeats 5] [--poses FILE]``.

Writes the session the speed figures use (0.1 mm depth noise, 1 px clicks, 0.3 mm wrinkle), runs
stages 1–2 as the pipeline does, then times (``time.process_time``: CPU, not wall, since the
machine is shared) each part ``--repeats`` times in this warm process: ``landmarks_3d`` of every
view, ``consensus_inliers`` of every side view, ``register_landmarks`` (and, for what the robust
reweighting costs, ``register_landmarks_no_reweighting``: ``landmark_loss`` "none"), ``prepare_icp_view``
of every view, ``icp_joint`` and the whole ``register`` as stage 3 calls it (views prepared inside).
Per part: min and median seconds. ``cold_first_call_s``: the first ``register`` of the process
(numba kernels loaded from their cache). ``poses``: the final poses (4×4 model_from_scanner), to
compare two versions (``--poses FILE`` writes them there as JSON as well).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from reconstructed import registration_inputs  # the script's folder is on sys.path

from pipeline.geometry import apply
from pipeline.recon.register import (
    consensus_inliers,
    icp_joint,
    landmarks_3d,
    prepare_icp_view,
    register,
    register_landmarks,
)
from pipeline.recon.run import ReconConfig
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session


def cpu(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    """Min and median CPU seconds of ``repeats`` calls of fn."""
    t = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        t.append(time.process_time() - t0)
    return {"min_s": float(np.min(t)), "median_s": float(np.median(t))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--poses", type=Path, default=None, help="also write the final poses here (JSON)")
    args = ap.parse_args()
    if args.repeats < 1:
        print("bench_registration: --repeats must be at least 1", file=sys.stderr)
        raise SystemExit(2)
    with tempfile.TemporaryDirectory() as tmp:
        write_simulated_session(Path(tmp) / "s", seed=args.seed, noise_sigma_mm=0.1, landmark_noise_px=1.0,
                                wrinkle_depth_mm=0.3)
        cfg = ReconConfig()
        inp = registration_inputs(read_session(Path(tmp) / "s"), cfg)
    meshes, lms, T0, K, rc = inp.meshes, inp.landmarks, inp.T0, inp.K, cfg.registration

    t0 = time.process_time()
    reg = register(meshes, lms, T0, K, rc, {n: prepare_icp_view(m, rc) for n, m in meshes.items()})
    cold = time.process_time() - t0

    def all_landmarks() -> None:
        for v in meshes:
            landmarks_3d(v, meshes[v], lms[v], [], rc.min_landmark_confidence, {}, rc.landmark_hole_fit_px, {}, {})

    lm3 = {v: landmarks_3d(v, meshes[v], lms[v], [], rc.min_landmark_confidence, {}, rc.landmark_hole_fit_px)
           for v in meshes}
    ref = rc.reference
    pairs = []
    for v in meshes:
        if v != ref:
            common = sorted(set(lm3[v]) & set(lm3[ref]))
            pairs.append((apply(T0[v], np.array([lm3[v][k] for k in common])),
                          apply(T0[ref], np.array([lm3[ref][k] for k in common]))))

    def all_consensus() -> None:
        for src, dst in pairs:
            consensus_inliers(src, dst, rc.landmark_reject_mm, rc.min_landmarks)

    prepared = {n: prepare_icp_view(m, rc) for n, m in meshes.items()}
    plain = dataclasses.replace(rc, landmark_loss="none")
    parts: dict[str, Any] = {
        "landmarks_3d_all_views": cpu(all_landmarks, args.repeats),
        "consensus_inliers_all_views": cpu(all_consensus, args.repeats),
        "register_landmarks": cpu(lambda: register_landmarks(meshes, lms, T0, rc), args.repeats),
        "register_landmarks_no_reweighting": cpu(lambda: register_landmarks(meshes, lms, T0, plain), args.repeats),
        "prepare_icp_view_all_views": cpu(lambda: [prepare_icp_view(m, rc) for m in meshes.values()], args.repeats),
        "icp_joint": cpu(lambda: icp_joint(meshes, reg.T_landmark, K, rc, prepared), args.repeats),
        "register_stage": cpu(lambda: register(meshes, lms, T0, K, rc,
                                               {n: prepare_icp_view(m, rc) for n, m in meshes.items()}),
                              args.repeats),
    }
    poses = {v: np.asarray(T).tolist() for v, T in reg.T_final.items()}
    if args.poses is not None:
        lm_poses = {v: np.asarray(T).tolist() for v, T in reg.T_landmark.items()}
        args.poses.write_text(json.dumps({"T_final": poses, "T_landmark": lm_poses}))
    out = {"seed": args.seed, "repeats": args.repeats, "cold_first_call_s": cold, "parts_cpu": parts,
           "landmark_counts": {v: len(p) for v, p in lm3.items()},
           "icp_iterations": reg.report["icp"]["iterations"], "poses": poses}  # type: ignore[index]
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
