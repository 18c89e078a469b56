"""Folds of the surface itself (pipeline.anim.skin.surface_folds at reach 0), per real reconstruction
(simulated session → pipeline.recon): in the reconstruction's own mesh (face.obj, welded) and in the
simulation mesh ``station animate`` decimates it to (pipeline.anim.animate.simulation_mesh), so a
fold can be told apart as the scan's or the decimation's. For each mesh: folded triangles and their
area (mm²), edges shared by more than two triangles and directed edges two triangles run the same
way (the mesh is no oriented surface there), where the folds are (nearest landmark, mm; side, +x =
the subject's left, in the face frame), and what unfold_surface makes of them: triangles and
vertices after, vertices its re-mesh removed and added, kept vertices it moved and by how much at
most (mm), folded triangles left, its time (s); or its error. Prints JSON.

    python tests/benchmarks/bench_surface_folds.py [--seeds 1,2,3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from reconstructed import reconstructed_model  # noqa: E402

from pipeline.anim.animate import SIM_ELEMENTS, simulation_mesh  # noqa: E402
from pipeline.anim.errors import AnimationError  # noqa: E402
from pipeline.anim.face_frame import FaceFrame  # noqa: E402
from pipeline.anim.skin import surface_folds, unfold_surface, weld_vertices  # noqa: E402


def _figures(v: np.ndarray, f: np.ndarray, lm: dict[str, np.ndarray], frame: FaceFrame) -> dict[str, object]:
    """Fold figures of the mesh v (N, 3) mm, f (M, 3) (module docstring)."""
    folded = surface_folds(v, f, 0.0)
    de = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, directed = np.unique(de, axis=0, return_counts=True)
    _, shared = np.unique(np.sort(de, axis=1), axis=0, return_counts=True)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    row: dict[str, object] = {"triangles": len(f), "folded_triangles": int(folded.sum()),
                              "folded_area_mm2": round(float(area[folded].sum()), 2),
                              "edges_on_more_than_two_triangles": int((shared > 2).sum()),
                              "directed_edges_run_twice": int((directed > 1).sum())}
    if folded.any():
        c = v[f[folded]].mean(1)
        names = sorted(lm)
        d = np.linalg.norm(c[:, None] - np.array([lm[k] for k in names])[None], axis=2)
        near = d.min(0).argmin()
        row["nearest_landmark"] = {names[near]: round(float(d[:, near].min()), 1)}
        x = frame.to_local(c)[:, 0] - frame.to_local(lm["subnasale"])[0]
        row["x_from_subnasale_mm"] = [round(float(x.min()), 1), round(float(x.max()), 1)]
    t0 = time.perf_counter()
    try:
        out, faces, index = unfold_surface(v, f)
    except AnimationError as exc:
        row["unfold"] = {"error": str(exc)}
        return row
    kept = index >= 0
    moved = np.linalg.norm(out[index[kept]] - v[kept], axis=1)
    row["unfold"] = {"triangles": len(faces), "vertices": len(out), "vertices_removed": int((~kept).sum()),
                     "vertices_added": int(len(out) - kept.sum()),
                     "kept_vertices_moved": int((moved > 1e-9).sum()),
                     "max_move_mm": round(float(moved.max()), 2) if len(moved) else 0.0,
                     "folded_after": int(surface_folds(out, faces, 0.0).sum()),
                     "seconds": round(time.perf_counter() - t0, 2)}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1,2,3")
    args = ap.parse_args()
    out: dict[str, object] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        model = reconstructed_model(seed)
        lm = {k: np.asarray(p, dtype=np.float64) for k, p in model.landmarks.items()}
        frame = FaceFrame.from_landmarks(lm)
        wv, weld = weld_vertices(model.vertices)
        wf = weld[np.asarray(model.faces, dtype=np.int64)]
        wf = wf[(wf[:, 0] != wf[:, 1]) & (wf[:, 1] != wf[:, 2]) & (wf[:, 2] != wf[:, 0])]
        sv, sf = simulation_mesh(model.vertices, model.faces, SIM_ELEMENTS)
        out[f"seed_{seed}"] = {"reconstruction_mesh": _figures(wv, wf, lm, frame),
                               "simulation_mesh": _figures(sv, sf, lm, frame)}
        print(json.dumps({f"seed_{seed}": out[f"seed_{seed}"]}), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
