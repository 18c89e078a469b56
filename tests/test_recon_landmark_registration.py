"""Landmark-only registration under the issue's condition as stated: the true 3-D landmarks of each
view with 1 mm RMS isotropic noise, registered by the pipeline's consensus + Powell (Eq. 1-3) from
the turntable start, landmarks alone (no turntable prior).

With the former 26 landmarks a 45-degree view shared only 18-20 with the front view, and even the
closed-form optimum on the true points had a 90th percentile of 0.6-0.8 degrees. The standard
landmarks added since (pipeline.landmarks, 64) give 40-46 shared ones and bring that bound to
0.43-0.56 degrees. The benchmark (tests/benchmarks/bench_reconstruction.py,
``landmark_only_1mm_3d_noise``, 100 trials) measures the pipeline at that bound: median
0.24-0.33 degrees, p90 0.39-0.52 degrees and <= 0.65 mm over the 14 side views of subjects 1-7.
So what the tests can assert for every subject is: the median well inside 0.5 degrees, the
translation inside 1 mm at p90, and the rotation's p90 at the bound of the landmark set, which
itself is near 0.5 degrees. Subject 9 is held out (no choice was tuned on it); its right view is
one whose p90 sits just above 0.5 degrees (0.50, bound 0.48), so the test does not pick a
subject that happens to pass.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from pipeline.landmarks import LANDMARKS
from simulator.sessions import SessionTruth, write_simulated_session

_spec = importlib.util.spec_from_file_location("bench_reconstruction",
                                               Path(__file__).parent / "benchmarks" / "bench_reconstruction.py")
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

FORMER = set(list(LANDMARKS)[:26])  # the landmark set before the anthropometric additions


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SessionTruth]:
    root = tmp_path_factory.mktemp("lm-reg") / "session"
    # as the benchmark's motion session: head motion between views, so the turntable start is off
    truth = write_simulated_session(root, seed=9, noise_sigma_mm=0.1, landmark_noise_px=1.5,
                                    motion_mm=2.0, motion_deg=1.5)
    return root, truth


def _only(truth: SessionTruth, names: set[str]) -> SessionTruth:
    """The same session as if only ``names`` had been clicked."""
    import dataclasses

    views = {k: dataclasses.replace(v, clicked_landmarks_px={n: p for n, p in v.clicked_landmarks_px.items()
                                                             if n in names})
             for k, v in truth.views.items()}
    return dataclasses.replace(truth, views=views)


def test_side_views_share_enough_landmarks_with_the_front(session: tuple[Path, SessionTruth]) -> None:
    _, truth = session
    ideal = bench.landmark_bound(truth)
    former = bench.landmark_bound(_only(truth, FORMER))
    for side in ("right45", "left45"):
        assert former[side]["landmarks"] <= 21 and ideal[side]["landmarks"] >= 35, side
        # no landmark-only method beats the closed-form optimum: the former set could not reach 0.5 deg
        assert former[side]["p90_deg"] > 0.6, side
        assert ideal[side]["p90_deg"] < 0.52, side


def test_landmark_only_registration_with_1mm_noise(session: tuple[Path, SessionTruth]) -> None:
    root, truth = session
    fig = bench.landmark_only_3d_noise(truth, root, noise_mm=1.0, trials=20, with_prior=False)
    bound = bench.landmark_bound(truth)
    for side in ("right45", "left45"):
        f = fig[side]
        assert f["rotation_deg_median"] < 0.4, (side, f)
        assert f["translation_mm_median"] < 0.5 and f["translation_mm_p90"] < 1.0, (side, f)
        # the estimator is efficient: its p90 is that of the closed-form optimum on the true points
        assert f["rotation_deg_p90"] < bound[side]["p90_deg"] + 0.06, (side, f, bound[side])
