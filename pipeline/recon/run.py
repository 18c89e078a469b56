"""The whole reconstruction of one session, stage by stage through the content-addressed cache.

``reconstruct(session, out_dir, config)`` writes into a private temporary directory inside
``out_dir`` and moves the finished files into place only when every stage has succeeded
(``report.json`` last), so a failed run never leaves a result that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import PipelineError, SessionFormatError
from pipeline.face_model import FaceModel, save_face_model
from pipeline.geometry import Intrinsics, T_scanner_from_model, invert
from pipeline.gltf import build_glb
from pipeline.recon.cache import StageCache, hash_array
from pipeline.recon.edit import (
    EditConfig,
    EditResult,
    boundary_components,
    close_small_loops,
    drop_small_components,
    edit_grid,
)
from pipeline.recon.errors import LandmarkError, ReconstructionError, ViewDataError
from pipeline.recon.freespace import FreeSpaceConfig, FreeSpaceResult, remove_free_space_spikes
from pipeline.recon.lift import LiftConfig, lift_landmarks
from pipeline.recon.merge import MergeConfig, MergeResult, grid_mesh, merge_views
from pipeline.recon.outputs import ply_bytes
from pipeline.recon.rangemesh import RangeMesh, RangeMeshConfig, range_to_mesh
from pipeline.recon.reduce import ReduceConfig, ReduceResult, reduce_mesh, reduction_error
from pipeline.recon.register import IcpView, Registration, RegistrationConfig, prepare_icp_view, register
from pipeline.recon.rescan import RescanConfig, RescanResult, at_mean, combine_rescan, with_means
from pipeline.recon.spikes import SpikeConfig, SpikeResult, doubtful_mesh, remove_spikes
from pipeline.recon.texture import TextureConfig, TextureResult, ViewImage, build_texture
from pipeline.session_format import Session

F64 = NDArray[np.float64]


class ConfigError(ReconstructionError):
    """A reconstruction config file names an unknown stage or parameter, or a bad value."""


@dataclass(frozen=True)
class ReconConfig:
    """Per-stage parameters (docs/reconstruction.md). ``views``: the views a session must have."""

    views: tuple[str, ...] = ("right45", "front", "left45")
    rescan: RescanConfig = field(default_factory=RescanConfig)
    range_mesh: RangeMeshConfig = field(default_factory=RangeMeshConfig)
    spikes: SpikeConfig = field(default_factory=SpikeConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    freespace: FreeSpaceConfig = field(default_factory=FreeSpaceConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    edit: EditConfig = field(default_factory=EditConfig)
    reduce: ReduceConfig = field(default_factory=ReduceConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    landmarks: LiftConfig = field(default_factory=LiftConfig)
    report_images: bool = True
    reduction_figures: bool = True
    reduction_figures_stride: int = 4


def config_from_dict(doc: dict[str, Any]) -> ReconConfig:
    """Build a config from JSON like ``{"merge": {"spacing_mm": 0.7}, "reduce": {"reduction": 0.6}}``."""
    if not isinstance(doc, dict):
        raise ConfigError("the reconstruction config must be a JSON object of stage names")
    base = ReconConfig()
    changes: dict[str, Any] = {}
    for key, val in doc.items():
        if key not in {f.name for f in dataclasses.fields(ReconConfig)}:
            raise ConfigError(f"unknown config section {key!r}; known: "
                              f"{', '.join(f.name for f in dataclasses.fields(ReconConfig))}")
        cur = getattr(base, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise ConfigError(f"config section {key!r} must be an object of parameters")
            names = {f.name: f for f in dataclasses.fields(cur)}
            for p, x in val.items():
                if p not in names:
                    raise ConfigError(f"unknown parameter {key}.{p}; known: {', '.join(names)}")
                want = type(getattr(cur, p))
                if want is float and isinstance(x, int) and not isinstance(x, bool):
                    x = float(x)
                if not isinstance(x, want):
                    raise ConfigError(f"parameter {key}.{p} must be a {want.__name__}, got {x!r}")
            changes[key] = dataclasses.replace(cur, **val)  # type: ignore[type-var]
        elif key == "views":
            if not (isinstance(val, list) and all(isinstance(v, str) for v in val) and len(val) >= 2):
                raise ConfigError("config 'views' must be a list of at least two view names")
            changes[key] = tuple(val)
        else:
            if not isinstance(val, type(cur)):
                raise ConfigError(f"config {key!r} must be a {type(cur).__name__}")
            changes[key] = val
    return dataclasses.replace(base, **changes)


def load_config(path: Path) -> ReconConfig:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the reconstruction config ({exc})") from exc
    return config_from_dict(doc)


@dataclass
class ViewInput:
    name: str
    view_id: str
    angle_deg: float
    range_mm: NDArray[np.float32]
    rgb: NDArray[np.uint8]
    landmarks: dict[str, tuple[float, float]]
    range_sha: str
    rgb_sha: str
    rescan_mm: NDArray[np.float32] | None = None  # the view's re-scan (same pose), if the session has one
    rescan_sha: str = ""


def load_views(session: Session, config: ReconConfig) -> list[ViewInput]:
    """The accepted views a reconstruction needs, with their data; errors name the view."""
    accepted = {v.name: v for v in session.accepted_views()}
    out = []
    for name in config.views:
        if name not in accepted:
            raise ViewDataError(f"view {name}: the session has no accepted {name} view "
                                f"(accepted: {', '.join(accepted) or 'none'}); capture or accept it first")
        rec = accepted[name]
        try:
            rng = session.load_range_mm(rec)
            rgb = session.load_rgb(rec)
            rescan = session.load_rescan_mm(rec)
        except (SessionFormatError, OSError, ValueError) as exc:
            raise ViewDataError(f"view {name} ({rec.id}): cannot read its images: {exc}") from exc
        if rng.shape != (200, 200) or rgb.shape != (400, 400, 3):
            raise ViewDataError(f"view {name}: range {rng.shape} / RGB {rgb.shape}, expected 200×200 and 400×400×3")
        if rescan is not None and rescan.shape != rng.shape:
            raise ViewDataError(f"view {name}: re-scan {rescan.shape}, expected {rng.shape} like its scan")
        if np.isfinite(rng).sum() < 500:
            raise ViewDataError(f"view {name}: only {int(np.isfinite(rng).sum())} range samples; the scan saw "
                                "nothing — retake it")
        if len(rec.landmarks) < config.registration.min_landmarks:
            raise LandmarkError(f"view {name}: {len(rec.landmarks)} landmark(s) given, at least "
                                f"{config.registration.min_landmarks} are needed; place them in `station session`")
        out.append(ViewInput(name, rec.id, float(rec.measured_angle_deg), rng, rgb,
                             {k: (float(u), float(v)) for k, (u, v) in rec.landmarks.items()},
                             session.file_sha256(rec.range_file), session.file_sha256(rec.rgb_file), rescan,
                             "" if rec.rescan_file is None else session.file_sha256(rec.rescan_file)))
    if config.registration.reference not in config.views:
        raise ConfigError(f"reference view {config.registration.reference} is not among the views")
    return out


@dataclass
class FullMesh:
    vertices: F64
    faces: NDArray[np.int64]
    filled: NDArray[np.bool_]  # per vertex: made by model editing


@dataclass
class ReconResult:
    out_dir: Path
    model: FaceModel
    report: dict[str, Any]
    registration: Registration
    meshes: dict[str, RangeMesh]
    spike_masks: dict[str, NDArray[np.bool_]]
    spike_excluded: dict[str, NDArray[np.bool_]]
    full_mesh: FullMesh
    grid_edit: EditResult
    texture: TextureResult


def _json_hash(obj: Any) -> str:
    import hashlib
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def reconstruct(session: Session, out_dir: Path | str, config: ReconConfig | None = None,
                use_cache: bool = True) -> ReconResult:
    """Run every stage on ``session`` and write the outputs into ``out_dir`` (created if needed).

    Files: face.ply, face.obj/.mtl, face_texture.png, face.glb, landmarks.json, report.json,
    report.md (+ report_images/). Stage outputs are cached in ``out_dir/.cache``.
    Raises PipelineError subclasses (naming the view and problem) on bad input.
    """
    cfg = config or ReconConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache = StageCache(out / ".cache" if use_cache else None)
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    figures: dict[str, Any] = {}

    def timed(name: str, fn: Any) -> Any:
        t0 = time.perf_counter()
        r = fn()
        times[name] = times.get(name, 0.0) + time.perf_counter() - t0
        return r

    views = timed("load", lambda: load_views(session, cfg))
    cal = session.calibration
    K: Intrinsics = cal.range_intrinsics
    cal_hash = _json_hash(cal.to_dict())
    # 1–2. per view
    meshes: dict[str, RangeMesh] = {}
    spike_keys: dict[str, str] = {}
    spike_masks: dict[str, NDArray[np.bool_]] = {}
    spike_excluded: dict[str, NDArray[np.bool_]] = {}
    raw_meshes: dict[str, RangeMesh] = {}  # before the spike stage: the free-space stage may put samples back
    replaced: dict[str, NDArray[np.bool_]] = {}  # scan samples in front of their re-scan: spikes
    doubtful: dict[str, NDArray[np.bool_]] = {}  # removed, but evidence for the hole filling
    means: dict[str, NDArray[np.float64]] = {}  # the two scans' mean depth where they agree
    figures["rescan"], figures["range_mesh"], figures["spikes"] = {}, {}, {}
    for v in views:
        cr, k0, _ = timed("rescan", lambda v=v: cache.run(
            f"rescan_{v.name}", cfg.rescan, {"range": v.range_sha, "rescan": v.rescan_sha},
            lambda: combine_rescan(v.range_mm, v.rescan_mm, cfg.rescan)))
        assert isinstance(cr, RescanResult)
        replaced[v.name], means[v.name] = cr.replaced, cr.mean_mm
        figures["rescan"][v.name] = cr.figures
        rm, k1, _ = timed("range_mesh", lambda v=v, cr=cr, k0=k0: cache.run(
            f"rangemesh_{v.name}", cfg.range_mesh, {"rescan": k0, "calibration": cal_hash},
            lambda: range_to_mesh(cr.range_mm, K, cfg.range_mesh)))
        sr, k2, _ = timed("spikes", lambda rm=rm, k1=k1, v=v, cr=cr: cache.run(
            f"spikes_{v.name}", cfg.spikes, {"range_mesh": k1, "rgb": v.rgb_sha},
            lambda: with_means(remove_spikes(rm, cfg.range_mesh, cfg.spikes, v.rgb, cr.agreed, cr.leaning), cr.mean_mm,
                               cfg.range_mesh)))
        assert isinstance(sr, SpikeResult)
        meshes[v.name], spike_keys[v.name], spike_masks[v.name] = sr.mesh, k2, sr.removed
        raw_meshes[v.name] = rm
        spike_excluded[v.name], doubtful[v.name] = sr.excluded, sr.doubtful
        figures["range_mesh"][v.name] = {"samples": int(np.isfinite(v.range_mm).sum()), "triangles": len(rm.faces)}
        figures["spikes"][v.name] = {"removed": int(sr.removed.sum()), "refilled": sr.refilled, "deleted": sr.deleted}
    # 3. registration
    T0 = {v.name: invert(T_scanner_from_model(v.angle_deg, np.asarray(cal.axis_point_mm),
                                                np.asarray(cal.axis_direction))) for v in views}
    lms = {v.name: v.landmarks for v in views}
    # the per-view surfaces ICP and the free-space test both use, prepared once if either runs
    icp_views: dict[str, IcpView] = {}

    def prepared() -> dict[str, IcpView]:
        if not icp_views:
            icp_views.update({n: prepare_icp_view(m, cfg.registration) for n, m in meshes.items()})
        return icp_views

    reg, k_reg, _ = timed("registration", lambda: cache.run(
        "registration", cfg.registration,
        {**{f"spikes_{n}": k for n, k in spike_keys.items()}, "landmarks": _json_hash(lms),
         "angles": _json_hash({v.name: v.angle_deg for v in views}), "calibration": cal_hash},
        lambda: register(meshes, lms, T0, K, cfg.registration, prepared() if cfg.registration.icp else None)))
    assert isinstance(reg, Registration)
    figures["registration"] = reg.report
    # 3b. cross-view spike test with the registered poses (counted with the stage-2 removals)
    fs, k_fs, _ = timed("freespace", lambda: cache.run(
        "freespace", (cfg.freespace, cfg.range_mesh, cfg.spikes),
        {"registration": k_reg, **{f"spikes_{n}": k for n, k in spike_keys.items()}},
        lambda: remove_free_space_spikes(meshes, reg.T_final, K, cfg.range_mesh, cfg.freespace,
                                         prepared() if cfg.freespace.enabled else None, raw_meshes, spike_masks,
                                         cfg.spikes)))
    assert isinstance(fs, FreeSpaceResult)
    for n in meshes:
        meshes[n], spike_masks[n] = fs.meshes[n], (spike_masks[n] & ~fs.restored[n]) | fs.removed[n]
        # with samples put back, the free-space stage's list is complete
        spike_excluded[n] = (fs.excluded[n] if fs.restored[n].any() else spike_excluded[n] | fs.excluded[n]) \
            & ~spike_masks[n]
        doubtful[n] &= spike_masks[n]  # not those another view confirmed (put back)
        spike_masks[n] |= replaced[n]
        spike_excluded[n] &= ~spike_masks[n]
        figures["spikes"][n].update({"removed": int(spike_masks[n].sum()),  # re-scan, stage 2 or free space
                                     "rescan_replaced": int(replaced[n].sum()),
                                     "free_space_removed": int(fs.removed[n].sum()),
                                     "free_space_refilled": fs.refilled[n],
                                     "confirmed_restored": int(fs.restored[n].sum()),
                                     "doubtful": int(doubtful[n].sum())})
    # 4. merge
    use_doubtful = cfg.edit.doubtful_data_weight > 0  # else not resampled at all
    mr, k_merge, _ = timed("merge", lambda: cache.run(
        "merge", (cfg.merge, use_doubtful), {"registration": k_reg, "freespace": k_fs},
        lambda: _merge_small(merge_views(meshes, reg.T_final, cfg.merge, {
            n: doubtful_mesh(meshes[n], at_mean(raw_meshes[n].points, means[n]), d, cfg.range_mesh)
            for n, d in doubtful.items() if use_doubtful and d.any()}))))
    assert isinstance(mr, MergeResult)
    figures["merge"] = mr.report
    # 5. editing
    er, k_edit, _ = timed("edit", lambda: cache.run(
        "edit", (cfg.edit, cfg.merge.spacing_mm), {"merge": k_merge},
        lambda: edit_grid(mr.grid, cfg.merge.spacing_mm, cfg.edit)))
    assert isinstance(er, EditResult)
    fm = timed("edit", lambda: _full_mesh(er, cfg.edit.min_island_mm2))
    figures["edit"] = {**er.report, "vertices": len(fm.vertices), "triangles": len(fm.faces),
                       "open_boundaries": len(boundary_components(fm.faces, len(fm.vertices)))}
    # 6. reduction
    rr, k_red, _ = timed("reduce", lambda: cache.run(
        "reduce", cfg.reduce, {"edit": k_edit}, lambda: reduce_mesh(fm.vertices, fm.faces, cfg.reduce)))
    assert isinstance(rr, ReduceResult)
    figures["reduce"] = dict(rr.report)
    if cfg.reduction_figures:
        figures["reduce"].update(timed("reduce_figures", lambda: reduction_error(
            fm.vertices, fm.faces, rr.vertices, rr.faces, stride=cfg.reduction_figures_stride)))
    # 7. texture
    imgs = [ViewImage(v.name, v.rgb, reg.T_final[v.name]) for v in views]
    tr, k_tex, _ = timed("texture", lambda: cache.run(
        "texture", cfg.texture, {"reduce": k_red, "registration": k_reg, "edit": k_edit,
                                 **{f"rgb_{v.name}": v.rgb_sha for v in views}},
        lambda: build_texture(rr.vertices, rr.faces, er.grid, imgs, K, cfg.texture)))
    assert isinstance(tr, TextureResult)
    figures["texture"] = tr.report
    # 8. outputs
    landmarks, figures["landmarks"] = timed("landmarks", lambda: lift_landmarks(
        meshes, lms, reg.T_final, K, fm.vertices, fm.faces, rr.vertices, rr.faces, cfg.landmarks))
    model = FaceModel(rr.vertices, rr.faces, tr.uv, tr.texture, landmarks)
    report = {"session": {"id": session.session_id, "root": str(session.root),
                          "views": {v.name: v.view_id for v in views}},
              "figures": figures, "times_s": times, "provenance": cache.provenance,
              "poses_model_from_scanner": {n: T.tolist() for n, T in reg.T_final.items()}}
    result = ReconResult(out, model, report, reg, meshes, spike_masks, spike_excluded, fm, er, tr)
    timed("outputs", lambda: _write_outputs(out, result, K, cfg, t_start))
    return result


def _merge_small(mr: MergeResult) -> MergeResult:
    """The per-view resamplings are only needed inside the merge; not cached."""
    return MergeResult(grid=mr.grid, per_view_radius={}, per_view_weight={}, report=mr.report)


def _full_mesh(er: EditResult, min_island_mm2: float) -> FullMesh:
    v, f, cells = grid_mesh(er.grid)
    v, f, kept, n_islands = drop_small_components(v, f, min_island_mm2)
    er.report["mesh_islands_removed"] = n_islands
    filled = er.grid.filled.ravel()[cells[kept]]
    v2, f2, n_closed, n_fanned = close_small_loops(v, f)
    er.report["small_loops_closed"] = n_closed
    er.report["small_loops_fanned"] = n_fanned  # not a simple polygon across its surroundings
    return FullMesh(v2, f2, np.concatenate([filled, np.ones(len(v2) - len(v), dtype=bool)]))


def _write_outputs(out: Path, result: ReconResult, K: Intrinsics, cfg: ReconConfig, t_start: float) -> None:
    from pipeline.recon.report import report_images, write_report_md
    from pipeline.render import Lighting

    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".partial-"))
    try:
        m = result.model
        save_face_model(tmp, m)
        (tmp / "face.ply").write_bytes(ply_bytes(m.vertices, m.faces))
        (tmp / "face.glb").write_bytes(build_glb(m.vertices, m.faces, m.uv, m.texture, {}))
        if cfg.report_images:
            t0 = time.perf_counter()
            light = Lighting(ambient=cfg.texture.ambient, lights=cfg.texture.lights) if cfg.texture.delight else None
            fm, poses = result.full_mesh, result.registration.T_final
            images = report_images(result.meshes, poses, fm.vertices, fm.faces, fm.filled, m, K, light)
            result.report["times_s"]["report_images"] = time.perf_counter() - t0
        result.report["times_s"]["total"] = time.perf_counter() - t_start
        if cfg.report_images:
            write_report_md(tmp, result.report, images)
        (tmp / "report.json").write_text(json.dumps(result.report, indent=1, default=_json_default) + "\n")
        # move into place; report.json last marks the result complete
        old = out / "report.json"
        old.unlink(missing_ok=True)
        names = sorted(p.name for p in tmp.iterdir())
        for name in [n for n in names if n != "report.json"] + ["report.json"]:
            dst = out / name
            if dst.is_dir():
                shutil.rmtree(dst)
            (tmp / name).replace(dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


__all__ = ["ConfigError", "PipelineError", "ReconConfig", "ReconResult", "config_from_dict", "hash_array",
           "load_config", "reconstruct"]
