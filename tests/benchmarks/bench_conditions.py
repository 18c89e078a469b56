"""The reconstruction's accuracy over capture conditions: how its figures move away from the
benchmark's session (0.1 mm depth noise at 1000 mm, the turntable axis at 1000 mm, a 24° field of
view, three views, 1 px clicks, no head motion, the true calibration) when one of them changes.
Prints JSON. Run: ``.venv/bin/python tests/benchmarks/bench_conditions.py [--seeds 201 202]
[--conditions base axis1300 …] [--no-rescan]``.

Each condition changes one thing (a condition's focus follows its axis distance, as the station's
focus gate asks). Per condition and subject: the worst view's landmark and ICP pose errors
(translation taken at the face: 100 mm in front of the axis), the merged face's RMS and p99 and the
filled patches' RMS against the truth, interior holes, the spike figures, the texture's worst PSNR,
and the in-process `reconstruct` time; ``worst`` is the worst over the subjects. Subjects 201 and
up were never used to choose a method or threshold. Each view has its re-scan, as the station takes
it (``--no-rescan``: single scans).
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

from bench_reconstruction import accuracy  # the script's folder is on sys.path

from pipeline.recon.run import ReconConfig, reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session

FIVE_VIEWS = (("right45", 45.0), ("right20", 20.0), ("front", 0.0), ("left20", -20.0), ("left45", -45.0))

CONDITIONS: dict[str, dict[str, Any]] = {
    "base": {},
    "noise_0.2mm": {"noise_sigma_mm": 0.2},
    "noise_0.3mm": {"noise_sigma_mm": 0.3},
    "axis_750mm": {"axis_distance_mm": 750.0, "settings": {"focus_mm": 750.0}},
    "axis_1300mm": {"axis_distance_mm": 1300.0, "settings": {"focus_mm": 1300.0}},
    "fov_18deg": {"settings": {"fov_deg": 18.0}},
    "fov_20deg": {"settings": {"fov_deg": 20.0}},
    "fov_30deg": {"settings": {"fov_deg": 30.0}},
    "five_views": {"views": FIVE_VIEWS},
    "motion_3mm_2deg": {"motion_mm": 3.0, "motion_deg": 2.0},
    "nominal_calibration": {"calibration_error": 1.0, "nominal_calibration": True},
    "clicks_3px": {"landmark_noise_px": 3.0},
    "no_spikes": {"spikes": False},
}

WORST_KEYS = ("landmark_rotation_deg", "landmark_translation_mm", "icp_rotation_deg", "icp_translation_mm",
              "merged_rms_mm", "merged_p99_mm", "filled_rms_mm", "interior_holes", "spikes_good_removed",
              "face_triangles_untextured", "wall_s")


def run_condition(name: str, seed: int, work: Path, rescan: bool = True) -> dict[str, Any]:
    """One subject under one condition: write the session, reconstruct it, score it."""
    kw: dict[str, Any] = {"noise_sigma_mm": 0.1, "landmark_noise_px": 1.0, "wrinkle_depth_mm": 0.3,
                          **CONDITIONS[name]}
    root = work / f"{name}-{seed}"
    truth = write_simulated_session(root, seed=seed, rescan=rescan, **kw)
    cfg = ReconConfig(report_images=False, reduction_figures=False)
    if "views" in kw:
        cfg = dataclasses.replace(cfg, views=tuple(v for v, _ in kw["views"]))
    t0 = time.perf_counter()
    res = reconstruct(read_session(root), work / f"{name}-{seed}-out", cfg, use_cache=False)
    wall = time.perf_counter() - t0
    a = accuracy(res, truth, root, face_depth_mm=kw.get("axis_distance_mm", 1000.0) - 100.0)
    lm, icp, sp = a["landmark_registration"], a["icp_registration"], a["spikes"]
    return {
        "landmark_rotation_deg": max(v["rotation_deg"] for v in lm.values()),
        "landmark_translation_mm": max(v["translation_mm"] for v in lm.values()),
        "icp_rotation_deg": max(v["rotation_deg"] for v in icp.values()),
        "icp_translation_mm": max(v["translation_mm"] for v in icp.values()),
        "merged_rms_mm": a["merged_face"]["rms_mm"], "merged_p99_mm": a["merged_face"]["p99_mm"],
        "filled_rms_mm": a["filled_patches"]["rms_mm"], "interior_holes": a["interior_holes"],
        "spikes_injected": sp["injected"],
        "spikes_removed": sp["removed_fraction"] if sp["injected"] else None,
        "spikes_good_removed": sp["good_removed_fraction"],
        "texture_psnr_min_db": min(v["psnr_lit_db"] for v in a["texture"].values() if isinstance(v, dict)),
        "face_triangles_untextured": a["texture"]["face_triangles_inpainted"],
        "vertices": len(res.model.vertices), "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[201, 202])
    ap.add_argument("--conditions", nargs="+", choices=sorted(CONDITIONS), default=list(CONDITIONS))
    ap.add_argument("--no-rescan", action="store_true", help="single scans (no view keeps its re-scan)")
    args = ap.parse_args()
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.conditions:
            subs = {str(s): run_condition(name, s, Path(tmp), not args.no_rescan) for s in args.seeds}
            worst = {k: max(v[k] for v in subs.values()) for k in WORST_KEYS}
            rem = [v["spikes_removed"] for v in subs.values() if v["spikes_removed"] is not None]
            worst["spikes_removed"] = min(rem) if rem else None
            worst["texture_psnr_min_db"] = min(v["texture_psnr_min_db"] for v in subs.values())
            out[name] = {"subjects": subs, "worst": worst}
            print(f"{name}: done", file=sys.stderr, flush=True)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
