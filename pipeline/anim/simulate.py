"""Running the face: static expressions to equilibrium and keyframed timelines.

Equilibrium is declared only when, for ``hold`` steps in a row, BOTH the fastest node moves slower than
``speed_mm_s`` AND the remaining static force imbalance r = F_ela − F_mus (+ contact) is small: the move
it still asks for, ‖A⁻¹ r‖∞ with A the prefactored rest stiffness, is below ``EQUILIBRIUM_MM``. Speed
alone is not enough (a quasi-Newton solver can creep slowly with hundreds of mN left). A run stops at
equilibrium (``steps`` is then the number of steps it took), at a blow-up (a non-finite position or a
node farther than ``BLOWUP_MM`` from rest: never an equilibrium), or after ``max_steps``; the figures
are reported either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.anim.dynamics import ImplicitEuler, StepInfo
from pipeline.anim.face import Face

F64 = NDArray[np.float64]
FRAME_S = 1.0 / 60.0


@dataclass
class RunResult:
    x: F64                       # (n, 3) final node positions, mm
    steps: int
    at_equilibrium: bool
    info: StepInfo
    inverted: int                # guarded tissue elements inverted, border included (must be 0)
    inverted_border: int         # the part of ``inverted`` touching the prescribed border
    max_displacement_mm: float
    trajectory: list[F64]        # epidermis positions (nv, 3) per recorded frame
    correction_mm: float = float("nan")   # ‖A⁻¹ r‖∞ at the end: distance still to go (mm)
    at_rest: bool = False        # the speed test alone held for ``hold`` steps (no force test)


EQUILIBRIUM_MM = 0.1      # largest node move the remaining force may ask for at equilibrium
BLOWUP_MM = 1000.0        # a node this far from rest (five head sizes) means the solver diverged


STATIC_ITERATIONS = 8     # quasi-Newton iterations per frame when only the equilibrium matters
STATIC_STEP_MM = 0.01     # ... fewer once the next iteration would move no node farther than this


def _blown_up(x: F64, face: Face) -> bool:
    """A non-finite position, or a node farther than BLOWUP_MM from rest."""
    with np.errstate(all="ignore"):
        d = np.abs(x - face.skin.rest)
    return not bool(np.all(d < BLOWUP_MM))


def run_to_equilibrium(face: Face, activations: F64, jaw: float, *, max_steps: int = 240,
                       speed_mm_s: float = 5.0, hold: int = 3, record_every: int = 0,
                       solver: ImplicitEuler | None = None) -> RunResult:
    """Hold the controls from rest (or from ``solver``'s state) until equilibrium or ``max_steps``.

    Without ``solver`` the frame solver runs up to STATIC_ITERATIONS iterations per 1/60 s step
    (expression targets); real-time playback (timelines) uses the default of :class:`ImplicitEuler`.
    ``at_rest`` says whether the speed test alone held over the last ``hold`` steps."""
    sim = solver or ImplicitEuler(face, FRAME_S, max_iterations=STATIC_ITERATIONS,
                                  step_tolerance_mm=STATIC_STEP_MM)
    sim.set_controls(activations, jaw)
    calm = 0
    still = 0
    corr = float("inf")
    traj: list[F64] = []
    info = StepInfo(0.0, 0.0, 0.0, 0)
    steps = 0
    for steps in range(1, max_steps + 1):
        info = sim.step()
        if record_every and steps % record_every == 0:
            traj.append(sim.x[: face.skin.nv].copy())
        # the residual check costs a solve: only when the speed test passes
        slow = info.max_speed_mm_s < speed_mm_s
        if slow:
            corr = sim.static_correction_mm()
        calm = calm + 1 if slow and corr < EQUILIBRIUM_MM else 0
        still = still + 1 if slow else 0
        if calm >= hold or _blown_up(sim.x, face):
            break
    corr = sim.static_correction_mm()
    disp = float(np.linalg.norm(sim.x - face.skin.rest, axis=1).max())
    calm = 0 if _blown_up(sim.x, face) else calm
    return RunResult(sim.x.copy(), steps, calm >= hold, info, face.inverted(sim.x),
                     face.inverted_prescribed(sim.x), disp, traj, corr, still >= hold)


def run_timeline(face: Face, keys: list[tuple[float, F64, float]], *, tail_s: float = 1.0,
                 fps: float = 60.0) -> tuple[F64, list[F64], list[StepInfo]]:
    """Simulate a keyframed timeline at one step per frame. Returns frame times (s), epidermis
    positions per frame (nv, 3) and the per-step info."""
    from pipeline.anim.facs import controls_at

    sim = ImplicitEuler(face, 1.0 / fps)
    end = keys[-1][0] + tail_s
    times = np.arange(0.0, end + 1e-9, 1.0 / fps)
    frames: list[F64] = []
    infos: list[StepInfo] = []
    for t in times:
        act, jaw = controls_at(keys, float(t))
        sim.set_controls(act, jaw)
        infos.append(sim.step())
        frames.append(sim.x[: face.skin.nv].copy())
    return times, frames, infos
