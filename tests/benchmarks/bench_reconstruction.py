"""Reconstruction benchmark: accuracy figures, time per stage, wall time and peak memory over several
simulated subjects (wall time of `reconstruct` in this process, `wall_s`, and of the whole
`station reprocess` command run as a child process, `command_wall_s`; a forked child's peak RSS
counts the parent's pages, so memory is this process's peak).
Prints JSON. Run: ``.venv/bin/python tests/benchmarks/bench_reconstruction.py [--seeds 1 2 3]``;
``--spikes-only`` prints the spike figures alone (fast enough for many subjects, e.g. ``--seeds 101 … 140``);
``--fill-only [--config FILE]`` the filled patches' figures alone, with a reprocess config's settings.

Per subject it writes simulated sessions (0.1 mm depth noise, 1 px clicks, 0.3 mm wrinkle; exact
clicks; and two with head motion between views (σ 2 mm, 1.5° per view) for the landmark figures:
0.74 px clicks, i.e. 1 mm RMS along the surface at 0.96 mm per RGB px, the issue's 1 mm landmark
noise, and 1.5 px clicks, ≈ 2 mm), reconstructs them, and compares against the simulator's truth.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.geometry import apply, invert, range_to_points
from pipeline.recon import evaluate as ev
from pipeline.recon.metrics import MeshDistance
from pipeline.recon.reduce import QUICK_K, mesh_distances, reduction_error
from pipeline.recon.run import ReconConfig, ReconResult, reconstruct
from pipeline.render import Lighting, Renderer
from pipeline.session_format import read_session
from simulator.optics import OpticsConfig, ScannerOptics, SceneMesh
from simulator.sessions import SessionTruth, write_simulated_session

FACE_MARGIN_MM = 8.0
REDUCTION_EXACT_MM = 0.02  # face-region reduction distances above this are computed exactly


def face_region(truth: SessionTruth, vertices_head: np.ndarray) -> np.ndarray:
    """Vertices (head frame) inside the face: between the tragi in x, menton to above the brows in y,
    in front of the ears in z."""
    lm = truth.landmarks_head
    x_lim = 0.5 * abs(lm["left_cheekbone"][0] - lm["right_cheekbone"][0])
    y_lo = lm["menton"][1]
    y_hi = max(lm["left_brow_outer"][1], lm["right_brow_outer"][1]) + 30.0
    z_lo = 0.5 * (lm["left_tragus"][2] + lm["right_tragus"][2]) + 20.0
    x, y, z = vertices_head.T
    return (np.abs(x) <= x_lim) & (y >= y_lo) & (y <= y_hi) & (z >= z_lo)


def head_frame(result: ReconResult, truth: SessionTruth, vertices_model: np.ndarray) -> np.ndarray:
    """Reconstruction model frame → true head frame, through the reference (front) view."""
    ref = next(v for v in truth.views.values() if v.view_id.startswith("front"))
    T = invert(ref.T_scanner_from_head) @ invert(result.registration.T_final["front"])
    return apply(T, vertices_model)


def true_poses(truth: SessionTruth) -> dict[str, np.ndarray]:
    """head_from_scanner of each view by view name: the relative poses registration must recover."""
    return {vid.rsplit("-", 1)[0]: invert(v.T_scanner_from_head) for vid, v in truth.views.items()}


def accuracy(result: ReconResult, truth: SessionTruth, session_root: Path, face_depth_mm: float = 900.0
             ) -> dict[str, Any]:
    """Every accuracy figure of one reconstruction against its ground truth. The pose errors'
    translations are taken at ``face_depth_mm`` on the front view's optical axis (the face, for
    the turntable axis at 1000 mm)."""
    reg = result.registration
    Tt = true_poses(truth)
    centre = np.array([0.0, 0.0, face_depth_mm])
    out: dict[str, Any] = {"landmark_registration": ev.pose_errors(reg.T_landmark, Tt, "front", centre),
                           "icp_registration": ev.pose_errors(reg.T_final, Tt, "front", centre)}
    fm = result.full_mesh
    vh = head_frame(result, truth, fm.vertices)
    face = face_region(truth, vh)
    d = ev.signed_offsets(vh, truth.vertices_head, truth.faces)
    out["merged_face"] = ev.summary(np.abs(d[face & ~fm.filled]))
    out["merged_face"]["bias_mm"] = float(d[face & ~fm.filled].mean())
    out["merged_all"] = ev.summary(np.abs(d[~fm.filled]))
    out["filled_patches"] = ev.summary(np.abs(d[fm.filled & face]))
    out["filled_patches_all"] = ev.summary(np.abs(d[fm.filled]))
    # the nostril openings are cavities in the truth: a patch closing them is 1-2 mm from the walls
    lm = truth.landmarks_head
    nostril = np.zeros(len(vh), dtype=bool)
    for side in ("left", "right"):
        c = 0.5 * (lm[f"{side}_alar"] + lm["subnasale"])
        nostril |= np.linalg.norm(vh - c, axis=1) < 8.0
    out["filled_patches_outside_nostrils"] = ev.summary(np.abs(d[fm.filled & ~nostril]))
    out["interior_holes"] = int(result.report["figures"]["edit"]["open_boundaries"] - 1)
    out["spikes"] = spike_figures(result, truth, session_root)
    # exact distances for the largest 1 % (a k-nearest-centroid search alone overestimates next to
    # the reduced mesh's large triangles: up to 40× with k = 8, and still 0.07 instead of 0.002 mm
    # on a test bump with k = 64)
    red = reduction_error(fm.vertices, fm.faces, result.model.vertices, result.model.faces)
    out["reduction"] = {"vertices_in": len(fm.vertices), "vertices_out": len(result.model.vertices),
                        "reduction": 1.0 - len(result.model.vertices) / len(fm.vertices),
                        **{k: red[k] for k in ("rms_mm", "hausdorff_mm", "border_moved_max_mm")}}
    # the same inside the face region (the worst vertices overall sit in folds beside the ears)
    rv_h = head_frame(result, truth, result.model.vertices)
    d_fr = mesh_distances(fm.vertices[face], MeshDistance(result.model.vertices, result.model.faces, k=QUICK_K),
                          REDUCTION_EXACT_MM)[0]
    rface = face_region(truth, rv_h)
    d_rf = mesh_distances(result.model.vertices[rface], MeshDistance(fm.vertices, fm.faces, k=QUICK_K),
                          REDUCTION_EXACT_MM)[0]
    out["reduction"]["face_rms_mm"] = float(np.sqrt(np.mean(d_fr**2)))
    out["reduction"]["face_hausdorff_mm"] = float(max(d_fr.max(), d_rf.max()))
    out["reduction"]["face_p999_mm"] = float(np.percentile(np.concatenate([d_fr, d_rf]), 99.9))
    out["texture"] = texture_psnr(result, truth, session_root)
    return out


def spike_figures(result: ReconResult, truth: SessionTruth, session_root: Path) -> dict[str, Any]:
    """The spike stages' removals (stage 2 and the free-space test) against the injected spikes,
    over every view of one session: counts, fractions, by injected offset, and the misses."""
    s = read_session(session_root)
    det, inj, good, good_rm = 0, 0, 0, 0
    offset: list[np.ndarray] = []
    off_surface: list[np.ndarray] = []
    caught: list[np.ndarray] = []
    for vid, vt in truth.views.items():
        name = vid.rsplit("-", 1)[0]
        assert vt.spike_mask is not None and vt.true_depth_mm is not None, \
            "the spike figures need the simulator's full (.npz) truth"
        removed = result.spike_masks[name]
        gone = removed | result.spike_excluded[name]
        rng = s.load_range_mm(s.view(vid))
        present = np.isfinite(rng)
        inj += int((vt.spike_mask & present).sum())
        det += int((vt.spike_mask & present & gone).sum())
        good += int((~vt.spike_mask & present).sum())
        good_rm += int((~vt.spike_mask & present & removed).sum())
        sp = vt.spike_mask & present
        # the injected offset: the simulator moves a spiked sample's depth 1-4 mm towards the
        # scanner at a fixed pixel (along its ray); true minus measured depth recovers it up to
        # the sample's noise (σ ≈ 0.1 mm) and quantisation
        offset.append((vt.true_depth_mm - rng)[sp])
        # its distance off the true surface is that offset × cos(incidence): at grazing incidence
        # a 1 mm spike ends up 0.3 mm off the surface (why bins by that distance had spikes < 1 mm)
        pts = apply(invert(vt.T_scanner_from_head), range_to_points(rng, vt.K_range)[sp])
        off_surface.append(np.abs(ev.signed_offsets(pts, truth.vertices_head, truth.faces)))
        caught.append(gone[sp])
    off, got, perp = np.concatenate(offset), np.concatenate(caught), np.concatenate(off_surface)
    return {
        "injected": inj, "removed": det, "removed_fraction": det / max(inj, 1),
        "good": good, "good_removed": good_rm, "good_removed_fraction": good_rm / max(good, 1),
        "by_injected_offset_mm": {
            f"{lo}-{hi}": {"injected": int(k.sum()), "removed_fraction": float(got[k].mean()) if k.any() else None}
            for lo, hi in ((0.0, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, 5.0))
            for k in [(off >= lo) & (off < hi)]},
        "off_surface_mm_p10_p50_p90": [float(x) for x in np.percentile(perp, [10, 50, 90])] if len(perp) else None,
        # how far the spikes left in the mesh sit off the true surface (mm): what they cost
        "missed_off_surface_mm": sorted(round(float(x), 3) for x in perp[~got]),
        "missed_injected_offset_mm": sorted(round(float(x), 3) for x in off[~got]),
        # spike-stage removals that another view saw as surface, put back after registration
        "confirmed_restored": int(sum(f.get("confirmed_restored", 0)
                                      for f in result.report["figures"]["spikes"].values())),
    }


def ground_truth_rgb(truth: SessionTruth, session_root: Path) -> dict[str, np.ndarray]:
    """The simulator's noise-free RGB of every view: its own camera model (lighting, pixel aperture,
    exposure) with exposure jitter and read noise off, on the true surface at the true pose."""
    s = read_session(session_root)
    optics = ScannerOptics(OpticsConfig(noise_sigma_mm=0.0, spikes=False, rgb_exposure_jitter=0.0,
                                        rgb_read_noise=0.0))
    mesh = SceneMesh("truth", truth.vertices_head, truth.faces, truth.uv, truth.albedo, truth.T_model_from_head)
    out = {}
    try:
        for vid, vt in truth.views.items():
            rec = s.view(vid)
            out[vid] = optics.scan(mesh, vt.T_scanner_from_head, vt.K_range, rec.scan_settings,
                                   np.random.default_rng(0)).rgb
    finally:
        optics.close()
    return out


def _fit_psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> tuple[float, list[float]]:
    """PSNR after one least-squares gain per channel (absolute exposure is not recoverable)."""
    a = img[mask].astype(np.float64)
    b = ref[mask].astype(np.float64)
    g = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-9)
    fitted = np.clip(img.astype(np.float64) * g, 0, 255).astype(np.uint8)
    return ev.psnr(fitted, ref, mask), [float(x) for x in g]


def texture_psnr(result: ReconResult, truth: SessionTruth, session_root: Path) -> dict[str, Any]:
    """Texture against the truth, per view camera, over the face region:

    - psnr_albedo_db: the model rendered unlit vs the true head rendered unlit with its albedo;
    - psnr_lit_db: the model rendered with the capture lighting vs the simulator's noise-free image.
    One gain per channel is fitted first (the texture's absolute exposure is the reference view's,
    which carries that capture's exposure jitter). Then the triangles no view saw, which the stage
    inpainted: count and area over the mesh and in the face region, and how many of them a camera
    does see on the true surface (at the closest true point; the stage's own depth test)."""
    m = result.model
    gt = ground_truth_rgb(truth, session_root)
    tcfg = ReconConfig().texture
    lighting = Lighting(ambient=tcfg.ambient, lights=tcfg.lights, specular=0.05, shininess=25.0)
    uv_gl = np.stack([m.uv[:, 0], 1.0 - m.uv[:, 1]], axis=1)
    uv_true = truth.uv
    out: dict[str, Any] = {}
    # the inpainted triangles on the true geometry: closest true-surface point of each centroid
    inp_idx = np.flatnonzero(result.texture.inpainted)
    q_true, n_true = closest_true(truth, head_frame(result, truth, m.vertices[m.faces[inp_idx]].mean(axis=1)))
    seen_true = np.zeros(len(inp_idx), dtype=bool)
    ren = Renderer(400, 400)
    try:
        for vid, vt in truth.views.items():
            name = vid.rsplit("-", 1)[0]
            K = vt.K_range.rgb()
            T_s_m = invert(result.registration.T_final[name])
            seen_true |= seen_on_truth(ren, truth, vt.T_scanner_from_head, K, q_true, n_true)
            ours = ren.render(m.vertices, m.faces, K, T_cam_from_mesh=T_s_m, uv=uv_gl, texture=m.texture,
                              outputs=("color", "tri_id"))
            ours_lit = ren.render(m.vertices, m.faces, K, T_cam_from_mesh=T_s_m, uv=uv_gl, texture=m.texture,
                                  lighting=lighting, outputs=("color",))
            true_alb = ren.render(truth.vertices_head, truth.faces, K, T_cam_from_mesh=vt.T_scanner_from_head,
                                  uv=uv_true, texture=truth.albedo, outputs=("color",))
            fr = ren.render(truth.vertices_head, truth.faces, K, T_cam_from_mesh=vt.T_scanner_from_head,
                            colors=face_region(truth, truth.vertices_head)[:, None].repeat(3, 1).astype(float),
                            outputs=("albedo",))
            assert ours.color is not None and ours.tri_id is not None and ours_lit.color is not None
            assert true_alb.color is not None and fr.albedo is not None
            mask = (ours.tri_id >= 0) & (fr.albedo[..., 0] > 128)
            p_alb, g_alb = _fit_psnr(ours.color, true_alb.color, mask)
            p_lit, _ = _fit_psnr(ours_lit.color, gt[vid], mask)
            out[name] = {"psnr_albedo_db": p_alb, "psnr_lit_db": p_lit, "gain": g_alb, "pixels": int(mask.sum())}
    finally:
        ren.release()
    # triangles no view sees, coloured by the harmonic fill instead (whole mesh and face region)
    tf = result.report["figures"]["texture"]
    out["triangles_inpainted"] = tf["triangles_inpainted"]
    out["inpainted_area_mm2"] = tf["inpainted_area_mm2"]
    m = result.model
    face_tri = face_region(truth, head_frame(result, truth, m.vertices[m.faces].mean(axis=1)))
    inp = result.texture.inpainted & face_tri
    area = 0.5 * np.linalg.norm(np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                                         m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]]), axis=1)
    out["face_triangles_inpainted"] = int(inp.sum())
    out["face_inpainted_area_mm2"] = float(area[inp].sum())
    # of those, how many some camera sees on the true surface (data that exists but was not used)
    out["inpainted_seen_on_truth"] = int(seen_true.sum())
    out["face_inpainted_seen_on_truth"] = int((seen_true & face_tri[inp_idx]).sum())
    return out


