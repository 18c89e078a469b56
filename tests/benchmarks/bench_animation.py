"""Animation speed on ONE core: frames per second (1 frame = 1/60 s simulated), ms per step, steps to
equilibrium, at the paper's size (~7,200 tissue elements) and 4× (~28,800), for both solvers.

    python tests/benchmarks/bench_animation.py            # prints JSON
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.anim.dynamics import ImplicitEuler, StepInfo, SymplecticEuler, stable_symplectic_dt  # noqa: E402
from pipeline.anim.face import build_face  # noqa: E402
from pipeline.anim.facs import BASIC_EXPRESSIONS, controls_from_aus  # noqa: E402
from pipeline.anim.simulate import FRAME_S, run_to_equilibrium  # noqa: E402
from tests.test_anim_fixtures import small_face  # noqa: E402


def subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint subdivision: every triangle into four."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    ue, inv = np.unique(e, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T               # midpoint of edges (01, 12, 20) per face
    nv = np.concatenate([v, 0.5 * (v[ue[:, 0]] + v[ue[:, 1]])])
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
    nf = np.concatenate([np.stack(t, 1) for t in ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])
    return nv, nf


def implicit(face: object, iterations: int, max_steps: int) -> dict[str, object]:
    act, jaw = controls_from_aus(BASIC_EXPRESSIONS["happiness"])
    t0 = time.perf_counter()
    sim = ImplicitEuler(face, FRAME_S, max_iterations=iterations)  # type: ignore[arg-type]
    factor_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    iters: list[int] = []
    step = sim.step

    def counted() -> StepInfo:
        info = step()
        iters.append(info.iterations)
        return info

    sim.step = counted  # type: ignore[method-assign]
    res = run_to_equilibrium(face, act, jaw, max_steps=max_steps, solver=sim)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    ms_step = 1000.0 * wall / res.steps
    return {"iterations_per_step": iterations, "dt_s": FRAME_S, "factorise_s": round(factor_s, 3),
            "ms_per_step": round(ms_step, 2), "fps": round(1000.0 / ms_step, 1),
            "steps_to_rest": res.steps, "at_rest": res.at_rest, "at_equilibrium": res.at_equilibrium,
            "final_correction_mm": round(res.correction_mm, 3),
            "mean_iterations": round(float(np.mean(iters)), 2) if iters else 0.0,
            "seconds_to_equilibrium_simulated": round(res.steps * FRAME_S, 3),
            "final_max_speed_mm_s": round(res.info.max_speed_mm_s, 3),
            "final_kinetic_energy_uJ": res.info.kinetic_energy_uJ,
            "final_residual_mN": round(res.info.residual_mN, 1),
            "final_step_residual_mN": round(res.info.step_residual_mN, 1),
            "inverted_elements": res.inverted, "max_displacement_mm": round(res.max_displacement_mm, 2)}


def bench(v: np.ndarray, f: np.ndarray, lm: dict[str, np.ndarray], iterations: tuple[int, ...],
          max_steps: int, reference: bool) -> dict[str, object]:
    t0 = time.perf_counter()
    face = build_face(v, f, lm)
    build_s = time.perf_counter() - t0
    act, jaw = controls_from_aus(BASIC_EXPRESSIONS["happiness"])
    out: dict[str, object] = {
        "tissue_elements": int(len(face.skin.surface_faces)), "nodes": face.n,
        "springs": int(len(face.skin.springs)), "tetrahedra": int(len(face.skin.tets)),
        "build_s": round(build_s, 3),
        "implicit": [implicit(face, it, max_steps) for it in iterations]}
    if not reference:
        return out
    # reference solver: the paper's semi-implicit Euler needs sub-steps below its stability limit
    dt_ref = stable_symplectic_dt(face)
    ref = SymplecticEuler(face, dt_ref)
    ref.set_controls(act, jaw)
    n_ref = 100
    t0 = time.perf_counter()
    for _ in range(n_ref):
        ref.step()
    ms_ref = 1000.0 * (time.perf_counter() - t0) / n_ref
    steps_per_frame = int(np.ceil(FRAME_S / dt_ref))
    # the same solver at a frame-sized step diverges
    big = SymplecticEuler(face, FRAME_S)
    big.set_controls(act, jaw)
    blew = None
    for k in range(1, 31):
        big.step()
        if not np.all(np.isfinite(big.x)) or np.abs(big.x - face.skin.rest).max() > 1e3:
            blew = k
            break
    out["symplectic_reference"] = {"stable_dt_s": dt_ref, "steps_per_frame": steps_per_frame,
                                   "ms_per_step": round(ms_ref, 3),
                                   "fps": round(1000.0 / (ms_ref * steps_per_frame), 3),
                                   "diverges_at_frame_step_after_steps": blew}
    return out


def main() -> None:
    v, f, lm, _ = small_face(False, 7200)
    out: dict[str, object] = {"threads": 1, "paper_size": bench(v, f, lm, (1, 3), 240, True)}
    v4, f4 = subdivide(v, f)
    out["four_times"] = bench(v4, f4, lm, (1,), 60, False)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
