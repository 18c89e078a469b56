"""CPU time of the merge (stage 4) and edit (stage 5: `edit_grid` and the full mesh it leaves, run.py's
`_full_mesh`) on one simulated session, and whether their outputs equal a saved reference. Prints JSON.
Run: ``.venv/bin/python tests/benchmarks/bench_merge_edit.py [--seed 2] [--reps 5] [--fresh 3]
[--save F.npz | --compare F.npz]``.

The session is the benchmark's usual one (0.1 mm depth noise, 1 px clicks, 0.3 mm wrinkle); it is
reconstructed once (cache off) for the merge's inputs (the meshes after the free-space stage and the
registered poses), then each piece is rerun ``--reps`` times in this process. Times are CPU seconds
(`time.process_time`, so the other users of a shared machine count less than in wall time), median
and minimum of the repeats (warm: imports, numba's compile and the GL context's start excluded; the
first call's time is given apart). ``--fresh N`` also runs each piece once in N fresh processes, as
the command does (numba already started by a kernel of the registration's module, which the command
pays before; the merge's GL context, the kernels' cache loads and first-touch memory included).
``--save`` writes the outputs (fused and weak radii, edited radii and filled cells, the full mesh's
vertices (mm), faces and filled flags); ``--compare`` reports the largest difference from such a
file and whether every array is identical.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.recon.edit import edit_grid
from pipeline.recon.merge import merge_views
from pipeline.recon.rangemesh import RangeMesh
from pipeline.recon.run import ReconConfig, _full_mesh, reconstruct
from pipeline.session_format import read_session
from simulator.sessions import write_simulated_session


def timed(fn: Callable[[], Any], reps: int) -> tuple[Any, dict[str, float]]:
    """Run ``fn`` 1 + reps times; its last result and CPU/wall seconds (first call, median, min of the rest)."""
    cpu, wall = [], []
    out = None
    for _ in range(reps + 1):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    rest = cpu[1:] or cpu
    return out, {"first_cpu_s": round(cpu[0], 4), "median_cpu_s": round(float(np.median(rest)), 4),
                 "min_cpu_s": round(min(rest), 4), "median_wall_s": round(float(np.median(wall[1:] or wall)), 4)}


# a fresh interpreter's first calls; argv: the .npz of the merge's inputs
FRESH = """
import json, sys, time
import numpy as np
from pipeline.recon.edit import edit_grid
from pipeline.recon.merge import merge_views
from pipeline.recon.powell import rotvec_matrix
from pipeline.recon.rangemesh import RangeMesh
from pipeline.recon.run import ReconConfig, _full_mesh
rotvec_matrix(np.zeros(3))
d = np.load(sys.argv[1])
names = [k[:-len("_points")] for k in d.files if k.endswith("_points")]
meshes = {n: RangeMesh(d[n + "_points"], d[n + "_normals"], d[n + "_confidence"], d[n + "_faces"], d[n + "_noise"])
          for n in names}
poses = {n: d[n + "_pose"] for n in names}
cfg = ReconConfig()
out = {}
c = time.process_time()
mr = merge_views(meshes, poses, cfg.merge)
out["merge"], c = round(time.process_time() - c, 4), time.process_time()
er = edit_grid(mr.grid, cfg.merge.spacing_mm, cfg.edit)
out["edit_grid"], c = round(time.process_time() - c, 4), time.process_time()
_full_mesh(er, cfg.edit.min_island_mm2)
out["full_mesh"] = round(time.process_time() - c, 4)
print(json.dumps(out))
"""


def fresh_process(meshes: dict[str, RangeMesh], poses: dict[str, np.ndarray]) -> dict[str, float]:
    """CPU seconds of each piece's first call in a new interpreter (FRESH)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "inputs.npz"
        arrays: dict[str, np.ndarray] = {}
        for n, m in meshes.items():
            arrays.update({f"{n}_points": m.points, f"{n}_normals": m.normals, f"{n}_confidence": m.confidence,
                           f"{n}_faces": m.faces, f"{n}_noise": m.noise_mm, f"{n}_pose": poses[n]})
        np.savez(path, **arrays)  # type: ignore[arg-type]
        run = subprocess.run([sys.executable, "-c", FRESH, str(path)], capture_output=True, text=True, check=True,
                             cwd=tmp)  # not this directory first on the path: the installed (or PYTHONPATH) tree
    out: dict[str, float] = json.loads(run.stdout.strip().splitlines()[-1])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--save", type=Path)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--fresh", type=int, default=0)
    args = ap.parse_args()
    if args.reps < 1:
        print("--reps must be at least 1", file=sys.stderr)
        return 2
    if args.compare is not None and not args.compare.is_file():
        print(f"{args.compare}: no such reference file", file=sys.stderr)
        return 2
    cfg = ReconConfig(report_images=False, reduction_figures=False)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        write_simulated_session(root, seed=args.seed, noise_sigma_mm=0.1, landmark_noise_px=1.0, wrinkle_depth_mm=0.3)
        res = reconstruct(read_session(root), Path(tmp) / "o", cfg, use_cache=False)
    meshes, poses = res.meshes, res.registration.T_final
    fresh = [fresh_process(meshes, poses) for _ in range(args.fresh)]
    mr, t_merge = timed(lambda: merge_views(meshes, poses, cfg.merge), args.reps)
    er, t_edit = timed(lambda: edit_grid(mr.grid, cfg.merge.spacing_mm, cfg.edit), args.reps)
    fm, t_full = timed(lambda: _full_mesh(er, cfg.edit.min_island_mm2), args.reps)
    outputs = {"fused_radius": mr.grid.radius, "weak_radius": mr.grid.weak_radius, "weight": mr.grid.weight,
               "edited_radius": er.grid.radius, "filled": er.grid.filled,
               "mesh_vertices": fm.vertices, "mesh_faces": fm.faces, "mesh_filled": fm.filled}
    doc: dict[str, Any] = {"seed": args.seed, "reps": args.reps, "merge": t_merge, "edit_grid": t_edit,
                           "full_mesh": t_full, "grid_shape": list(mr.grid.shape),
                           "mesh": {"vertices": len(fm.vertices), "faces": len(fm.faces)},
                           "edit_report": er.report, "times_s_in_reconstruct": {
                               k: round(res.report["times_s"][k], 4) for k in ("merge", "edit")}}
    if fresh:
        doc["fresh_process_cpu_s"] = {k: [f[k] for f in fresh] for k in fresh[0]}
    if args.save is not None:
        np.savez_compressed(args.save, **outputs)
    if args.compare is not None:
        ref = np.load(args.compare)
        diffs: dict[str, Any] = {}
        for k, a in outputs.items():
            b = ref[k]
            if a.shape != b.shape:
                diffs[k] = {"identical": False, "shape": [list(a.shape), list(b.shape)]}
                continue
            same = bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
            both = np.isfinite(a) & np.isfinite(b) if a.dtype.kind == "f" else np.ones(a.shape, dtype=bool)
            nan_mismatch = int((np.isnan(a) != np.isnan(b)).sum()) if a.dtype.kind == "f" else 0
            d = np.abs(a.astype(np.float64) - b.astype(np.float64))[both]
            diffs[k] = {"identical": same, "max_abs_diff": float(d.max()) if d.size else 0.0,
                        "nan_mismatch": nan_mismatch}
        doc["compare"] = {"all_identical": all(v["identical"] for v in diffs.values()), "arrays": diffs}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
