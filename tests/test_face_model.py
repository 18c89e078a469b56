"""Round trip of the face model files the animation loads (vertex order must survive)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.face_model import FaceModel, FaceModelError, load_face_model, save_face_model


def _model(rng: np.random.Generator) -> FaceModel:
    v = rng.normal(scale=50.0, size=(40, 3))
    f = rng.integers(0, 40, size=(60, 3))
    uv = rng.uniform(size=(40, 2))
    tex = rng.integers(0, 256, size=(16, 32, 3), dtype=np.uint8)
    return FaceModel(v, f, uv, tex, {"nose_tip": np.array([1.0, 2.0, 3.0])})


def test_round_trip_preserves_order_and_texture(tmp_path: Path) -> None:
    m = _model(np.random.default_rng(1))
    save_face_model(tmp_path, m)
    back = load_face_model(tmp_path)
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-5)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.uv, m.uv, atol=1e-6)
    np.testing.assert_array_equal(back.texture, m.texture)
    np.testing.assert_allclose(back.landmarks["nose_tip"], [1.0, 2.0, 3.0])
    assert (tmp_path / "face.mtl").read_text().strip().endswith("face_texture.png")


def test_missing_file_is_named(tmp_path: Path) -> None:
    save_face_model(tmp_path, _model(np.random.default_rng(2)))
    (tmp_path / "face_texture.png").unlink()
    with pytest.raises(FaceModelError, match="missing face_texture.png"):
        load_face_model(tmp_path)


def test_bad_shapes_rejected() -> None:
    with pytest.raises(FaceModelError, match="uv must be"):
        FaceModel(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((2, 2)), np.zeros((2, 2, 3), np.uint8))
