"""The reconstruction's kernels built ahead of time (pipeline.recon.compiled): built by the setup,
used without numba, guarded against other argument types, given up for JIT when their source
changed, and giving the same reconstruction as numba's JIT."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.recon import compiled
from pipeline.recon.metrics import closest_among
from pipeline.recon.powell import rotvec_matrix

ROOT = Path(__file__).resolve().parents[1]

_RECONSTRUCT = """
import json, sys
from pathlib import Path
from pipeline.recon.run import ReconConfig, reconstruct
from pipeline.session_format import read_session
res = reconstruct(read_session(Path(sys.argv[1])), Path(sys.argv[2]), ReconConfig(report_images=False), use_cache=False)
import pipeline.recon.powell as powell
print(json.dumps({"ahead_of_time": powell.kernels.ahead_of_time, "numba_imported": "numba" in sys.modules}))
"""


def test_setup_built_the_kernels() -> None:
    assert compiled.MANIFEST.exists(), "not built: run .ci/setup (python -m pipeline.recon.build_kernels)"
    for name in compiled.KERNEL_MODULES:
        mod = importlib.import_module(name)
        assert mod.kernels.ahead_of_time, f"{name} was edited since the build: python -m pipeline.recon.build_kernels"


def test_arguments_are_converted_to_the_signature() -> None:
    convs = compiled.argument_converters("Tuple((int64, boolean[::1]))(float64[:, ::1], int64[::1], float64, boolean)")
    assert len(convs) == 4
    a = convs[0](np.ones((3, 4), np.float32).T)
    assert a.dtype == np.float64 and a.flags["C_CONTIGUOUS"] and a.shape == (4, 3)
    b = np.arange(5, dtype=np.int64)
    assert convs[1](b) is b  # already right: no copy
    assert convs[2](1) == 1.0 and isinstance(convs[2](1), float) and convs[3](1) is True
    with pytest.raises(ValueError, match="dimensions"):
        convs[0](np.ones(3))


def test_built_kernels_take_other_layouts_and_dtypes() -> None:
    # the extension's own wrapper crashes on float32 and reads a strided view as if contiguous
    w = np.array([0.1, -0.2, 0.3], dtype=np.float32)
    assert np.array_equal(rotvec_matrix(w), rotvec_matrix(w.astype(np.float64)))
    rng = np.random.default_rng(0)
    v, f = rng.normal(size=(9, 3)), np.arange(9).reshape(3, 3)
    p = rng.normal(size=(5, 6))[:, ::2]  # every other column: not contiguous
    ptr, cand = np.arange(0, 16, 3), np.tile(np.arange(3), 5)
    got, want = closest_among(p, v, f, ptr, cand), closest_among(np.ascontiguousarray(p), v, f, ptr, cand)
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)
    assert np.allclose(np.linalg.norm(got[0] - p, axis=1), got[1])


def test_an_edited_module_falls_back_to_jit(tmp_path: Path) -> None:
    source = ROOT / "pipeline/recon/metrics.py"
    assert compiled.Kernels("pipeline.recon.metrics", str(source)).ahead_of_time
    edited = tmp_path / "metrics.py"
    edited.write_text(source.read_text() + "\n# edited\n")
    assert not compiled.Kernels("pipeline.recon.metrics", str(edited)).ahead_of_time


@pytest.mark.slow
def test_built_and_jit_kernels_give_the_same_reconstruction(tmp_path: Path) -> None:
    from simulator.sessions import write_simulated_session

    write_simulated_session(tmp_path / "session", seed=3, noise_sigma_mm=0.1)
    out = {}
    for mode, env in (("built", {}), ("jit", {compiled.FORCE_JIT: "1"})):
        r = subprocess.run([sys.executable, "-c", _RECONSTRUCT, str(tmp_path / "session"), str(tmp_path / mode)],
                           capture_output=True, text=True, cwd=ROOT, env={**os.environ, **env})
        assert r.returncode == 0, r.stderr
        out[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["built"] == {"ahead_of_time": True, "numba_imported": False}
    assert out["jit"] == {"ahead_of_time": False, "numba_imported": True}
    for name in ("face.ply", "face.obj", "landmarks.json"):
        assert (tmp_path / "built" / name).read_bytes() == (tmp_path / "jit" / name).read_bytes(), name
    a, b = (json.loads((tmp_path / m / "report.json").read_text()) for m in ("built", "jit"))
    assert a["figures"] == b["figures"] and a["poses_model_from_scanner"] == b["poses_model_from_scanner"]
