"""ICP refinement variants on simulated subjects: pose errors against the truth and CPU time.
Prints JSON. Run: ``.venv/bin/python tests/benchmarks/bench_icp.py [--seeds 1 2 3] [--clean]``.

Per subject it writes the benchmark's session (0.1 mm depth noise, spikes, 1 px clicks, 0.3 mm
wrinkle), runs stages 1–2 and the landmark registration as the pipeline does, and then the joint
ICP (stage 3) once per variant from the same landmark poses. ``--clean`` adds a noise-free,
spike-free session per subject: what is left there is the method's own bias (e.g. interpolation).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.geometry import T_scanner_from_model, invert
from pipeline.recon import evaluate as ev
from pipeline.recon.rangemesh import range_to_mesh
from pipeline.recon.register import RegistrationConfig, icp_joint, register_landmarks
from pipeline.recon.run import ReconConfig, load_views
from pipeline.recon.spikes import remove_spikes
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session

BASE = RegistrationConfig()
VARIANTS: dict[str, RegistrationConfig] = {
    "default (inverse variance, quadric target, tukey)": BASE,
    "confidence weights, sample target, huber 2.5": dataclasses.replace(
        BASE, icp_weights="confidence", icp_target="samples", icp_loss="huber", icp_loss_c=2.5),
    "inverse variance, sample target": dataclasses.replace(BASE, icp_target="samples"),
    "inverse variance, samples moved onto their quadric, bilinear": dataclasses.replace(
        BASE, icp_target="grid_quadric"),
    "confidence weights": dataclasses.replace(BASE, icp_weights="confidence"),
    "huber 2.5": dataclasses.replace(BASE, icp_loss="huber", icp_loss_c=2.5),
    "cauchy 2.385": dataclasses.replace(BASE, icp_loss="cauchy", icp_loss_c=2.385),
    "edge trim 2 px": dataclasses.replace(BASE, icp_edge_px=2.0),
    "fit radius 3 px": dataclasses.replace(BASE, icp_fit_radius_px=3),
}


def subject(root: Path, seed: int, clean: bool) -> dict[str, Any]:
    truth = write_simulated_session(root, seed=seed, noise_sigma_mm=0.0 if clean else 0.1, spikes=not clean,
                                    landmark_noise_px=1.0, wrinkle_depth_mm=0.3)
    s = read_session(root)
    cfg = ReconConfig()
    views = load_views(s, cfg)
    K, cal = s.calibration.range_intrinsics, s.calibration
    meshes = {v.name: remove_spikes(range_to_mesh(v.range_mm, K, cfg.range_mesh), cfg.range_mesh, cfg.spikes).mesh
              for v in views}
    T0 = {v.name: invert(T_scanner_from_model(v.angle_deg, np.asarray(cal.axis_point_mm),
                                                np.asarray(cal.axis_direction))) for v in views}
    T_lm = register_landmarks(meshes, {v.name: v.landmarks for v in views}, T0, cfg.registration)[0]
    Tt = {vid.rsplit("-", 1)[0]: invert(v.T_scanner_from_head) for vid, v in truth.views.items()}
    out: dict[str, Any] = {}
    for name, rc in VARIANTS.items():
        t0 = time.process_time()
        T, rep = icp_joint(meshes, T_lm, K, rc)
        cpu = time.process_time() - t0
        out[name] = {"cpu_s": cpu, "iterations": rep["iterations"],
                     "errors": ev.pose_errors(T, Tt, "front", np.array([0.0, 0.0, 900.0]))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--clean", action="store_true", help="also noise-free, spike-free sessions")
    args = ap.parse_args()
    res: dict[str, Any] = {"subjects": {}, "summary": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for clean in (False, True) if args.clean else (False,):
                key = f"{seed}{'-clean' if clean else ''}"
                res["subjects"][key] = subject(Path(tmp) / key, seed, clean)
    for clean in (False, True) if args.clean else (False,):
        subs = [v for k, v in res["subjects"].items() if k.endswith("-clean") == clean]
        summ: dict[str, Any] = {}
        for name in VARIANTS:
            e = np.array([[x["rotation_deg"], x["translation_mm"]] for s in subs for x in s[name]["errors"].values()])
            summ[name] = {"rotation_deg_max": float(e[:, 0].max()), "translation_mm_max": float(e[:, 1].max()),
                          "rotation_deg_rms": float(np.sqrt(np.mean(e[:, 0] ** 2))),
                          "translation_mm_rms": float(np.sqrt(np.mean(e[:, 1] ** 2))),
                          "cpu_s_mean": float(np.mean([s[name]["cpu_s"] for s in subs]))}
        res["summary"]["noise_free" if clean else "noise_0.1mm"] = summ
    json.dump(res, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
