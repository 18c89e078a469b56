"""What the inversion guard does not cover: on a real reconstruction (seed 1, default simulation size),
the tissue elements the solver neither guards nor counts (a corner under the quality floor at rest;
since the topological lip cut nothing valid is exempt, so that is the whole of it), and how many of them end
each basic expression with a corner tetrahedron whose volume changed sign from rest; also the sign
flips over all elements and the build time of the skin lattice (the fold and quality repair). Prints JSON.

    python tests/benchmarks/bench_unguarded_elements.py [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import pipeline.anim.face as face_module  # noqa: E402
from pipeline.anim.animate import prepare_simulation  # noqa: E402
from pipeline.anim.dynamics import corner_tets, guarded_elements  # noqa: E402
from pipeline.anim.facs import BASIC_EXPRESSIONS, controls_from_aus  # noqa: E402
from pipeline.anim.simulate import run_to_equilibrium  # noqa: E402
from pipeline.anim.skin import CORNER_QUALITY, Skin, build_skin, corner_quality, tet_volumes  # noqa: E402
from pipeline.face_model import load_face_model  # noqa: E402
from pipeline.recon.run import reconstruct  # noqa: E402
from pipeline.session_format import read_session  # noqa: E402
from simulator.sessions import write_simulated_session  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-unguarded-"))
    write_simulated_session(root / "session", seed=args.seed)
    reconstruct(read_session(root / "session"), root / "model")
    build_s: list[float] = []

    def timed_build_skin(*a: Any, **k: Any) -> Skin:       # the real call, timed (CPU s of this process)
        t0 = time.process_time()
        out = build_skin(*a, **k)
        build_s.append(time.process_time() - t0)
        return out

    face_module.build_skin = timed_build_skin
    face = prepare_simulation(load_face_model(root / "model")).face
    face_module.build_skin = build_skin
    s = face.skin
    m = len(s.surface_faces)
    guarded = guarded_elements(face)
    corners = corner_tets(s.surface_faces, s.nv).reshape(-1, 4)
    v0 = tet_volumes(s.rest, corners).reshape(2, 6, m)
    unguarded = ~guarded
    quality = corner_quality(s.rest, s.surface_faces)
    out: dict[str, object] = {"seed": args.seed, "elements": 2 * m, "unguarded": int(unguarded.sum()),
                              "corner_quality_floor": CORNER_QUALITY,
                              "worst_corner_quality_at_rest": round(float(quality.min()), 4),
                              "skin_build_cpu_s": round(sum(build_s), 2)}
    per: dict[str, dict[str, object]] = {}
    for name, aus in BASIC_EXPRESSIONS.items():
        act, jaw = controls_from_aus(aus)
        res = run_to_equilibrium(face, act, jaw, max_steps=240)
        v = tet_volumes(res.x, corners).reshape(2, 6, m)
        flipped = ((np.sign(v) != np.sign(v0)) & (v0 != 0)).any(1)
        per[name] = {"steps": res.steps, "at_equilibrium": res.at_equilibrium, "counted_inverted": res.inverted,
                     "unguarded_with_a_corner_sign_flip": int((flipped & unguarded).sum()),
                     "all_elements_with_a_corner_sign_flip": int(flipped.sum()),
                     # positive is not the same as sound: how far the barrier lets a corner be squeezed
                     "min_corner_volume_ratio": round(float((v / v0).min()), 5),
                     "corners_below_5pct_of_rest": int((v / v0 < 0.05).sum())}
    out["expressions"] = per
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