def closest_true(truth: SessionTruth, points_head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest true-surface points (N, 3, head frame) and their triangles' unit normals."""
    if len(points_head) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    q, _, t = MeshDistance(truth.vertices_head, truth.faces).closest(points_head)
    v, f = truth.vertices_head, truth.faces
    n = np.cross(v[f[t, 1]] - v[f[t, 0]], v[f[t, 2]] - v[f[t, 0]])
    return q, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def seen_on_truth(ren: Renderer, truth: SessionTruth, T_scanner_from_head: np.ndarray, K: Any, q: np.ndarray,
                  n: np.ndarray) -> np.ndarray:
    """Whether a camera sees true-surface points q (N, 3, head frame, normals n): facing it, in the
    image, and hidden by no nearer true surface (the texture stage's own depth test)."""
    from pipeline.geometry import project_points
    from pipeline.recon.texture import occluded

    if len(q) == 0:
        return np.zeros(0, dtype=bool)
    rr = ren.render(truth.vertices_head, truth.faces, K, T_cam_from_mesh=T_scanner_from_head,
                    normals=np.zeros_like(truth.vertices_head), outputs=("depth",))
    assert rr.depth_mm is not None
    ps = apply(T_scanner_from_head, q)
    uv = np.rint(project_points(ps, K)).astype(int)
    h, w = rr.depth_mm.shape
    inimg = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
    zmap = rr.depth_mm[np.clip(uv[:, 1], 0, h - 1), np.clip(uv[:, 0], 0, w - 1)].astype(np.float64)
    cosv = -np.sum((n @ T_scanner_from_head[:3, :3].T) * ps / np.linalg.norm(ps, axis=1, keepdims=True), axis=1)
    return np.asarray(inimg & (cosv > 0) & ~occluded(zmap, ps[:, 2], cosv, K.fx, ReconConfig().texture.depth_tol_mm))


def landmark_bound(truth: SessionTruth, noise_mm: float = 1.0, trials: int = 500) -> dict[str, dict[str, float]]:
    """Rotation error of the closed-form optimum on *ideal* 3-D landmarks (the true positions of all
    landmarks clicked in both views, plus isotropic noise of ``noise_mm`` RMS in each view): the
    floor any landmark-only method meets with this landmark set."""
    from pipeline.recon.register import kabsch, rotation_angle_deg

    rng = np.random.default_rng(0)
    vis = {vid.rsplit("-", 1)[0]: set(v.clicked_landmarks_px) for vid, v in truth.views.items()}
    out = {}
    for side in (n for n in vis if n != "front"):
        common = sorted(vis[side] & vis["front"])
        P = np.array([truth.landmarks_head[k] for k in common])
        sd = noise_mm / np.sqrt(3.0)
        e = [rotation_angle_deg(kabsch(P + rng.normal(0, sd, P.shape), P + rng.normal(0, sd, P.shape))[:3, :3])
             for _ in range(trials)]
        out[side] = {"landmarks": len(common), "median_deg": float(np.median(e)),
                     "p90_deg": float(np.percentile(e, 90))}
    return out


LIFT_NAMES = ("right_pupil", "left_pupil", "menton", "right_tragus", "left_tragus")


def landmark_errors(result: ReconResult, truth: SessionTruth) -> dict[str, Any]:
    """Distance (mm) of every landmark in landmarks.json from the true one, and how it was lifted."""
    lm = result.model.landmarks
    how = result.report["figures"]["landmarks"]["landmarks"]
    names = list(lm)
    err = np.linalg.norm(head_frame(result, truth, np.array([lm[n] for n in names]))
                         - np.array([truth.landmarks_head[n] for n in names]), axis=1)
    clicked = {n for v in truth.views.values() for n in v.clicked_landmarks_px}
    return {"clicked": len(clicked), "in_landmarks_json": len(set(lm) & clicked),
            "median_mm": float(np.median(err)), "p90_mm": float(np.percentile(err, 90)), "max_mm": float(err.max()),
            "without_range": {n: {"error_mm": float(e), "combined": how[n]["combined"],
                                  "methods": {v: c["method"] for v, c in how[n]["views"].items()}}
                              for n, e in zip(names, err, strict=True) if n in LIFT_NAMES}}


def landmark_only_3d_noise(truth: SessionTruth, session_root: Path, noise_mm: float = 1.0,
                           trials: int = 100, with_prior: bool = True) -> dict[str, Any]:
    """The issue's condition as stated: landmark-only registration (the pipeline's consensus + Powell,
    from the turntable start) on the true 3-D landmarks of each view, every point perturbed by
    ``noise_mm`` RMS (isotropic, so equal weights); all landmarks clicked in both views. Median and
    p90 over trials, for the landmarks alone and (``with_prior``) for the MAP estimate with the
    turntable prior."""
    from pipeline.geometry import T_scanner_from_model
    from pipeline.recon.register import RegistrationConfig, solve_landmarks

    s = read_session(session_root)
    cal = s.calibration
    cfg = RegistrationConfig()
    rng = np.random.default_rng(0)
    T0 = {v.name: invert(T_scanner_from_model(v.measured_angle_deg, np.asarray(cal.axis_point_mm),
                                              np.asarray(cal.axis_direction))) for v in s.accepted_views()}
    tv = {vid.rsplit("-", 1)[0]: v for vid, v in truth.views.items()}
    Tt = true_poses(truth)
    c = np.array([0.0, 0.0, 900.0])
    out: dict[str, Any] = {}
    for side in (n for n in tv if n != "front"):
        common = sorted(set(tv[side].clicked_landmarks_px) & set(tv["front"].clicked_landmarks_px))
        P = np.array([truth.landmarks_head[k] for k in common])
        Ps, Pf = apply(tv[side].T_scanner_from_head, P), apply(tv["front"].T_scanner_from_head, P)
        sd = noise_mm / np.sqrt(3.0)
        err: dict[str, list[tuple[float, float]]] = {"alone": [], "map": []} if with_prior else {"alone": []}
        for _ in range(trials):
            src = apply(T0[side], Ps + rng.normal(0, sd, P.shape))
            dst = apply(T0["front"], Pf + rng.normal(0, sd, P.shape))
            for kind, prior_on in (("alone", False), ("map", True))[:2 if with_prior else 1]:
                M = solve_landmarks(src, dst, np.ones(len(P)), cfg, prior_on=prior_on)[0]
                e = ev.pose_errors({"front": T0["front"], side: M @ T0[side]}, Tt, "front", c)[side]
                err[kind].append((e["rotation_deg"], e["translation_mm"]))
        out[side] = {"landmarks": len(common)}
        for kind, rows in err.items():
            a = np.array(rows)
            sfx = "" if kind == "alone" else "_map"
            out[side].update({f"rotation_deg_median{sfx}": float(np.median(a[:, 0])),
                              f"rotation_deg_p90{sfx}": float(np.percentile(a[:, 0], 90)),
                              f"translation_mm_median{sfx}": float(np.median(a[:, 1])),
                              f"translation_mm_p90{sfx}": float(np.percentile(a[:, 1], 90))})
    return out


def benchmark_session(root: Path, seed: int, rescan: bool = True) -> SessionTruth:
    """Subject ``seed``'s main session: 0.1 mm depth noise, spikes, 1 px clicks, 0.3 mm wrinkle, and
    each view's re-scan as the station takes it (``rescan=False``: single scans, the same primary scans)."""
    return write_simulated_session(root, seed=seed, noise_sigma_mm=0.1, landmark_noise_px=1.0, wrinkle_depth_mm=0.3,
                                   rescan=rescan)


def spikes_only(seeds: list[int], work: Path, rescan: bool = True) -> dict[str, Any]:
    """The spike figures alone over many subjects (each main session reconstructed without report
    images and reduction figures): per subject and their spread."""
    subs: dict[str, Any] = {}
    cfg = ReconConfig(report_images=False, reduction_figures=False)
    for seed in seeds:
        root = work / f"s{seed}"
        truth = benchmark_session(root, seed, rescan)
        res = reconstruct(read_session(root), work / f"out{seed}", cfg, use_cache=False)
        f = spike_figures(res, truth, root)
        subs[str(seed)] = {k: f[k] for k in ("injected", "removed", "removed_fraction", "good", "good_removed",
                                             "good_removed_fraction", "missed_injected_offset_mm")}
    rem = [s["removed_fraction"] for s in subs.values()]
    good = [s["good_removed_fraction"] for s in subs.values()]
    return {"subjects": subs, "summary": {
        "subjects": len(subs), "removed_min": min(rem), "removed_median": float(np.median(rem)),
        "good_removed_max": max(good), **pooled_spikes(list(subs.values())),
        "subjects_removed_at_least_99pc": sum(r >= 0.99 for r in rem),
        "subjects_good_removed_below_1pc": sum(g < 0.01 for g in good)}}


def fill_only(seeds: list[int], work: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """The filled patches' figures alone over many subjects, with the given config sections (as in
    `station reprocess --config`): filled vertices, their RMS against the truth (all, and outside the
    nostril openings) and the face triangles the texture inpaints; per subject and the worst."""
    from pipeline.recon.run import config_from_dict
    cfg = config_from_dict({**overrides, "report_images": False, "reduction_figures": False})
    subs: dict[str, Any] = {}
    for seed in seeds:
        root = work / f"s{seed}"
        truth = benchmark_session(root, seed)
        res = reconstruct(read_session(root), work / f"out{seed}", cfg, use_cache=False)
        fm, m = res.full_mesh, res.model
        d = ev.signed_offsets(head_frame(res, truth, fm.vertices), truth.vertices_head, truth.faces)
        face_tri = face_region(truth, head_frame(res, truth, m.vertices[m.faces].mean(axis=1)))
        subs[str(seed)] = {"filled_vertices": int(fm.filled.sum()),
                           "filled_rms_mm": float(np.sqrt(np.mean(d[fm.filled] ** 2))),
                           "filled_outside_nostrils_rms_mm": accuracy_fill(res, truth),
                           "face_triangles_inpainted": int((res.texture.inpainted & face_tri).sum()),
                           "cells_on_doubtful_data": res.report["figures"]["edit"]["cells_on_doubtful_data"]}
    rms = [s["filled_rms_mm"] for s in subs.values()]
    return {"config": overrides, "subjects": subs, "summary": {
        "subjects": len(subs), "filled_rms_mm_max": max(rms), "filled_rms_mm_mean": float(np.mean(rms)),
        "subjects_filled_rms_at_most_0.4mm": sum(r <= 0.4 for r in rms),
        "face_triangles_inpainted_max": max(s["face_triangles_inpainted"] for s in subs.values())}}


def pooled_spikes(figures: list[dict[str, Any]]) -> dict[str, float]:
    """Spike and good-sample removal over all the given sessions' views together (`spike_figures`
    of each): the detection rate of the test set as a whole."""
    def rate(num: str, den: str) -> float:
        return sum(f[num] for f in figures) / max(sum(f[den] for f in figures), 1)
    return {"removed_pooled": rate("removed", "injected"), "good_removed_pooled": rate("good_removed", "good")}


def run_subject(seed: int, work: Path, cfg: ReconConfig, rescan: bool = True) -> dict[str, Any]:
    root = work / f"s{seed}"
    truth = benchmark_session(root, seed, rescan)
    session = read_session(root)
    t0 = time.perf_counter()
    res = reconstruct(session, work / f"out{seed}", cfg, use_cache=False)
    wall = time.perf_counter() - t0
    fig = accuracy(res, truth, root)
    fig["wall_s"] = wall
    # what the operator waits for: the command from start to exit (interpreter, imports, session
    # check, every stage, all outputs)
    t0 = time.perf_counter()
    cmd = subprocess.run([sys.executable, "-m", "station", "reprocess", str(root), "--out", str(work / f"cmd{seed}"),
                          "--no-cache"], capture_output=True, text=True)
    fig["command_wall_s"] = time.perf_counter() - t0
    if cmd.returncode != 0:
        raise SystemExit(f"station reprocess failed on subject {seed}: {cmd.stderr.strip()}")
    fig["times_s"] = res.report["times_s"]
    fig["landmarks_1px_clicks"] = landmark_errors(res, truth)
    # the lifting's own error: exact clicks
    root0 = work / f"e{seed}"
    truth0 = write_simulated_session(root0, seed=seed, noise_sigma_mm=0.1, landmark_noise_px=0.0, rescan=rescan)
    res0 = reconstruct(read_session(root0), work / f"oute{seed}", ReconConfig(report_images=False,
                                                                              reduction_figures=False),
                       use_cache=False)
    fig["landmarks_exact_clicks"] = landmark_errors(res0, truth0)
    # landmark registration with head motion between views and 1 mm clicks (0.74 RGB px per axis)
    root1 = work / f"k{seed}"
    truth1 = write_simulated_session(root1, seed=seed, noise_sigma_mm=0.1, landmark_noise_px=0.74,
                                     motion_mm=2.0, motion_deg=1.5, rescan=rescan)
    res1 = reconstruct(read_session(root1), work / f"outk{seed}", ReconConfig(report_images=False,
                                                                             reduction_figures=False),
                       use_cache=False)
    Tt1, c1 = true_poses(truth1), np.array([0.0, 0.0, 900.0])
    fig["one_mm_clicks_session"] = {
        "landmarks_alone": ev.pose_errors(res1.registration.T_landmark_alone, Tt1, "front", c1),
        "landmarks_map": ev.pose_errors(res1.registration.T_landmark, Tt1, "front", c1),
        "icp_registration": ev.pose_errors(res1.registration.T_final, Tt1, "front", c1)}
    # and with 1.5 px clicks (≈ 2 mm RMS along the surface)
    root2 = work / f"m{seed}"
    truth2 = write_simulated_session(root2, seed=seed, noise_sigma_mm=0.1, landmark_noise_px=1.5,
                                     motion_mm=2.0, motion_deg=1.5, rescan=rescan)
    res2 = reconstruct(read_session(root2), work / f"outm{seed}", ReconConfig(report_images=False,
                                                                             reduction_figures=False),
                       use_cache=False)
    Tt = true_poses(truth2)
    c = np.array([0.0, 0.0, 900.0])
    fig["motion_session"] = {"landmark_registration": ev.pose_errors(res2.registration.T_landmark, Tt, "front", c),
                             "landmarks_alone": ev.pose_errors(res2.registration.T_landmark_alone, Tt, "front", c),
                             "icp_registration": ev.pose_errors(res2.registration.T_final, Tt, "front", c),
                             "turntable_only": ev.pose_errors(res2.registration.T_turntable, Tt, "front", c),
                             "ideal_landmark_bound": landmark_bound(truth2),
                             "landmark_only_1mm_3d_noise": landmark_only_3d_noise(truth2, root2)}
    return fig


def tsdf_grid(result: ReconResult, K: Any, voxel_mm: float, trunc_mm: float = 3.0, band_mm: float = 3.0,
              min_weight: float = 0.25) -> tuple[Any, int]:
    """Volumetric fusion for the method comparison (not used by the pipeline): a projective TSDF of
    the same spike-corrected views, poses and confidences, on voxels of ``voxel_mm`` in a band of
    ±``band_mm`` around the pipeline's surface (a dense head-sized volume at 0.5 mm would hold ~10⁸
    voxels), extracted KinectFusion-style by casting the merge grid's rays through the trilinear
    TSDF to its zero crossing; cells whose TSDF weight there is below ``min_weight`` (the merge's
    weak-cell gate) are left to the filling as weak data. Returns a SphereGrid like the merge's and
    the number of voxels."""
    import dataclasses

    from pipeline.geometry import project_points

    g = result.grid_edit.grid
    ok = np.isfinite(g.radius)
    d = g.directions()[ok]
    r0 = g.radius[ok]
    ts = np.arange(band_mm, -band_mm - 1e-9, -voxel_mm / 2.0)  # outside → inside
    samples = g.centre + (r0[:, None] + ts[None])[..., None] * d[:, None]  # (N, S, 3)
    lo = samples.reshape(-1, 3).min(0) - 2 * voxel_mm
    dims = np.ceil((samples.reshape(-1, 3).max(0) + 2 * voxel_mm - lo) / voxel_mm).astype(np.int64) + 2
    corners = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)

    def keys(ijk: np.ndarray) -> np.ndarray:
        return np.asarray((ijk[..., 0] * dims[1] + ijk[..., 1]) * dims[2] + ijk[..., 2], dtype=np.int64)

    base = np.floor((samples - lo) / voxel_mm).astype(np.int64)
    vox = np.unique(keys(base.reshape(-1, 1, 3) + corners[None]).ravel())
    ijk = np.stack([vox // (dims[1] * dims[2]), (vox // dims[2]) % dims[1], vox % dims[2]], axis=1)
    X = lo + ijk * voxel_mm
    F = np.zeros(len(X))
    Wt = np.zeros(len(X))
    for name, m in result.meshes.items():
        xs = apply(invert(result.registration.T_final[name]), X)
        uv = project_points(xs, K)
        u0, v0 = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (u0 >= 0) & (v0 >= 0) & (u0 < 199) & (v0 < 199) & (xs[:, 2] > 0)
        u0, v0 = np.clip(u0, 0, 198), np.clip(v0, 0, 198)
        fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
        z = m.points[..., 2]
        zs = np.stack([z[v0, u0], z[v0, u0 + 1], z[v0 + 1, u0], z[v0 + 1, u0 + 1]], 1)
        cs = np.stack([m.confidence[v0, u0], m.confidence[v0, u0 + 1], m.confidence[v0 + 1, u0],
                       m.confidence[v0 + 1, u0 + 1]], 1)
        bw = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
        finite = np.all(np.isfinite(zs), 1)
        zs = np.where(finite[:, None], zs, 0.0)
        good = inside & finite & (zs.max(1) - zs.min(1) < 4.0)  # no sample across a depth jump
        zm = np.sum(bw * zs, 1)
        sdf = zm - xs[:, 2]
        good &= sdf > -trunc_mm
        w = np.where(good, np.sum(bw * cs, 1), 0.0)
        F += w * np.clip(sdf / trunc_mm, -1.0, 1.0)
        Wt += w
    with np.errstate(invalid="ignore", divide="ignore"):
        F = np.where(Wt > 0, F / Wt, np.nan)
    # trilinear TSDF and weight at every ray sample
    pos = (samples - lo) / voxel_mm
    b0 = np.floor(pos).astype(np.int64)
    fr = pos - b0
    Fs = np.zeros(samples.shape[:2])
    Ws = np.zeros(samples.shape[:2])
    for c in corners:
        idx = np.searchsorted(vox, keys(b0 + c))
        wc = np.prod(np.where(c[None, None] == 1, fr, 1.0 - fr), axis=-1)
        Fs += wc * F[idx]
        Ws += wc * Wt[idx]
    # first + → − crossing going inwards; linear zero between the two samples
    cross = (Fs[:, :-1] > 0) & (Fs[:, 1:] <= 0)
    has = cross.any(1)
    k = np.argmax(cross, 1)
    f0, f1 = Fs[np.arange(len(k)), k], Fs[np.arange(len(k)), np.minimum(k + 1, len(ts) - 1)]
    t0 = ts[k] + (ts[np.minimum(k + 1, len(ts) - 1)] - ts[k]) * f0 / np.where(f0 != f1, f0 - f1, 1.0)
    w0 = Ws[np.arange(len(k)), k]
    rad = np.full(g.radius.shape, np.nan)
    weak = np.full(g.radius.shape, np.nan)
    wgt = np.zeros(g.radius.shape)
    keep = has & (w0 >= min_weight)
    rad[ok] = np.where(keep, r0 + t0, np.nan)
    weak[ok] = np.where(has & ~keep, r0 + t0, np.nan)
    wgt[ok] = np.where(has, w0, 0.0)
    return dataclasses.replace(g, radius=rad, weight=wgt, filled=np.zeros(rad.shape, dtype=bool),
                               weak_radius=weak), len(vox)


def accuracy_fill(r: ReconResult, truth: SessionTruth) -> float:
    """RMS (mm) of the filled vertices outside the nostril openings (as in ``accuracy``)."""
    fm = r.full_mesh
    vh = head_frame(r, truth, fm.vertices)
    lm = truth.landmarks_head
    nostril = np.zeros(len(vh), dtype=bool)
    for side in ("left", "right"):
        nostril |= np.linalg.norm(vh - 0.5 * (lm[f"{side}_alar"] + lm["subnasale"]), axis=1) < 8.0
    sel = fm.filled & ~nostril
    d = ev.signed_offsets(vh[sel], truth.vertices_head, truth.faces)
    return float(np.sqrt(np.mean(d**2))) if len(d) else 0.0


def merge_figures(r: ReconResult, truth: SessionTruth, vertices: np.ndarray, filled: np.ndarray, flat: Any,
                  wy: float) -> dict[str, Any]:
    """Face-region accuracy of a merged surface (model-frame vertices, per-vertex filled flag)."""
    vh = head_frame(r, truth, vertices)
    face = face_region(truth, vh) & ~filled
    d = ev.signed_offsets(vh, truth.vertices_head, truth.faces)
    band = (np.abs(vh[:, 1] - wy) < 0.8) & (np.abs(vh[:, 0]) < 30) & ~filled
    p99 = float(np.percentile(np.abs(d[face]), 99))
    # where the worst 1 % lies: the nearest landmark of each of those vertices, and their sign
    worst = face & (np.abs(d) > p99)
    names = list(truth.landmarks_head)
    lm = np.array([truth.landmarks_head[n] for n in names])
    near = np.argmin(np.linalg.norm(vh[worst][:, None] - lm[None], axis=2), axis=1)
    counts = np.bincount(near, minlength=len(names))
    return {"rms_mm": float(np.sqrt(np.mean(d[face] ** 2))), "p99_mm": p99,
            "wrinkle_depth_mm": float(-ev.signed_offsets(vh[band], flat.vertices, flat.faces).mean()),
            "filled_rms_mm": float(np.sqrt(np.mean(d[filled] ** 2))) if filled.any() else 0.0,
            "vertices": len(vertices), "worst_1pct_outside_fraction": float((d[worst] > 0).mean()),
            "worst_1pct_nearest_landmark": {names[i]: int(counts[i]) for i in np.argsort(-counts)[:6]}}


def ablation(seed: int, work: Path) -> dict[str, Any]:
    """Measured figures behind the method choices in docs/reconstruction.md (one subject)."""
    import dataclasses

    from pipeline.recon.merge import grid_mesh
    from pipeline.recon.reduce import ReduceConfig, reduce_mesh
    from pipeline.recon.run import config_from_dict
    from simulator.head import Identity, build_head, face_layout

    root = work / f"a{seed}"
    truth = benchmark_session(root, seed)
    session = read_session(root)
    ident = Identity(**{k: (tuple(v) if isinstance(v, list) else v)  # type: ignore[arg-type]
                        for k, v in truth.identity.items()})
    flat = build_head(ident.replace(wrinkle_depth_mm=0.0))
    wy = face_layout(ident).wrinkle_y
    out: dict[str, Any] = {"merge": {}, "registration": {}, "reduction": {}}
    linear = {"resample": "linear", "min_total_weight": 0.0}
    variants: dict[str, dict[str, Any]] = {
        "quadric resampling, weighted, weak cells filled (default)": {},
        "quadric, weak cells kept": {"merge": {"min_total_weight": 0.0}},
        "quadric, gate 0.15": {"merge": {"min_total_weight": 0.15}},
        "quadric, gate 0.2": {"merge": {"min_total_weight": 0.2}},
        "quadric, gate 0.3": {"merge": {"min_total_weight": 0.3}},
        "linear resampling, weak cells filled": {"merge": {"resample": "linear"}},
        "linear, weighted (the previous default)": {"merge": linear},
        "linear, uniform weights": {"merge": {**linear, "blend": "uniform"}},
        "linear, best view per cell": {"merge": {**linear, "blend": "best"}},
        "linear, smoothed 0.5 mm": {"merge": {**linear, "smooth_mm": 0.5}},
        "quadric, best view per cell": {"merge": {"blend": "best"}},
        "quadric, 3x3 fit only": {"merge": {"smooth_lo": 0.0, "smooth_hi": 1e-6}},
        "quadric, fits refused over 6 mm of depth": {"merge": {"fit_max_range_mm": 6.0}},
        "quadric, no fade-in": {"merge": {"taper_cells": 1.0}},
        "quadric, 5x5 fit only": {"merge": {"smooth_lo": 1e8, "smooth_hi": 1e9}},
        "quadric, grid 0.8 mm": {"merge": {"spacing_mm": 0.8}}, "quadric, grid 1.3 mm": {"merge": {"spacing_mm": 1.3}},
        "quadric, fill fairing order 2 (thin plate)": {"edit": {"fair_order": 2}},
        "quadric, fill ignores weak cells": {"edit": {"weak_data_weight": 0.0}},
        "quadric, fill weak-data weight 10": {"edit": {"weak_data_weight": 10.0}},
        "quadric, weak border cells trimmed": {"edit": {"weak_border": False}},
    }
    for name, doc in variants.items():
        cfg = config_from_dict({**doc, "report_images": False, "reduction_figures": False})
        t0 = time.perf_counter()
        r = reconstruct(session, work / f"abl{seed}", cfg)
        out["merge"][name] = {**merge_figures(r, truth, r.full_mesh.vertices, r.full_mesh.filled, flat, wy),
                              "filled_outside_nostrils_rms_mm": accuracy_fill(r, truth),
                              "merge_s": r.report["times_s"]["merge"], "seconds": time.perf_counter() - t0}
    # the same subject with no depth noise and no spikes: what the resampling alone costs
    root0 = work / f"a0{seed}"
    truth0 = write_simulated_session(root0, seed=seed, noise_sigma_mm=0.0, spikes=False, landmark_noise_px=1.0,
                                     wrinkle_depth_mm=0.3)
    noise_free: dict[str, dict[str, Any]] = {"noise-free: quadric (default)": {},
                                             "noise-free: linear, weak cells kept": {"merge": linear}}
    for name, doc in noise_free.items():
        r = reconstruct(read_session(root0), work / f"abl0{seed}",
                        config_from_dict({**doc, "report_images": False, "reduction_figures": False}))
        out["merge"][name] = merge_figures(r, truth0, r.full_mesh.vertices, r.full_mesh.filled, flat, wy)
    # volumetric fusion (TSDF) of the same views, extracted on the same grid and edited the same way
    from pipeline.recon.edit import edit_grid
    from pipeline.recon.run import _full_mesh

    r = reconstruct(session, work / f"abl{seed}", config_from_dict({"report_images": False,
                                                                    "reduction_figures": False}))
    for vox in (1.0, 0.5):
        t0 = time.perf_counter()
        tg, n_vox = tsdf_grid(r, session.calibration.range_intrinsics, vox)
        t_fuse = time.perf_counter() - t0
        tm = _full_mesh(edit_grid(tg, ReconConfig().merge.spacing_mm, ReconConfig().edit),
                        ReconConfig().edit.min_island_mm2)
        out["merge"][f"TSDF, {vox} mm voxels (band ±3 mm)"] = {
            **merge_figures(r, truth, tm.vertices, tm.filled, flat, wy), "voxels_in_band": n_vox,
            "fusion_s": t_fuse}
    Tt = true_poses(truth)
    c = np.array([0.0, 0.0, 900.0])
    for name, doc in {"joint, all pairs (default)": {}, "each side view to front only": {"sequential": True}}.items():
        base = ReconConfig()
        rcfg = dataclasses.replace(base.registration, icp_pairs="reference" if doc else "all")
        r = reconstruct(session, work / f"abl{seed}", dataclasses.replace(base, registration=rcfg,
                                                                          report_images=False, reduction_figures=False))
        out["registration"][name] = ev.pose_errors(r.registration.T_final, Tt, "front", c)
    # reduction: quadric decimation vs taking every second grid cell (75 % fewer vertices)
    r = reconstruct(session, work / f"abl{seed}", ReconConfig(report_images=False, reduction_figures=False))
    fm = r.full_mesh
    g = r.grid_edit.grid
    g2 = dataclasses.replace(g, radius=g.radius[::2, ::2], weight=g.weight[::2, ::2], filled=g.filled[::2, ::2],
                             step=2 * g.step)
    v2, f2, _ = grid_mesh(g2)
    d2 = MeshDistance(v2, f2).distance(fm.vertices)
    q = reduce_mesh(fm.vertices, fm.faces, ReduceConfig(reduction=1.0 - len(v2) / len(fm.vertices)))
    eq = reduction_error(fm.vertices, fm.faces, q.vertices, q.faces)
    out["reduction"] = {"grid_subsample": {"vertices": len(v2), "rms_mm": float(np.sqrt(np.mean(d2**2))),
                                           "max_mm": float(d2.max())},
                        "pyfqmr_same_count": {"vertices": len(q.vertices), "rms_mm": eq["rms_mm"],
                                              "max_mm": eq["full_to_reduced"]["max_mm"]}}  # type: ignore[index]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--ablation", action="store_true", help="print the figures behind the method choices")
    ap.add_argument("--spikes-only", action="store_true",
                    help="only the spike figures, e.g. over many subjects never tuned on (--seeds 101 … 140)")
    ap.add_argument("--no-rescan", action="store_true",
                    help="sessions without the views' re-scans (single scans, as before format 1.1)")
    ap.add_argument("--fill-only", action="store_true",
                    help="only the filled patches' figures, with --config's settings (e.g. to compare them)")
    ap.add_argument("--config", type=Path, help="with --fill-only: a JSON config file as for station reprocess")
    args = ap.parse_args()
    if args.fill_only:
        overrides = json.loads(args.config.read_text()) if args.config else {}
        with tempfile.TemporaryDirectory() as tmp:
            json.dump(fill_only(args.seeds, Path(tmp), overrides), sys.stdout, indent=1)
        print()
        return
    if args.spikes_only:
        with tempfile.TemporaryDirectory() as tmp:
            json.dump(spikes_only(args.seeds, Path(tmp), not args.no_rescan), sys.stdout, indent=1)
        print()
        return
    if args.ablation:
        with tempfile.TemporaryDirectory() as tmp:
            json.dump(ablation(args.seeds[0], Path(tmp)), sys.stdout, indent=1)
        print()
        return
    cfg = ReconConfig()
    out: dict[str, Any] = {"subjects": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            out["subjects"][str(seed)] = run_subject(seed, Path(tmp), cfg, not args.no_rescan)
    subs = list(out["subjects"].values())

    def worst(path: list[str]) -> float:
        vals = []
        for s in subs:
            d: Any = s
            for p in path:
                d = d[p]
            vals.append(d)
        return float(max(vals))

    def worst_views(sect: list[str], key: str) -> float:
        vals = []
        for s in subs:
            d: Any = s
            for p in sect:
                d = d[p]
            vals += [v[key] for v in d.values()]
        return float(max(vals))

    pooled = pooled_spikes([s["spikes"] for s in subs])
    out["summary"] = {
        "landmark_1mm_clicks_alone_rotation_deg_max": worst_views(["one_mm_clicks_session", "landmarks_alone"],
                                                                  "rotation_deg"),
        "landmark_1mm_clicks_alone_translation_mm_max": worst_views(["one_mm_clicks_session", "landmarks_alone"],
                                                                    "translation_mm"),
        "landmark_1mm_clicks_map_rotation_deg_max": worst_views(["one_mm_clicks_session", "landmarks_map"],
                                                                "rotation_deg"),
        "landmark_1mm_clicks_map_translation_mm_max": worst_views(["one_mm_clicks_session", "landmarks_map"],
                                                                  "translation_mm"),
        "landmark_1p5px_alone_rotation_deg_max": worst_views(["motion_session", "landmarks_alone"], "rotation_deg"),
        "landmark_1p5px_alone_translation_mm_max": worst_views(["motion_session", "landmarks_alone"],
                                                               "translation_mm"),
        "landmark_rotation_deg_max": worst_views(["motion_session", "landmark_registration"], "rotation_deg"),
        "landmark_1mm_3d_noise_rotation_deg_median_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "rotation_deg_median"),
        "landmark_1mm_3d_noise_rotation_deg_p90_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "rotation_deg_p90"),
        "landmark_1mm_3d_noise_translation_mm_median_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "translation_mm_median"),
        "landmark_1mm_3d_noise_translation_mm_p90_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "translation_mm_p90"),
        "landmark_1mm_3d_noise_map_rotation_deg_median_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "rotation_deg_median_map"),
        "landmark_1mm_3d_noise_map_rotation_deg_p90_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "rotation_deg_p90_map"),
        "landmark_1mm_3d_noise_map_translation_mm_p90_max": worst_views(
            ["motion_session", "landmark_only_1mm_3d_noise"], "translation_mm_p90_map"),
        "landmark_translation_mm_max": worst_views(["motion_session", "landmark_registration"], "translation_mm"),
        "icp_rotation_deg_max": worst_views(["icp_registration"], "rotation_deg"),
        "icp_translation_mm_max": worst_views(["icp_registration"], "translation_mm"),
        "merged_face_rms_mm_max": worst(["merged_face", "rms_mm"]),
        "merged_face_p99_mm_max": worst(["merged_face", "p99_mm"]),
        "filled_rms_mm_max": worst(["filled_patches_all", "rms_mm"]),
        "filled_outside_nostrils_rms_mm_max": worst(["filled_patches_outside_nostrils", "rms_mm"]),
        "interior_holes_max": worst(["interior_holes"]),
        "spikes_removed_min": float(min(s["spikes"]["removed_fraction"] for s in subs)),
        "spikes_offset_1_1.5mm_removed_min": float(min(
            s["spikes"]["by_injected_offset_mm"]["1.0-1.5"]["removed_fraction"] for s in subs)),
        "good_removed_max": worst(["spikes", "good_removed_fraction"]),
        "spikes_removed_pooled": pooled["removed_pooled"],
        "good_removed_pooled": pooled["good_removed_pooled"],
        "reduction_rms_mm_max": worst(["reduction", "rms_mm"]),
        "reduction_hausdorff_mm_max": worst(["reduction", "hausdorff_mm"]),
        "reduction_face_hausdorff_mm_max": worst(["reduction", "face_hausdorff_mm"]),
        "reduction_face_p999_mm_max": worst(["reduction", "face_p999_mm"]),
        "border_moved_mm_max": worst(["reduction", "border_moved_max_mm"]),
        "texture_psnr_albedo_db_min": float(min(v["psnr_albedo_db"] for s in subs
                                                for v in s["texture"].values() if isinstance(v, dict))),
        "texture_psnr_lit_db_min": float(min(v["psnr_lit_db"] for s in subs
                                             for v in s["texture"].values() if isinstance(v, dict))),
        "inpainted_triangles_max": worst(["texture", "triangles_inpainted"]),
        "inpainted_area_mm2_max": worst(["texture", "inpainted_area_mm2"]),
        "face_inpainted_triangles_max": worst(["texture", "face_triangles_inpainted"]),
        "face_inpainted_area_mm2_max": worst(["texture", "face_inpainted_area_mm2"]),
        "inpainted_seen_on_truth_max": worst(["texture", "inpainted_seen_on_truth"]),
        "face_inpainted_seen_on_truth_max": worst(["texture", "face_inpainted_seen_on_truth"]),
        "landmarks_missing_max": float(max(s[k]["clicked"] - s[k]["in_landmarks_json"] for s in subs
                                           for k in ("landmarks_1px_clicks", "landmarks_exact_clicks"))),
        "landmark_error_1px_median_mm_max": worst(["landmarks_1px_clicks", "median_mm"]),
        "landmark_error_1px_max_mm": worst(["landmarks_1px_clicks", "max_mm"]),
        "landmark_error_exact_median_mm_max": worst(["landmarks_exact_clicks", "median_mm"]),
        "landmark_error_exact_max_mm": worst(["landmarks_exact_clicks", "max_mm"]),
        "wall_s_max": worst(["wall_s"]),
        "command_wall_s_max": worst(["command_wall_s"]),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
