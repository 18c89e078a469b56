"""Animation speed on ONE core: frames per second (1 frame = 1/60 s simulated), ms per step, steps to
equilibrium, at the paper's size (~7,200 tissue elements) and 4× (~28,800), both the simulation mesh
``station animate`` builds from a real reconstruction (simulated session, seed 1), for the frame-rate solver
at several iterations per frame, a projective-dynamics-style fixed-matrix iteration, and the paper's
semi-implicit reference. Equilibrium = speed < 5 mm/s AND ‖A⁻¹r‖∞ < 0.1 mm for 3 frames in a row
(pipeline.anim.simulate). The load average is printed because the machine is shared.

    python tests/benchmarks/bench_animation.py            # prints JSON
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.anim.animate import prepare_simulation  # noqa: E402
from pipeline.anim.dynamics import ImplicitEuler, StepInfo, SymplecticEuler, stable_symplectic_dt  # noqa: E402
from pipeline.anim.facs import BASIC_EXPRESSIONS, controls_from_aus  # noqa: E402
from pipeline.anim.simulate import (  # noqa: E402
    FRAME_S,
    STATIC_ITERATIONS,
    STATIC_STEP_MM,
    run_to_equilibrium,
)
from pipeline.face_model import FaceModel, load_face_model  # noqa: E402
from pipeline.recon.run import reconstruct  # noqa: E402
from pipeline.session_format import read_session  # noqa: E402
from simulator.sessions import write_simulated_session  # noqa: E402


def _num(v: float, digits: int) -> float | None:
    """A rounded figure, or None (JSON null) when the run overflowed."""
    return round(float(v), digits) if np.isfinite(v) else None


class FixedMatrixIteration(ImplicitEuler):
    """Projective-dynamics-style solver: z ← z − A⁻¹∇E with the same prefactored matrix, unit steps,
    no line search and no curvature history. For quadratic springs this IS projective dynamics' local /
    global iteration (Liu, Bouaziz & Kavan 2017, Sec. 4); on this model's stiffening springs and volume
    term it is its closest equivalent, so it shows what dropping the line search and history costs."""

    def _line_search(self, z: np.ndarray, d: np.ndarray, e: float, slope: float, y: np.ndarray,
                     tether: tuple[np.ndarray, np.ndarray], f_mus: np.ndarray,
                     exempt: np.ndarray, floor: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray] | None:
        z_new = z + d
        # no inversion test and no barrier either (every corner exempt)
        e_new, g_new, gs_new = self._energy(z_new, y, tether, f_mus, np.ones_like(exempt), floor)
        return z_new, e_new, g_new, gs_new


def implicit(face: object, iterations: int, max_steps: int, step_mm: float = 0.0,
             solver: type[ImplicitEuler] = ImplicitEuler, history: int = 4) -> dict[str, object]:
    act, jaw = controls_from_aus(BASIC_EXPRESSIONS["happiness"])
    t0 = time.perf_counter()
    sim = solver(face, FRAME_S, max_iterations=iterations, step_tolerance_mm=step_mm,  # type: ignore[arg-type]
                 history=history)
    factor_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    iters: list[int] = []
    step = sim.step

    def counted() -> StepInfo:
        info = step()
        iters.append(info.iterations)
        return info

    sim.step = counted  # type: ignore[method-assign]
    cpu0 = time.process_time()
    with np.errstate(all="ignore"):       # the fixed-matrix iteration may overflow: reported, not raised
        res = run_to_equilibrium(face, act, jaw, max_steps=max_steps, solver=sim)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    cpu_ms = 1000.0 * (time.process_time() - cpu0) / res.steps
    ms_step = 1000.0 * wall / res.steps
    finite = bool(np.all(np.isfinite(res.x)))
    return {"solver": solver.__name__, "max_iterations_per_step": iterations, "step_tolerance_mm": step_mm,
            "history": history, "dt_s": FRAME_S, "factorise_s": round(factor_s, 3),
            "ms_per_step": round(ms_step, 2), "fps": round(1000.0 / ms_step, 1),
            # CPU time of this process: what one core costs when other jobs share the machine
            "cpu_ms_per_step": round(cpu_ms, 2), "fps_by_cpu_time": round(1000.0 / cpu_ms, 1),
            "steps": res.steps, "at_equilibrium": res.at_equilibrium,
            "steps_to_equilibrium": res.steps if res.at_equilibrium else None,
            "wall_s_to_equilibrium": round(wall, 2) if res.at_equilibrium else None,
            "at_rest_by_speed": res.at_rest,
            "final_correction_mm": round(res.correction_mm, 3) if finite else None,
            "mean_iterations": round(float(np.mean(iters)), 2) if iters else 0.0,
            "seconds_simulated": round(res.steps * FRAME_S, 3), "finite": finite,
            "final_max_speed_mm_s": _num(res.info.max_speed_mm_s, 3),
            "final_kinetic_energy_uJ": _num(res.info.kinetic_energy_uJ, 6),
            "final_residual_mN": _num(res.info.residual_mN, 1),
            "final_step_residual_mN": _num(res.info.step_residual_mN, 1),
            "inverted_elements": res.inverted if finite else None,
            "max_displacement_mm": round(res.max_displacement_mm, 2) if finite else None}


def bench(model: FaceModel, sim_elements: int, iterations: tuple[int, ...],
          max_steps: int, reference: bool) -> dict[str, object]:
    """Frame solver at each of ``iterations`` per frame, then the expression-target configuration of
    run_to_equilibrium; with ``reference`` also the fixed-matrix iteration and semi-implicit Euler."""
    t0 = time.perf_counter()
    face = prepare_simulation(model, sim_elements).face      # decimation, skin, muscles, embedding
    build_s = time.perf_counter() - t0
    act, jaw = controls_from_aus(BASIC_EXPRESSIONS["happiness"])
    out: dict[str, object] = {
        "tissue_elements": int(len(face.skin.surface_faces)), "nodes": face.n,
        "springs": int(len(face.skin.springs)), "tetrahedra": int(len(face.skin.tets)),
        "build_s": round(build_s, 3),
        "load_average_1min_before": round(os.getloadavg()[0], 2),
        "implicit": [implicit(face, it, max_steps) for it in iterations]
        + [implicit(face, STATIC_ITERATIONS, max_steps, STATIC_STEP_MM)]}
    if not reference:
        out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
        return out
    out["fixed_matrix_pd_style"] = implicit(face, 1, max_steps, solver=FixedMatrixIteration, history=0)
    # reference solver: the paper's semi-implicit Euler needs sub-steps below its stability limit
    dt_ref = stable_symplectic_dt(face)
    ref = SymplecticEuler(face, dt_ref)
    ref.set_controls(act, jaw)
    n_ref = 100
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    for _ in range(n_ref):
        ref.step()
    ms_ref = 1000.0 * (time.perf_counter() - t0) / n_ref
    cpu_ref = 1000.0 * (time.process_time() - cpu0) / n_ref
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
                                   "cpu_ms_per_step": round(cpu_ref, 3),
                                   "diverges_at_frame_step_after_steps": blew}
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return out


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="bench-animation-") as tmp:
        write_simulated_session(Path(tmp) / "session", seed=1)
        reconstruct(read_session(Path(tmp) / "session"), Path(tmp) / "model")
        model = load_face_model(Path(tmp) / "model")
    out: dict[str, object] = {"threads": 1, "paper_size": bench(model, 7200, (1, 2), 240, True),
                              "four_times": bench(model, 4 * 7200, (1,), 150, False)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
