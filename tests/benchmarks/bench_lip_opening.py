"""How the topological lip cut opens the mouth: per real reconstruction (simulated session → pipeline.recon,
default simulation size) the lip chain, AU26 (jaw drop) run to equilibrium, how far the lips part
(upper_lip_mid − lower_lip_mid along the face y axis, mm), the widest gap between the two copies of a
slit vertex, and the render-mesh triangles that straddle the slit (the render mesh is not cut) with
their longest edge at rest and open. Also AU26 on the small test face. Prints JSON.

    python tests/benchmarks/bench_lip_opening.py [--seeds 1,2,3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.anim.animate import prepare_simulation  # noqa: E402
from pipeline.anim.face import Face, build_face  # noqa: E402
from pipeline.anim.facs import controls_from_aus  # noqa: E402
from pipeline.anim.simulate import RunResult, run_to_equilibrium  # noqa: E402
from pipeline.face_model import load_face_model  # noqa: E402
from pipeline.recon.run import reconstruct  # noqa: E402
from pipeline.session_format import read_session  # noqa: E402
from simulator.sessions import write_simulated_session  # noqa: E402
from tests.test_anim_fixtures import small_face  # noqa: E402


def _au26(face: Face, landmarks: Callable[[np.ndarray], np.ndarray]
          ) -> tuple[RunResult, dict[str, float | int | bool]]:
    """AU26 to equilibrium; ``landmarks(x)`` gives the landmarks (face.landmark_names order) at x."""
    act, jaw = controls_from_aus({26: 1.0})
    res = run_to_equilibrium(face, act, jaw, max_steps=240)
    names = list(face.landmark_names)
    cut = face.lip_cut
    gap = np.linalg.norm(res.x[np.arange(cut.n_uncut, face.skin.nv)] - res.x[cut.chain[1:-1]], axis=1)
    d = (landmarks(res.x) - landmarks(face.skin.rest)) @ face.frame.R()
    up, low = d[names.index("upper_lip_mid")], d[names.index("lower_lip_mid")]
    return res, {"lips_part_mm": round(float(up[1] - low[1]), 2), "lower_lip_drop_mm": round(float(-low[1]), 2),
                 "slit_gap_max_mm": round(float(gap.max()), 2), "steps": res.steps,
                 "at_equilibrium": res.at_equilibrium, "inverted": res.inverted,
                 "max_displacement_mm": round(res.max_displacement_mm, 2)}


def _longest_edge(p: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Longest edge (M,) mm of triangles f (M, 3) at vertex positions p."""
    out: np.ndarray = np.linalg.norm(p[f] - p[np.roll(f, 1, axis=1)], axis=2).max(1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1,2,3")
    args = ap.parse_args()
    out: dict[str, object] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            write_simulated_session(root / "session", seed=seed)
            reconstruct(read_session(root / "session"), root / "model")
            model = load_face_model(root / "model")
            t0 = time.perf_counter()
            sim = prepare_simulation(model)
            face = sim.face
            build_s = time.perf_counter() - t0
            res, row = _au26(face, sim.landmark_positions)
            sides = face.point_sides(model.vertices)[model.faces]
            straddle = (sides.max(1) > 0) & (sides.min(1) < 0)
            opened = sim.render_positions(res.x)
            out[f"seed_{seed}"] = {
                "triangles": len(face.skin.surface_faces), "chain_vertices": len(face.lip_cut.chain),
                "slit_copies": face.skin.nv - face.lip_cut.n_uncut,
                "build_and_bind_s": round(build_s, 2), "au26": row,
                "render_triangles_straddling": int(straddle.sum()), "render_triangles": len(model.faces),
                "straddling_longest_edge_median_mm": {
                    "rest": round(float(np.median(_longest_edge(model.vertices, model.faces[straddle]))), 2),
                    "au26": round(float(np.median(_longest_edge(opened, model.faces[straddle]))), 2)}}
            print(json.dumps({f"seed_{seed}": out[f"seed_{seed}"]}), file=sys.stderr, flush=True)
    v, f, lm, _ = small_face(False, 1500)
    face = build_face(v, f, lm)
    out["small_test_face"] = _au26(face, face.landmark_positions)[1]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
