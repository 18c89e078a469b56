"""ICP refinement variants on simulated subjects: pose errors against the truth and CPU time.
Prints JSON. Run: ``.venv/bin/python tests/benchmarks/bench_icp.py [--seeds 1 2 3] [--clean] [--rescans N]``.

Per subject it writes the benchmark's session (0.1 mm depth noise, spikes, 1 px clicks, 0.3 mm
wrinkle), runs stages 1–2 and the landmark registration as the pipeline does, and then the joint
ICP (stage 3) once per variant from the same landmark poses. ``--clean`` adds a noise-free,
spike-free session per subject: what is left there is the method's own bias (e.g. interpolation).
``--rescans N`` scans each subject N more times with other seeds for the random effects (depth
noise, spikes, clicks, pose jitter), same head: the spread of one subject's errors over noise.
Per side view (default variant) ``sliding``: the view↔reference block of the normal matrix with
rotations about the overlap's centroid (scaled by 50 mm, so both halves are in mm), its
max/min eigenvalue ratio, the share of the pose error along its weakest direction, and the
translation error at the overlap's centroid beside the one at the face point c.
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
from reconstructed import registration_inputs  # the script's folder is on sys.path
from scipy.spatial.transform import Rotation

from pipeline.geometry import invert
from pipeline.recon import evaluate as ev
from pipeline.recon.register import (
    RegistrationConfig,
    icp_joint,
    pair_correspondences,
    prepare_icp_view,
    register_landmarks,
)
from pipeline.recon.run import ReconConfig
from pipeline.session_format import read_session
from simulator.head import sample_identity
from simulator.sessions import write_simulated_session

BASE = RegistrationConfig()
DEFAULT = "default (inverse variance, quadric target, tukey)"
VARIANTS: dict[str, RegistrationConfig] = {
    DEFAULT: BASE,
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


CENTRE = np.array([0.0, 0.0, 900.0])  # the face point of bench_reconstruction (scanner frame, mm)


def sliding(meshes: dict[str, Any], T: dict[str, np.ndarray], Tt: dict[str, np.ndarray], K: Any,
            view: str) -> dict[str, float]:
    """How much of ``view``'s pose error T lies along the least constrained motion of its overlap
    with the front view (at the true relative pose): a slide on a nearly cylindrical cheek."""
    rc = RegistrationConfig()
    Ttrue = {v: T["front"] @ invert(Tt["front"]) @ Tt[v] for v in T}
    va, vb = prepare_icp_view(meshes[view], rc), prepare_icp_view(meshes["front"], rc)
    pm, _, n, w = pair_correspondences(va, vb, Ttrue[view], Ttrue["front"], K, 1, rc.icp_reject_min_mm, rc)
    c0 = pm.mean(axis=0)
    J = np.hstack([np.cross(pm - c0, n) / 50.0, n])  # rotation (rad) × 50 mm: motion at the overlap's radius
    evals, evecs = np.linalg.eigh(J.T @ (J * w[:, None]))
    D = T[view] @ invert(Ttrue[view])
    om = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    e = np.concatenate([om * 50.0, D[:3, :3] @ c0 + D[:3, 3] - c0])
    pc = (Ttrue[view] @ np.append(CENTRE, 1.0))[:3]
    return {"eigenvalue_ratio": float(evals[-1] / evals[0]),
            "error_share_weakest": float((evecs[:, 0] @ e) ** 2 / max(float(e @ e), 1e-30)),
            "translation_mm_at_overlap_centroid": float(np.linalg.norm(e[3:])),
            "translation_mm_at_c": float(np.linalg.norm(D[:3, :3] @ pc + D[:3, 3] - pc)),
            "c_to_overlap_centroid_mm": float(np.linalg.norm(pc - c0))}


def subject(root: Path, seed: int, clean: bool, identity_seed: int | None = None) -> dict[str, Any]:
    """All variants on one session; ``identity_seed``: the head of that subject (else ``seed``'s)."""
    ident = None if identity_seed is None else sample_identity(identity_seed)
    truth = write_simulated_session(root, seed=seed, noise_sigma_mm=0.0 if clean else 0.1, spikes=not clean,
                                    landmark_noise_px=1.0, wrinkle_depth_mm=0.3, identity=ident)
    cfg = ReconConfig()
    inp = registration_inputs(read_session(root), cfg)
    meshes, K = inp.meshes, inp.K
    T_lm = register_landmarks(meshes, inp.landmarks, inp.T0, cfg.registration)[0]
    Tt = {vid.rsplit("-", 1)[0]: invert(v.T_scanner_from_head) for vid, v in truth.views.items()}
    out: dict[str, Any] = {}
    for name, rc in VARIANTS.items():
        t0 = time.process_time()
        T, rep = icp_joint(meshes, T_lm, K, rc)
        cpu = time.process_time() - t0
        out[name] = {"cpu_s": cpu, "iterations": rep["iterations"],
                     "errors": ev.pose_errors(T, Tt, "front", CENTRE)}
        if name == DEFAULT:
            out[name]["sliding"] = {v: sliding(meshes, T, Tt, K, v) for v in T if v != "front"}
    return out


def spread(subs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per variant: worst and RMS errors over the side views of ``subs`` and the mean CPU."""
    summ: dict[str, Any] = {}
    for name in VARIANTS:
        e = np.array([[x["rotation_deg"], x["translation_mm"]] for s in subs for x in s[name]["errors"].values()])
        summ[name] = {"rotation_deg_max": float(e[:, 0].max()), "translation_mm_max": float(e[:, 1].max()),
                      "rotation_deg_rms": float(np.sqrt(np.mean(e[:, 0] ** 2))),
                      "translation_mm_rms": float(np.sqrt(np.mean(e[:, 1] ** 2))),
                      "cpu_s_mean": float(np.mean([s[name]["cpu_s"] for s in subs]))}
    return summ


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--clean", action="store_true", help="also noise-free, spike-free sessions")
    ap.add_argument("--rescans", type=int, default=0, help="rescans of each subject with other random effects")
    args = ap.parse_args()
    res: dict[str, Any] = {"subjects": {}, "summary": {}}
    rescans: dict[int, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for clean in (False, True) if args.clean else (False,):
                key = f"{seed}{'-clean' if clean else ''}"
                res["subjects"][key] = subject(Path(tmp) / key, seed, clean)
            # random-effect seeds 1000·seed + k: disjoint from the subject seeds and from each other
            rescans[seed] = [subject(Path(tmp) / f"{seed}-r{k}", 1000 * seed + k, False, identity_seed=seed)
                             for k in range(args.rescans)]
    for clean in (False, True) if args.clean else (False,):
        subs = [v for k, v in res["subjects"].items() if k.endswith("-clean") == clean]
        res["summary"]["noise_free" if clean else "noise_0.1mm"] = spread(subs)
    if args.rescans:
        res["rescans"] = {seed: {"summary": spread(r), "sliding_default": [x[DEFAULT]["sliding"]
                                                                          for x in r]}
                          for seed, r in rescans.items()}
    json.dump(res, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
