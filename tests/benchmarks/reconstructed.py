"""Shared set-ups of the benchmarks: the face model of a simulated subject as the station makes it
(a simulated session, default capture, reconstructed by pipeline.recon; model frame, mm), and a
session's registration inputs as the pipeline prepares them."""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.face_model import FaceModel, load_face_model  # noqa: E402
from pipeline.geometry import Intrinsics, T_scanner_from_model, invert  # noqa: E402
from pipeline.recon.rangemesh import RangeMesh, range_to_mesh  # noqa: E402
from pipeline.recon.run import ReconConfig, load_views, reconstruct  # noqa: E402
from pipeline.recon.spikes import remove_spikes  # noqa: E402
from pipeline.session_format import Session, read_session  # noqa: E402
from simulator.sessions import write_simulated_session  # noqa: E402


def reconstructed_model(seed: int) -> FaceModel:
    """Simulate subject ``seed``'s session, reconstruct it and load the model (in a temporary folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_simulated_session(root / "session", seed=seed)
        reconstruct(read_session(root / "session"), root / "model")
        return load_face_model(root / "model")


@dataclass
class RegistrationInputs:
    meshes: dict[str, RangeMesh]                          # spike-corrected views, scanner frame (mm)
    landmarks: dict[str, dict[str, tuple[float, float]]]  # per view: name -> RGB pixel
    T0: dict[str, NDArray[np.float64]]                    # turntable poses, T_model_from_scanner
    K: Intrinsics                                         # range intrinsics


def registration_inputs(session: Session, cfg: ReconConfig) -> RegistrationInputs:
    """Stages 1–2 of ``session`` as the pipeline runs them (range → mesh → spike correction), with
    each view's landmarks and turntable pose: what the registration takes."""
    views = load_views(session, cfg)
    K, cal = session.calibration.range_intrinsics, session.calibration
    meshes = {v.name: remove_spikes(range_to_mesh(v.range_mm, K, cfg.range_mesh), cfg.range_mesh, cfg.spikes).mesh
              for v in views}
    T0 = {v.name: invert(T_scanner_from_model(v.angle_deg, np.asarray(cal.axis_point_mm),
                                                np.asarray(cal.axis_direction))) for v in views}
    return RegistrationInputs(meshes, {v.name: v.landmarks for v in views}, T0, K)
