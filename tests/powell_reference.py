"""The former landmark minimiser, kept only as the reference the compiled one is checked and timed
against (tests/test_recon_powell.py, tests/benchmarks/bench_powell.py): scipy's Powell
(``scipy.optimize.minimize(method="Powell")``, two starts) on the same compiled energy."""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from pipeline.recon.powell import landmark_energy
from pipeline.recon.register import landmark_energy_args, rotvec_T

F64 = NDArray[np.float64]


def scipy_powell_landmarks(src: F64, dst: F64, w: F64 | None = None,
                           prior: F64 | None = None) -> tuple[F64, dict[str, float]]:
    """As ``register.powell_landmarks`` (same arguments, 4×4 M and info) with scipy's Powell."""
    centre, args = landmark_energy_args(src, dst, w, prior)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = minimize(landmark_energy, np.zeros(6), args=args, method="Powell",
                       options={"xtol": 1e-8, "ftol": 1e-12, "maxfev": 20000})
        res2 = minimize(landmark_energy, res.x, args=args, method="Powell",
                        options={"xtol": 1e-10, "ftol": 1e-14, "maxfev": 20000})
    return rotvec_T(res2.x, centre), {"energy_mm2": float(res2.fun), "evaluations": int(res.nfev + res2.nfev),
                                      "converged": bool(res.success and res2.success)}
