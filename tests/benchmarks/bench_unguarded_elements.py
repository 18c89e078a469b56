"""What the inversion guard does not cover: on a real reconstruction (seed 1, default simulation size),
the tissue elements the solver neither guards nor counts (corners tilted nearly flat by the fold
repair, and the soft lip-cut elements), and how many of them end each basic expression with a corner
tetrahedron whose volume changed sign from rest. Prints JSON.

    python tests/benchmarks/bench_unguarded_elements.py [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.anim.animate import prepare_simulation  # noqa: E402
from pipeline.anim.dynamics import corner_tets, guarded_elements  # noqa: E402
from pipeline.anim.facs import BASIC_EXPRESSIONS, controls_from_aus  # noqa: E402
from pipeline.anim.simulate import run_to_equilibrium  # noqa: E402
from pipeline.anim.skin import tet_volumes  # noqa: E402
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
    face = prepare_simulation(load_face_model(root / "model")).face
    s = face.skin
    m = len(s.surface_faces)
    valid, guarded = guarded_elements(face)
    corners = corner_tets(s.surface_faces, s.nv).reshape(-1, 4)
    v0 = tet_volumes(s.rest, corners).reshape(2, 6, m)
    unguarded = ~guarded
    out: dict[str, object] = {"seed": args.seed, "elements": 2 * m, "unguarded": int(unguarded.sum()),
                              "invalid_at_rest": int((~valid).sum()), "lip_cut": int((valid & ~guarded).sum())}
    per: dict[str, dict[str, object]] = {}
    for name, aus in BASIC_EXPRESSIONS.items():
        act, jaw = controls_from_aus(aus)
        res = run_to_equilibrium(face, act, jaw, max_steps=240)
        v = tet_volumes(res.x, corners).reshape(2, 6, m)
        flipped = ((np.sign(v) != np.sign(v0)) & (v0 != 0)).any(1)
        per[name] = {"steps": res.steps, "at_equilibrium": res.at_equilibrium, "counted_inverted": res.inverted,
                     "unguarded_with_a_corner_sign_flip": int((flipped & unguarded).sum()),
                     "of_them_invalid_at_rest": int((flipped & ~valid).sum()),
                     "of_them_lip_cut": int((flipped & valid & ~guarded).sum())}
    out["expressions"] = per
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
