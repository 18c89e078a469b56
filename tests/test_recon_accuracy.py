"""Reconstruction of a simulated session against its ground truth (figures of tracker issue 6).

One session (seed 1: 0.1 mm depth noise, edge spikes, 1 px landmark clicks, a 0.3 mm forehead
wrinkle) is reconstructed once for the whole module; the benchmark prints the same figures over
several subjects (tests/benchmarks/bench_reconstruction.py).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from pipeline.face_model import load_face_model
from pipeline.recon import evaluate as ev
from pipeline.recon.metrics import MeshDistance
from pipeline.recon.reduce import reduction_error
from pipeline.recon.run import ReconConfig, ReconResult, config_from_dict, reconstruct
from pipeline.session_format import read_session
from simulator.head import Identity, build_head, face_layout
from simulator.sessions import SessionTruth, write_simulated_session

pytestmark = pytest.mark.slow

# the benchmark holds the comparison against the simulator's truth; the test asserts on the same figures
_spec = importlib.util.spec_from_file_location("bench_reconstruction",
                                               Path(__file__).parent / "benchmarks" / "bench_reconstruction.py")
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)
accuracy, face_region, head_frame = bench.accuracy, bench.face_region, bench.head_frame


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SessionTruth, ReconResult, dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("recon-acc")
    root = tmp / "session"
    truth = write_simulated_session(root, seed=1, noise_sigma_mm=0.1, landmark_noise_px=1.0, wrinkle_depth_mm=0.3)
    res = reconstruct(read_session(root), tmp / "out", ReconConfig())
    return root, truth, res, accuracy(res, truth, root)


def test_icp_registration(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    for view, e in run[3]["icp_registration"].items():
        assert e["rotation_deg"] < 0.05, view
        assert e["translation_mm"] < 0.05, view


def test_merged_surface_against_truth(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    m = run[3]["merged_face"]
    assert m["n"] > 10000
    assert m["rms_mm"] <= 0.1
    assert abs(m["bias_mm"]) < 0.02


def test_merged_surface_p99(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    assert run[3]["merged_face"]["p99_mm"] <= 0.3


def test_wrinkle_survives(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    _, truth, res, _ = run
    ident = Identity(**{k: (tuple(v) if isinstance(v, list) else v)  # type: ignore[arg-type]
                        for k, v in truth.identity.items()})
    flat = build_head(ident.replace(wrinkle_depth_mm=0.0))
    wy = face_layout(ident).wrinkle_y
    vh = head_frame(res, truth, res.full_mesh.vertices)
    band = (np.abs(vh[:, 1] - wy) < 0.8) & (np.abs(vh[:, 0]) < 30) & ~res.full_mesh.filled
    assert band.sum() > 50
    depth = -ev.signed_offsets(vh[band], flat.vertices, flat.faces).mean()
    # the truth mesh samples the wrinkle's Gaussian profile: compare with its own depth in the band
    true_depth = -ev.signed_offsets(apply_band(truth, band, vh), flat.vertices, flat.faces).mean()
    assert true_depth > 0.2
    assert depth > 0.67 * true_depth, (depth, true_depth)


def apply_band(truth: SessionTruth, band: np.ndarray, vh: np.ndarray) -> np.ndarray:
    """Closest points of the true (wrinkled) surface to the reconstructed band vertices."""
    q, _, _ = MeshDistance(truth.vertices_head, truth.faces).closest(vh[band])
    return q


def test_no_interior_holes_and_filled_patches(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    _, _, res, acc = run
    assert acc["interior_holes"] == 0
    assert res.report["figures"]["edit"]["holes_filled"] > 0
    # one surface: no small piece the triangulation split off survives (subject 1 had two)
    f = res.full_mesh.faces
    inc = sp.csr_matrix((np.ones(f.size), (f.ravel(), np.repeat(np.arange(len(f)), 3))),
                        shape=(len(res.full_mesh.vertices), len(f)))
    assert connected_components(inc @ inc.T, directed=False)[0] == 1
    # an oriented surface, full and reduced: every edge in at most two triangles, each direction once
    for faces in (f, res.model.faces):
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        assert np.unique(directed, axis=0, return_counts=True)[1].max() == 1
        assert np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)[1].max() <= 2
    assert acc["filled_patches_outside_nostrils"]["rms_mm"] <= 0.4
    assert acc["filled_patches_all"]["rms_mm"] <= 0.4  # incl. nostril openings (cavities in the truth)


def test_spikes(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    s = run[3]["spikes"]
    assert s["injected"] > 200
    # the 0.99, met on each of the benchmark's subjects (docs/reconstruction.md, Figures)
    assert s["removed_fraction"] >= 0.99
    assert s["good_removed_fraction"] < 0.01
    # by the injected offset along the ray: the misses are the small ones, at creases and silhouettes
    bins = s["by_injected_offset_mm"]
    assert bins["2.0-3.0"]["removed_fraction"] >= 0.97 and bins["3.0-5.0"]["removed_fraction"] >= 0.97


def test_the_rescan_finds_spikes_a_single_scan_misses(
        run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]], tmp_path: Path) -> None:
    root, truth, res, acc = run
    fig = res.report["figures"]
    for view, r in fig["rescan"].items():
        assert r["used"], (view, r)
        assert 0 < r["replaced"] == fig["spikes"][view]["rescan_replaced"] <= fig["spikes"][view]["removed"]
        assert r["averaged"] > 0.8 * fig["range_mesh"][view]["samples"]
    single = reconstruct(read_session(root), tmp_path, config_from_dict(
        {"rescan": {"enabled": False}, "report_images": False, "reduction_figures": False}), use_cache=False)
    assert not any(r["used"] for r in single.report["figures"]["rescan"].values())
    alone = bench.spike_figures(single, truth, root)
    with_rescan = acc["spikes"]
    assert with_rescan["removed"] > alone["removed"]
    # and removes fewer good samples: two scans that agree need a spike's margin (SpikeConfig.confirmed_mm)
    assert with_rescan["good_removed"] < alone["good_removed"]


def test_reduction(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    res = run[2]
    red = res.report["figures"]["reduce"]
    assert abs(red["reduction"] - 0.70) < 0.01
    e = reduction_error(res.full_mesh.vertices, res.full_mesh.faces, res.model.vertices, res.model.faces)
    assert float(e["rms_mm"]) <= 0.03  # type: ignore[arg-type]
    assert float(e["border_moved_max_mm"]) <= 0.2  # type: ignore[arg-type]


def test_reduction_hausdorff(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    red = run[3]["reduction"]
    assert red["face_hausdorff_mm"] <= 0.2
    assert red["hausdorff_mm"] <= 0.2  # whole mesh (the repair holds 0.1 mm)


def test_texture(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    _, truth, res, acc = run
    for view, t in acc["texture"].items():
        if isinstance(t, dict):
            assert t["psnr_lit_db"] >= 30.0, view
    # every triangle in the face region is seen by some view (none needs the inpainting)
    m = res.model
    face_tri = face_region(truth, head_frame(res, truth, m.vertices[m.faces].mean(axis=1)))
    assert not np.any(res.texture.inpainted & face_tri)


def test_outputs_and_report(run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    _, truth, res, _ = run
    out = res.out_dir
    for name in ("face.ply", "face.obj", "face.mtl", "face_texture.png", "face.glb", "landmarks.json",
                 "report.json", "report.md"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    for stage in ("rescan", "range_mesh", "spikes", "registration", "merge", "edit", "reduce", "texture"):
        assert stage in rep["figures"]
    assert {p["stage"] for p in rep["provenance"]} >= {"registration", "freespace", "merge", "edit", "reduce",
                                                        "texture"}
    # the cross-view test's removals are counted with stage 2's
    assert all(0 < f["free_space_removed"] <= f["removed"] for f in rep["figures"]["spikes"].values())
    md = (out / "report.md").read_text()
    # each side view's landmarks with their share of the Mahalanobis weight after the reweighting
    for lm in rep["figures"]["registration"]["landmark"].values():
        w = lm["robust_weight"]
        assert set(w) == set(lm["landmarks"]) and all(0.0 <= x <= 1.0 for x in w.values()) and max(w.values()) > 0.9
        assert lm["downweighted"] == [k for k in lm["landmarks"] if w[k] < 0.5]
        assert f"down-weighted {', '.join(lm['downweighted']) or 'none'})" in md
    images = [line.split("(")[1].rstrip(")") for line in md.splitlines() if line.startswith("![")]
    assert len(images) >= 8 and all((out / p).is_file() for p in images)
    model = load_face_model(out)
    np.testing.assert_allclose(model.vertices, res.model.vertices, atol=1e-4)
    # landmarks in the model frame land near the true ones
    lm_h = head_frame(res, truth, np.array(list(model.landmarks.values())))
    err = [np.linalg.norm(p - truth.landmarks_head[n]) for n, p in zip(model.landmarks, lm_h, strict=True)]
    assert np.median(err) < 1.5
    # every landmark clicked in any view is in landmarks.json, with how it was lifted in report.json
    clicked = {n for v in truth.views.values() for n in v.clicked_landmarks_px}
    assert set(model.landmarks) == clicked
    how = rep["figures"]["landmarks"]
    assert how["not_lifted"] == [] and set(how["landmarks"]) == clicked
    assert how["methods"]["range"] > 0 and how["methods"]["ray"] > 0


# landmarks the range data cannot give (dark pupils, the menton under the chin, tragi at the scan border)
RAY_CAST_LANDMARKS = ("right_pupil", "left_pupil", "menton", "right_tragus", "left_tragus")


def test_landmarks_without_range_are_ray_cast(tmp_path: Path) -> None:
    """Exact clicks (no click noise), so the error is the lifting's own: every landmark within 2 mm of
    the truth, those without a range sample in some view included (bench: 1 px clicks, 3 subjects)."""
    root = tmp_path / "session"
    truth = write_simulated_session(root, seed=1, noise_sigma_mm=0.1, landmark_noise_px=0.0)
    res = reconstruct(read_session(root), tmp_path / "out",
                      ReconConfig(report_images=False, reduction_figures=False), use_cache=False)
    lm = res.model.landmarks
    how = res.report["figures"]["landmarks"]["landmarks"]
    assert {n for v in truth.views.values() for n in v.clicked_landmarks_px} == set(lm)
    cast = [n for n in RAY_CAST_LANDMARKS if any(c["method"] != "range" for c in how[n]["views"].values())]
    assert {"right_pupil", "left_pupil"} <= set(cast)  # the pupils give no laser return
    names = list(lm)
    err = np.linalg.norm(head_frame(res, truth, np.array([lm[n] for n in names]))
                         - np.array([truth.landmarks_head[n] for n in names]), axis=1)
    errs = dict(zip(names, err, strict=True))
    assert max(errs[n] for n in RAY_CAST_LANDMARKS) <= 2.0, {n: round(errs[n], 2) for n in RAY_CAST_LANDMARKS}
    assert np.median(err) <= 0.5
    # with exact clicks, landmark registration is inside the figure: the MAP estimate with the
    # turntable prior (the pipeline's pose) and the landmarks alone (Mahalanobis weights, no prior)
    for poses in (res.registration.T_landmark, res.registration.T_landmark_alone):
        for view, e in ev.pose_errors(poses, bench.true_poses(truth), "front", np.array([0.0, 0.0, 900.0])).items():
            assert e["rotation_deg"] < 0.5 and e["translation_mm"] < 1.0, view


def test_changed_parameter_recomputes_only_downstream(
        run: tuple[Path, SessionTruth, ReconResult, dict[str, Any]]) -> None:
    root, _, res, _ = run
    cfg = config_from_dict({"reduce": {"reduction": 0.6}, "report_images": False})
    again = reconstruct(read_session(root), res.out_dir, cfg)
    cached = {p["stage"]: p["cached"] for p in again.report["provenance"]}
    assert all(cached[k] for k in cached if k.startswith(("rescan", "rangemesh", "spikes")))
    assert cached["registration"] and cached["merge"] and cached["edit"]
    assert not cached["reduce"] and not cached["texture"]
    assert abs(again.report["figures"]["reduce"]["reduction"] - 0.6) < 0.01
