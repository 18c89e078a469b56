"""The face model of a simulated subject as the station makes it: a simulated session (default
capture) reconstructed by pipeline.recon, for the animation benchmarks (model frame, mm)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.face_model import FaceModel, load_face_model  # noqa: E402
from pipeline.recon.run import reconstruct  # noqa: E402
from pipeline.session_format import read_session  # noqa: E402
from simulator.sessions import write_simulated_session  # noqa: E402


def reconstructed_model(seed: int) -> FaceModel:
    """Simulate subject ``seed``'s session, reconstruct it and load the model (in a temporary folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_simulated_session(root / "session", seed=seed)
        reconstruct(read_session(root / "session"), root / "model")
        return load_face_model(root / "model")
