"""How the topological lip cut opens the mouth: per real reconstruction (simulated session → pipeline.recon,
default simulation size) the lip chain, AU26 (jaw drop) run to equilibrium, how far the lips part
(upper_lip_mid − lower_lip_mid along the face y axis, mm), the widest gap between the two copies of a
slit vertex. Render mesh, before and after its own cut (pipeline.anim.mouth): ``uncut`` binds the
model's mesh by the side rule alone (what ``station animate`` did before), giving the triangles that
straddle the slit and their longest edge at rest and open; ``cut`` is the mesh ``station animate``
now writes: triangles with vertices on both lips (must be 0; the mouth bag, which is meant to span
the opening, is left out), triangles bound to simulation triangles of both lips away from the
corners, the median and largest longest-edge ratio of the triangles near the mouth (within
NEAR_MOUTH_MM of the lip line) at AU26 against rest, the widest gap of the cut's render copies, and
how much the neutral front render changes through the cut and the bag (max and mean |ΔRGB|, pixels
changed by more than 8 levels). Also
AU26 on the small test face. A seed whose model cannot be animated gets its error message instead.
Prints JSON.

    python tests/benchmarks/bench_lip_opening.py [--seeds 1,2,3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from reconstructed import reconstructed_model  # noqa: E402

from pipeline.anim.animate import Simulation, prepare_simulation, render_views  # noqa: E402
from pipeline.anim.embed import bind, deform  # noqa: E402
from pipeline.anim.errors import AnimationError  # noqa: E402
from pipeline.anim.face import Face, build_face  # noqa: E402
from pipeline.anim.facs import controls_from_aus  # noqa: E402
from pipeline.anim.mouth import RenderMesh  # noqa: E402
from pipeline.anim.simulate import RunResult, run_to_equilibrium  # noqa: E402
from pipeline.face_model import FaceModel  # noqa: E402
from tests.test_anim_fixtures import small_face  # noqa: E402

NEAR_MOUTH_MM = 5.0      # "near the mouth": within this of the lip line, from this far beyond each corner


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


def _near_mouth(face: Face, chain: np.ndarray, p: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(M,) triangles f near the mouth at rest positions p (chain: the render cut's positions)."""
    ch = face.frame.to_local(chain)
    c = face.frame.to_local(p[f].mean(1))
    dy = c[:, 1] - np.interp(c[:, 0], ch[:, 0], ch[:, 1])
    out: np.ndarray = ((c[:, 0] > ch[0, 0] - NEAR_MOUTH_MM) & (c[:, 0] < ch[-1, 0] + NEAR_MOUTH_MM)
                       & (np.abs(dy) < NEAR_MOUTH_MM))
    return out


def _render_figures(model: FaceModel, sim: Simulation, x: np.ndarray) -> dict[str, object]:
    """Render-mesh figures at AU26 node positions x, uncut and cut (module docstring)."""
    face, mesh = sim.face, sim.mesh
    nv, sf = face.skin.nv, face.skin.surface_faces
    epi = face.skin.rest[:nv]
    sides = face.point_sides(model.vertices)[model.faces]
    straddle = (sides.max(1) > 0) & (sides.min(1) < 0)
    uncut = bind(model.vertices, epi, sf, point_side=face.point_sides(model.vertices), face_side=face.slit_side)
    moved0 = deform(uncut, x[:nv], sf)
    near0 = _near_mouth(face, mesh.chain, model.vertices, model.faces)
    r0 = _longest_edge(moved0, model.faces[near0]) / _longest_edge(model.vertices, model.faces[near0])

    opened = sim.render_positions(x)
    lip = mesh.faces[~mesh.bag_faces]
    side = mesh.side[lip]
    bound = face.slit_side[sim.render.tri][lip]
    both = (bound.max(1) > 0) & (bound.min(1) < 0)
    near = _near_mouth(face, mesh.chain, mesh.vertices, lip)
    e_rest, e_open = _longest_edge(mesh.vertices, lip[near]), _longest_edge(opened, lip[near])
    gap = np.linalg.norm(opened[mesh.seam[:, 0]] - opened[mesh.seam[:, 1]], axis=1)
    plain = RenderMesh(model.vertices, model.faces, model.uv, model.texture, np.zeros(len(model.vertices), np.int8),
                       len(model.vertices), np.zeros((0, 2), np.int64), np.zeros(len(model.faces), bool), mesh.chain)
    before = render_views(model, plain, [model.vertices], (0.0,))[0][0].astype(int)
    after = render_views(model, mesh, [mesh.vertices], (0.0,))[0][0].astype(int)
    diff = np.abs(after - before)
    return {
        "uncut": {"render_triangles_straddling": int(straddle.sum()), "render_triangles": len(model.faces),
                  "straddling_longest_edge_median_mm": {
                      "rest": round(float(np.median(_longest_edge(model.vertices, model.faces[straddle]))), 2),
                      "au26": round(float(np.median(_longest_edge(moved0, model.faces[straddle]))), 2)},
                  "near_mouth_longest_edge_max_ratio": round(float(r0.max()), 2)},
        "cut": {"render_triangles_across_slit": int(((side.max(1) > 0) & (side.min(1) < 0)).sum()),
                "render_triangles_bound_to_both_lips": int(both[(side != 0).all(1)].sum()),
                "render_triangles_bound_to_both_lips_at_corners": int(both[(side == 0).any(1)].sum()),
                "render_vertices": len(mesh.vertices), "render_triangles": len(mesh.faces),
                "lip_cut_copies": len(mesh.seam), "mouth_bag_triangles": int(mesh.bag_faces.sum()),
                "near_mouth_triangles": int(near.sum()),
                "near_mouth_longest_edge_median_mm": {"rest": round(float(np.median(e_rest)), 2),
                                                      "au26": round(float(np.median(e_open)), 2)},
                "near_mouth_longest_edge_max_ratio": round(float((e_open / e_rest).max()), 2),
                "render_slit_gap_max_mm": round(float(gap.max()), 2),
                "neutral_front_render_abs_diff": {"max": int(diff.max()), "mean": round(float(diff.mean()), 4),
                                                  "pixels_over_8": int((diff.max(2) > 8).sum()),
                                                  "pixels": int(diff.shape[0] * diff.shape[1])}}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1,2,3")
    args = ap.parse_args()
    out: dict[str, object] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        model = reconstructed_model(seed)
        t0 = time.perf_counter()
        try:
            sim = prepare_simulation(model)
        except AnimationError as exc:         # reported per seed, so one bad model does not hide the rest
            out[f"seed_{seed}"] = {"error": str(exc)}
            print(json.dumps({f"seed_{seed}": out[f"seed_{seed}"]}), file=sys.stderr, flush=True)
            continue
        face = sim.face
        build_s = time.perf_counter() - t0
        res, row = _au26(face, sim.landmark_positions)
        out[f"seed_{seed}"] = {
            "triangles": len(face.skin.surface_faces), "chain_vertices": len(face.lip_cut.chain),
            "slit_copies": face.skin.nv - face.lip_cut.n_uncut,
            "build_and_bind_s": round(build_s, 2), "au26": row,
            "render_mesh": _render_figures(model, sim, res.x)}
        print(json.dumps({f"seed_{seed}": out[f"seed_{seed}"]}), file=sys.stderr, flush=True)
    v, f, lm, _ = small_face(False, 1500)
    face = build_face(v, f, lm)
    out["small_test_face"] = _au26(face, face.landmark_positions)[1]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
