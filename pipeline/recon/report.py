"""Human-readable report of a reconstruction: report.md with one rendered image per stage."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.geometry import Intrinsics, apply, invert
from pipeline.render import Lighting, Renderer, vertex_normals

if TYPE_CHECKING:
    from pipeline.recon.run import ReconResult
    from pipeline.recon.texture import ViewImage

F64 = NDArray[np.float64]
VIEW_COLOURS = [(0.9, 0.45, 0.35), (0.45, 0.8, 0.45), (0.4, 0.55, 0.95), (0.9, 0.85, 0.4)]


def _png(path: Path, rgb: NDArray[np.uint8]) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _heat(x: F64) -> F64:
    """Blue → red colour ramp of values in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)[:, None]
    return np.clip(np.concatenate([1.5 * x, 1.0 - np.abs(2 * x - 1.0), 1.5 * (1 - x)], axis=1), 0.0, 1.0)


def write_report_md(out: Path, result: ReconResult, imgs: list[ViewImage], K: Intrinsics,
                    capture_light: Lighting | None = None) -> None:
    """Render the stage images into out/report_images and write out/report.md."""
    img_dir = out / "report_images"
    img_dir.mkdir(exist_ok=True)
    Kr = K.rgb()
    poses = result.registration.T_final
    ref = "front" if "front" in poses else next(iter(poses))
    cam = {"front": invert(poses[ref])}
    for n in poses:
        if n != ref:
            cam[n] = invert(poses[n])
    light = Lighting()
    ren = Renderer(400, 400)
    files: dict[str, str] = {}
    try:
        # 1–2: each view's spike-corrected mesh from its own scanner
        for i, (n, m) in enumerate(result.meshes.items()):
            v = np.nan_to_num(m.points.reshape(-1, 3))
            col = np.tile(VIEW_COLOURS[i % 4], (len(v), 1))
            r = ren.render(v, m.faces, Kr, colors=col, normals=vertex_normals(v, m.faces), lighting=light,
                           outputs=("color",), background=(255, 255, 255))
            assert r.color is not None
            files[f"view_{n}"] = f"report_images/view_{n}.png"
            _png(out / files[f"view_{n}"], r.color)
        # 3: registered views together, one colour each
        vs, fs, cs, off = [], [], [], 0
        for i, (n, m) in enumerate(result.meshes.items()):
            v = apply(poses[n], np.nan_to_num(m.points.reshape(-1, 3)))
            vs.append(v)
            fs.append(m.faces + off)
            cs.append(np.tile(VIEW_COLOURS[i % 4], (len(v), 1)))
            off += len(v)
        va, fa = np.concatenate(vs), np.concatenate(fs)
        r = ren.render(va, fa, Kr, T_cam_from_mesh=cam["front"], normals=vertex_normals(va, fa),
                       colors=np.concatenate(cs), lighting=light, outputs=("color",), background=(255, 255, 255))
        assert r.color is not None
        files["registered"] = "report_images/registered.png"
        _png(out / files["registered"], r.color)
        # 4–5: merged and edited surface, filled cells in red
        fm = result.full_mesh
        col = np.where(fm.filled[:, None], np.array([[0.9, 0.2, 0.2]]), np.array([[0.85, 0.85, 0.85]]))
        fn_full = vertex_normals(fm.vertices, fm.faces)
        for n, T in list(cam.items())[:2]:
            r = ren.render(fm.vertices, fm.faces, Kr, T_cam_from_mesh=T, colors=col, normals=fn_full, lighting=light,
                           outputs=("color",), background=(255, 255, 255))
            assert r.color is not None
            files[f"merged_{n}"] = f"report_images/merged_{n}.png"
            _png(out / files[f"merged_{n}"], r.color)
        # 6: reduced mesh coloured by triangle size (small = blue)
        fmod = result.model
        area = 0.5 * np.linalg.norm(np.cross(fmod.vertices[fmod.faces[:, 1]] - fmod.vertices[fmod.faces[:, 0]],
                                             fmod.vertices[fmod.faces[:, 2]] - fmod.vertices[fmod.faces[:, 0]]), axis=1)
        la = np.log(np.maximum(area, 1e-6))
        lo, hi = np.percentile(la, [2, 98])
        fv = fmod.vertices[fmod.faces].reshape(-1, 3)
        ff = np.arange(len(fv)).reshape(-1, 3)
        fc = np.repeat(_heat((la - lo) / max(hi - lo, 1e-9)), 3, axis=0)
        r = ren.render(fv, ff, Kr, T_cam_from_mesh=cam["front"], colors=fc, normals=np.repeat(
                           vertex_normals(fmod.vertices, fmod.faces)[fmod.faces].mean(1), 3, axis=0),
                       lighting=light, outputs=("color",),
                       background=(255, 255, 255))
        assert r.color is not None
        files["reduced"] = "report_images/reduced.png"
        _png(out / files["reduced"], r.color)
        # 7: textured model from every camera, relit by the capture lighting
        uv_gl = np.stack([fmod.uv[:, 0], 1.0 - fmod.uv[:, 1]], axis=1)
        fn_red = vertex_normals(fmod.vertices, fmod.faces)
        for n, T in cam.items():
            r = ren.render(fmod.vertices, fmod.faces, Kr, T_cam_from_mesh=T, uv=uv_gl, texture=fmod.texture,
                           normals=fn_red, lighting=capture_light, outputs=("color",), background=(255, 255, 255))
            assert r.color is not None
            files[f"textured_{n}"] = f"report_images/textured_{n}.png"
            _png(out / files[f"textured_{n}"], r.color)
    finally:
        ren.release()
    _png(out / "report_images/texture.png", np.asarray(cv2.resize(result.model.texture, None, fx=0.5, fy=0.5),
                                                       dtype=np.uint8))
    files["texture"] = "report_images/texture.png"
    (out / "report.md").write_text(_markdown(result.report, files))


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def _markdown(rep: dict[str, Any], files: dict[str, str]) -> str:
    fig = rep["figures"]
    t = rep["times_s"]
    L = [f"# Reconstruction report — session {rep['session']['id']}", "",
         f"Total time {t.get('total', 0):.2f} s. Views: "
         + ", ".join(f"{k} ({v})" for k, v in rep["session"]["views"].items()), ""]
    L += ["## 1–2. Range meshes and spike correction", "",
          "| view | samples | triangles | spikes removed | refilled | deleted |", "|---|---|---|---|---|---|"]
    for n, d in fig["range_mesh"].items():
        s = fig["spikes"][n]
        L.append(f"| {n} | {d['samples']} | {d['triangles']} | {s['removed']} | {s['refilled']} | {s['deleted']} |")
    L += [""] + [f"![{k}]({v})" for k, v in files.items() if k.startswith("view_")] + [""]
    L += ["## 3. Registration", "", "| view | landmarks | landmark RMS (mm) | Powell vs Kabsch (°, mm) |",
          "|---|---|---|---|"]
    for n, d in fig["registration"]["landmark"].items():
        L.append(f"| {n} | {len(d['landmarks'])} (dropped {', '.join(d['dropped']) or 'none'}) | "
                 f"{_fmt(d['rms_mm'])} | {_fmt(d['kabsch_disagreement_deg'])}, {_fmt(d['kabsch_disagreement_mm'])} |")
    icp = fig["registration"]["icp"]
    if icp:
        L += ["", f"ICP: {icp['iterations']} iterations.", "", "| overlap | correspondences | RMS (mm) | p95 (mm) |",
              "|---|---|---|---|"]
        for k, d in icp["pairs"].items():
            L.append(f"| {k} | {d['correspondences']} | {_fmt(d['rms_mm'])} | {_fmt(d['p95_mm'])} |")
    L += ["", f"![registered]({files['registered']})", ""]
    L += ["## 4–5. Merged surface and model editing", "",
          "Filled cells in red. " + ", ".join(f"{k}: {_fmt(v)}" for k, v in fig["merge"].items()
                                              if not isinstance(v, dict | list)),
          "", ", ".join(f"{k}: {_fmt(v)}" for k, v in fig["edit"].items()), ""]
    L += [f"![{k}]({v})" for k, v in files.items() if k.startswith("merged_")] + [""]
    red = fig["reduce"]
    L += ["## 6. Adaptive reduction", "",
          f"{red['vertices_in']} → {red['vertices_out']} vertices ({100 * red['reduction']:.1f}% fewer)."
          + (f" Reduced vs full: RMS {_fmt(red['rms_mm'])} mm, Hausdorff {_fmt(red['hausdorff_mm'])} mm, border "
             f"moved ≤ {_fmt(red['border_moved_max_mm'])} mm." if "rms_mm" in red else ""),
          "Triangles coloured by area (blue small, red large).", "", f"![reduced]({files['reduced']})", ""]
    lm = fig.get("landmarks")
    if lm:
        L += ["## Landmarks (landmarks.json)", "",
              "Lifted by the range sample under the click, or (no range there) by casting the pixel's ray "
              "into the final surface; views combined by click sensitivity (mm per pixel).", "",
              "| landmark | combined | per view: method (mm/px) |", "|---|---|---|"]
        for n, d in lm["landmarks"].items():
            per = ", ".join(f"{v}: {c['method']} ({_fmt(c['click_sensitivity_mm_per_px'])})"
                            for v, c in d["views"].items())
            L.append(f"| {n} | {d['combined']} ({', '.join(d['used'])}) | {per} |")
        if lm["not_lifted"]:
            L += ["", f"Not lifted (no surface near the click in any view): {', '.join(lm['not_lifted'])}."]
        L += [""]
    tx = fig["texture"]
    L += ["## 7. Texture", "", ", ".join(f"{k}: {_fmt(v)}" for k, v in tx.items()), ""]
    L += [f"![{k}]({v})" for k, v in files.items() if k.startswith("textured_")]
    L += ["", f"![atlas]({files['texture']})", "", "## Stage times (s)", "", "| stage | s |", "|---|---|"]
    L += [f"| {k} | {v:.3f} |" for k, v in t.items()]
    return "\n".join(L) + "\n"
