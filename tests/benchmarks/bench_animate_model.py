"""Time of animate_model (what `station demo` runs after reconstruction) on a real reconstruction output.

Writes a simulated session (seed 1), reconstructs it (pipeline.recon), then animates the six basic
expressions on the default simulation mesh (animate.SIM_ELEMENTS triangles) with renders, and prints
JSON: stage times, mesh sizes, per-expression steps / equilibrium / seconds, the lip-corner and brow
landmark motions (mm, model frame: X subject's left, Y up, Z towards the viewer) and the largest
render-vertex motion.

    python tests/benchmarks/bench_animate_model.py [--sim-elements N] [--expressions a,b] [--max-steps N]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from pipeline.anim.animate import SIM_ELEMENTS, animate_model
from pipeline.anim.facs import ALL_BASIC
from pipeline.recon.run import reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session

WATCH = ("left_mouth_corner", "right_mouth_corner", "left_brow_inner", "right_brow_inner",
         "left_brow_outer", "right_brow_outer", "upper_lip_mid", "lower_lip_mid")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sim-elements", type=int, default=SIM_ELEMENTS)
    ap.add_argument("--expressions", default=",".join(ALL_BASIC))
    ap.add_argument("--max-steps", type=int, default=240)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_simulated_session(root / "session", seed=1)
        t1 = time.perf_counter()
        reconstruct(read_session(root / "session"), root / "model", use_cache=False)
        t2 = time.perf_counter()
        s = animate_model(root / "model", root / "animation", tuple(args.expressions.split(",")),
                          max_steps=args.max_steps, sim_elements=args.sim_elements)
        t3 = time.perf_counter()
    report = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2)},
        "times_s": {"simulated_session": round(t1 - t0, 2), "reconstruction": round(t2 - t1, 2),
                    "animate_model": round(t3 - t2, 2)},
        "render_mesh": s["render_mesh"], "simulation_mesh": s["simulation_mesh"],
        "nodes": s["nodes"], "springs": s["springs"], "embedding": s["embedding"], "build_s": s["build_s"],
        "max_steps": args.max_steps,
        "expressions": {n: {"steps": e["steps"], "at_equilibrium": e["at_equilibrium"], "seconds": e["seconds"],
                            "max_node_displacement_mm": e["max_displacement_mm"],
                            "max_render_displacement_mm": e["max_render_displacement_mm"],
                            "inverted_elements": e["inverted_elements"],
                            "landmark_displacement_mm": {k: v for k, v in e["landmark_displacement_mm"].items()
                                                         if k in WATCH}}
                        for n, e in s["expressions"].items()},
        "files": s["files"],
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
