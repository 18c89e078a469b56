"""Human-readable report of a reconstruction: report.md with one rendered image per stage."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.face_model import FaceModel
from pipeline.geometry import Intrinsics, apply, invert
from pipeline.render import Lighting, Renderer, vertex_normals

if TYPE_CHECKING:
    from pipeline.recon.rangemesh import RangeMesh

F64 = NDArray[np.float64]
STUDIO = Lighting()  # the stage images' lighting (the textured ones use the capture's)
VIEW_COLOURS = [(0.9, 0.45, 0.35), (0.45, 0.8, 0.45), (0.4, 0.55, 0.95), (0.9, 0.85, 0.4)]


def _png(rgb: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return bytes(buf.tobytes())


def _heat(x: F64) -> F64:
    """Blue → red colour ramp of values in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)[:, None]
    return np.clip(np.concatenate([1.5 * x, 1.0 - np.abs(2 * x - 1.0), 1.5 * (1 - x)], axis=1), 0.0, 1.0)


def _cameras(poses: dict[str, F64]) -> dict[str, F64]:
    """T_scanner_from_model of each view, the reference ("front") first."""
    ref = "front" if "front" in poses else next(iter(poses))
    return {ref: invert(poses[ref]), **{n: invert(T) for n, T in poses.items() if n != ref}}


def report_images(meshes: dict[str, RangeMesh], poses: dict[str, F64], full_vertices: F64,
                  full_faces: NDArray[np.int64], filled: NDArray[np.bool_], model: FaceModel, K: Intrinsics,
                  capture_light: Lighting | None = None) -> dict[str, bytes]:
    """PNG images of every stage: each view's spike-corrected mesh from its own scanner, the
    registered views together (one colour each), the merged, edited surface (filled cells in red)
    from the first two cameras, the reduced mesh coloured by triangle area (small = blue), the
    textured model from every camera (relit by ``capture_light``, or unlit) and the atlas at half
    size. ``meshes`` scanner frame; ``poses`` T_model_from_scanner; ``full_*`` and ``model`` model
    frame, mm; K: the range intrinsics (rendered at RGB size)."""
    Kr = K.rgb()
    cam = _cameras(poses)
    ref = next(iter(cam))
    white = (255, 255, 255)
    out: dict[str, bytes] = {}
    ren = Renderer(400, 400)

    def shots(prefix: str, cams: dict[str, F64 | None], v: F64, f: NDArray[np.int64],
              light: Lighting | None = STUDIO, **colour: Any) -> None:
        mesh = ren.upload_mesh(v, f, normals=vertex_normals(v, f), **colour)
        try:
            for n, T in cams.items():
                r = ren.draw(mesh, Kr, T_cam_from_mesh=T, lighting=light, outputs=("color",), background=white)
                assert r.color is not None
                out[prefix + n] = _png(r.color)
        finally:
            ren.free_mesh(mesh)

    try:
        for i, (n, m) in enumerate(meshes.items()):
            v = np.nan_to_num(m.points.reshape(-1, 3))
            shots("view_", {n: None}, v, m.faces, colors=np.tile(VIEW_COLOURS[i % 4], (len(v), 1)))
        vs, fs, cs, off = [], [], [], 0
        for i, (n, m) in enumerate(meshes.items()):
            v = apply(poses[n], np.nan_to_num(m.points.reshape(-1, 3)))
            vs.append(v)
            fs.append(m.faces + off)
            cs.append(np.tile(VIEW_COLOURS[i % 4], (len(v), 1)))
            off += len(v)
        shots("", {"registered": cam[ref]}, np.concatenate(vs), np.concatenate(fs), colors=np.concatenate(cs))
        col = np.where(filled[:, None], np.array([[0.9, 0.2, 0.2]]), np.array([[0.85, 0.85, 0.85]]))
        shots("merged_", dict(list(cam.items())[:2]), full_vertices, full_faces, colors=col)
        v, f = model.vertices, model.faces
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        la = np.log(np.maximum(area, 1e-6))
        lo, hi = np.percentile(la, [2, 98])
        # flat shading: each triangle its own three vertices
        fv = v[f].reshape(-1, 3)
        shots("", {"reduced": cam[ref]}, fv, np.arange(len(fv)).reshape(-1, 3),
              colors=np.repeat(_heat((la - lo) / max(hi - lo, 1e-9)), 3, axis=0))
        shots("textured_", dict(cam), v, f, capture_light, uv=np.stack([model.uv[:, 0], 1.0 - model.uv[:, 1]], axis=1),
              texture=model.texture)
    finally:
        ren.release()
    out["texture"] = _png(np.asarray(cv2.resize(model.texture, None, fx=0.5, fy=0.5), dtype=np.uint8))
    return out


def write_report_md(out: Path, report: dict[str, Any], images: dict[str, bytes]) -> None:
    """Write ``images`` (name → PNG) into out/report_images and the report into out/report.md."""
    img_dir = out / "report_images"
    img_dir.mkdir(exist_ok=True)
    files: dict[str, str] = {}
    for name, png in images.items():
        files[name] = f"report_images/{name}.png"
        (out / files[name]).write_bytes(png)
    (out / "report.md").write_text(_markdown(report, files))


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
          "| view | samples | triangles | re-scan | spikes removed | refilled | deleted | doubtful (hole data) |",
          "|---|---|---|---|---|---|---|---|"]
    for n, d in fig["range_mesh"].items():
        s, r = fig["spikes"][n], fig["rescan"][n]
        rescan = f"{r['replaced']} replaced, {r['averaged']} averaged" if r["used"] else f"not used: {r['why']}"
        L.append(f"| {n} | {d['samples']} | {d['triangles']} | {rescan} | {s['removed']} | {s['refilled']} "
                 f"| {s['deleted']} | {s['doubtful']} |")
    L += [""] + [f"![{k}]({v})" for k, v in files.items() if k.startswith("view_")] + [""]
    L += ["## 3. Registration", "", "| view | landmarks | landmark RMS (mm) | Powell vs Kabsch (°, mm) |",
          "|---|---|---|---|"]
    for n, d in fig["registration"]["landmark"].items():
        L.append(f"| {n} | {len(d['landmarks'])} (dropped {', '.join(d['dropped']) or 'none'}; "
                 f"down-weighted {', '.join(d['downweighted']) or 'none'}) | {_fmt(d['rms_mm'])} | "
                 f"{_fmt(d['kabsch_disagreement_deg'])}, {_fmt(d['kabsch_disagreement_mm'])} |")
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
