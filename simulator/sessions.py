"""Simulated capture sessions written straight to disk (no devices): fast input for reconstruction.

``write_simulated_session`` renders the planned views of a virtual subject with
:class:`simulator.world.SimWorld` and writes a complete session-format-v1 session with
pipeline.session_format.SessionWriter: range and RGB per view, by default a re-scan per view
(format 1.1, like the station's motion re-scan), the simulated operator's landmark clicks
(source "simulated"), and the ground truth as one attachment of kind "simulator-truth"
(``truth/simulator-truth.npz``). ``load_truth`` reads that attachment back, and also the compact
per-view JSON truth (``truth/<view id>.json``) that ``station capture --simulate`` writes.
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.scanner_protocol import DEFAULT_SETTINGS, RANGE_WINDOW_BEFORE_FOCUS_MM
from pipeline.errors import SessionFormatError
from pipeline.geometry import Intrinsics, apply, homogeneous, invert
from pipeline.geometry import T_scanner_from_model as scanner_from_model
from pipeline.session_format import MANIFEST, Session, SessionWriter, ViewCapture, read_session
from simulator.head import Identity, build_head, sample_identity, symmetric
from simulator.optics import SCALE_MM, OpticsConfig
from simulator.world import HEAD_IN_MODEL_MM, SimWorld, head_scene_mesh

F64 = NDArray[np.float64]

TRUTH_KIND = "simulator-truth"
TRUTH_FILE = "truth/simulator-truth.npz"
DEFAULT_VIEWS: tuple[tuple[str, float], ...] = (("right45", 45.0), ("front", 0.0), ("left45", -45.0))


@dataclass
class ViewTruth:
    """Ground truth of one simulated view (transforms 4×4, mm; pixels are RGB px).

    spike_mask/missing_reason/true_depth_mm (200×200) are None when the truth came from the compact
    JSON of ``station capture --simulate``, which does not carry them. rescan_spike_mask (200×200) marks
    the spikes of the view's re-scan; None when the view has no re-scan or the truth does not carry it
    (the compact JSON, truth files written before re-scans were simulated)."""

    view_id: str
    table_angle_deg: float
    K_range: Intrinsics
    T_scanner_from_head: F64
    T_scanner_from_model: F64
    T_model_from_head: F64
    landmarks_px: dict[str, tuple[float, float]]
    landmark_visible: dict[str, bool]
    clicked_landmarks_px: dict[str, tuple[float, float]]
    spike_mask: NDArray[np.bool_] | None
    missing_reason: NDArray[np.uint8] | None
    true_depth_mm: NDArray[np.float32] | None
    rescan_spike_mask: NDArray[np.bool_] | None = None


@dataclass
class SessionTruth:
    """Ground truth of a simulated session.

    vertices_head/faces/uv/albedo: the true textured surface in the ``head`` frame;
    T_model_from_head: the subject's nominal placement in the model frame (each view's actual
    placement, incl. head motion, is in ``views[id].T_model_from_head``).
    """

    seed: int
    identity: dict[str, Any]
    vertices_head: F64
    faces: NDArray[np.int32]
    uv: NDArray[np.float32]
    albedo: NDArray[np.uint8]
    T_model_from_head: F64
    landmarks_head: dict[str, F64]
    views: dict[str, ViewTruth]

    @property
    def vertices_model(self) -> F64:
        """True surface in the model frame at the nominal placement (N, 3) mm."""
        return apply(self.T_model_from_head, self.vertices_head)

    @property
    def landmarks_model(self) -> dict[str, F64]:
        return {k: apply(self.T_model_from_head, v[None])[0] for k, v in self.landmarks_head.items()}


def _software_version() -> str:
    try:
        return version("facescan-station")
    except PackageNotFoundError:
        return "0.0.0"


def write_simulated_session(root: Path | str, *, seed: int,
                            views: Sequence[tuple[str, float]] = DEFAULT_VIEWS,
                            noise_sigma_mm: float = 0.1, landmark_noise_px: float = 1.0, spikes: bool = True,
                            motion_mm: float = 0.0, motion_deg: float | None = None,
                            calibration_error: float = 0.0, nominal_calibration: bool = False,
                            identity: Identity | None = None, mirror_symmetric: bool = False,
                            wrinkle_depth_mm: float = 0.0,
                            settings: Mapping[str, float] | None = None,
                            axis_distance_mm: float = 1000.0, subject_id: str | None = None,
                            rescan: bool = True) -> SessionTruth:
    """Write a complete simulated session into ``root`` (must not hold a session yet).

    seed: subject identity (unless ``identity``) and every random effect; views: (name, table
    angle in degrees); noise_sigma_mm: range noise σ; landmark_noise_px: σ of the operator's clicks;
    spikes: edge spikes on/off; motion_mm/motion_deg: head motion between views;
    calibration_error: scale of the seeded error between true and nominal set-up, and
    nominal_calibration: store the nominal (not the true) calibration in the session;
    mirror_symmetric: remove left/right differences; wrinkle_depth_mm: add a forehead wrinkle;
    rescan: also store a re-scan per view (a second scan at the same pose with independent noise and
    spikes, from its own random stream, so the primary scans are bit-identical to ``rescan=False``).
    Returns the ground truth (also stored as the "simulator-truth" attachment).
    """
    if (Path(root) / MANIFEST).exists():
        raise SessionFormatError(f"{root} already holds a session; choose an empty directory")
    p = identity or sample_identity(seed)
    if mirror_symmetric:
        p = symmetric(p)
    if wrinkle_depth_mm:
        p = p.replace(wrinkle_depth_mm=float(wrinkle_depth_mm))
    head = build_head(p)
    world = SimWorld(seed, head=head, motion_mm=motion_mm, motion_deg=motion_deg,
                     calibration_error=calibration_error, landmark_noise_px=landmark_noise_px,
                     axis_distance_mm=axis_distance_mm,
                     optics=OpticsConfig(noise_sigma_mm=noise_sigma_mm, spikes=spikes))
    s = {**DEFAULT_SETTINGS, **{k: float(v) for k, v in (settings or {}).items()}}
    cal = world.calibration(nominal=nominal_calibration, fov_deg=s["fov_deg"])
    devices = {"scanner": f"SIMULATED,VIVID-class,SIM{seed:06d},1.0",
               "turntable": "Grbl 1.1h ['$' for help] (simulated)"}
    view_truth: dict[str, ViewTruth] = {}
    try:
        with SessionWriter.create(root, subject_id or f"sim-{seed}", devices, cal, _software_version(),
                                  plan=tuple(views)) as w:
            for name, angle in views:
                world.set_table_angle(angle)
                cap = world.capture(s)
                again = world.rescan(s) if rescan else None
                offset = s["focus_mm"] - RANGE_WINDOW_BEFORE_FOCUS_MM
                valid = float(np.isfinite(cap.range_mm).mean())
                vid = w.add_view(ViewCapture(name=name, planned_angle_deg=angle, measured_angle_deg=angle,
                                             range_counts=_counts(cap.range_mm, offset), range_scale_mm=SCALE_MM,
                                             range_offset_mm=offset, rgb=cap.rgb, scan_settings=s,
                                             quality={"valid_fraction": valid, "simulated": True},
                                             frame_sequence=cap.truth.capture_index,
                                             rescan_counts=None if again is None else _counts(again.range_mm, offset)))
                w.set_landmarks(vid, cap.truth.clicked_landmarks_px, source="simulated")
                t = cap.truth
                view_truth[vid] = ViewTruth(vid, t.table_angle_deg, t.K_range, t.T_scanner_from_head,
                                            t.T_scanner_from_model, t.T_model_from_head, t.landmarks_px,
                                            t.landmark_visible, t.clicked_landmarks_px, t.spike_mask,
                                            t.missing_reason, t.true_depth_mm,
                                            None if again is None else again.truth.spike_mask)
            truth = SessionTruth(seed=seed, identity=dataclasses.asdict(p), vertices_head=head.vertices,
                                 faces=head.faces, uv=head.uv, albedo=head.albedo,
                                 T_model_from_head=world.mesh.T_model_from_object.copy(),
                                 landmarks_head=dict(head.landmarks), views=view_truth)
            w.add_attachment(TRUTH_FILE, _encode_truth(truth), kind=TRUTH_KIND)
            w.mark_complete()
    finally:
        world.close()
    return truth


def _counts(range_mm: NDArray[np.float32], offset_mm: float) -> NDArray[np.uint16]:
    """Range in mm (NaN missing) → device counts at SCALE_MM mm per count above ``offset_mm``, 0 = missing."""
    return np.where(np.isnan(range_mm), 0,
                    np.clip(np.rint((range_mm.astype(np.float64) - offset_mm) / SCALE_MM), 1, 65535)).astype(np.uint16)


def _encode_truth(t: SessionTruth) -> bytes:
    names = list(t.landmarks_head)
    arrays: dict[str, Any] = {
        "vertices_head": t.vertices_head, "faces": t.faces, "uv": t.uv, "albedo": t.albedo,
        "T_model_from_head": t.T_model_from_head,
        "landmarks_head": np.array([t.landmarks_head[n] for n in names]),
    }
    meta: dict[str, Any] = {"seed": t.seed, "identity": t.identity, "landmark_names": names, "views": {}}
    for vid, v in t.views.items():
        for key in ("T_scanner_from_head", "T_scanner_from_model", "T_model_from_head", "spike_mask",
                    "missing_reason", "true_depth_mm"):
            arrays[f"{vid}/{key}"] = getattr(v, key)
        if v.rescan_spike_mask is not None:
            arrays[f"{vid}/rescan_spike_mask"] = v.rescan_spike_mask
        meta["views"][vid] = {
            "table_angle_deg": v.table_angle_deg, "K_range": v.K_range.to_dict(),
            "landmarks_px": {k: list(p) for k, p in v.landmarks_px.items()},
            "landmark_visible": v.landmark_visible,
            "clicked_landmarks_px": {k: list(p) for k, p in v.clicked_landmarks_px.items()},
        }
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def load_truth(session: Session | Path | str, seed: int | None = None) -> SessionTruth:
    """Read the ground truth of a simulated session (raises SessionFormatError if it has none).

    Two forms are read: the one ``.npz`` of :func:`write_simulated_session`, and the per-view
    ``.json`` files of ``station capture --simulate`` (see :func:`_truth_from_capture_json`; their
    subject is rebuilt from ``seed``, by default the seed named by the simulator's calibration).
    """
    s = session if isinstance(session, Session) else read_session(session)
    files = s.attachments(TRUTH_KIND)
    if not files:
        raise SessionFormatError("this session has no simulator-truth attachment; it was not written by the simulator")
    if all(f.endswith(".json") for f in files):
        return _truth_from_capture_json(s, files, seed)
    npz = [f for f in files if f.endswith(".npz")]
    if not npz:
        raise SessionFormatError(f"simulator-truth attachments {', '.join(files)} are neither .npz nor .json; "
                                 "re-run the simulated capture")
    with np.load(s.path(npz[0]), allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        names = meta["landmark_names"]
        views: dict[str, ViewTruth] = {}
        for vid, m in meta["views"].items():
            views[vid] = ViewTruth(
                view_id=vid, table_angle_deg=float(m["table_angle_deg"]), K_range=Intrinsics.from_dict(m["K_range"]),
                T_scanner_from_head=z[f"{vid}/T_scanner_from_head"],
                T_scanner_from_model=z[f"{vid}/T_scanner_from_model"],
                T_model_from_head=z[f"{vid}/T_model_from_head"],
                landmarks_px={k: (float(p[0]), float(p[1])) for k, p in m["landmarks_px"].items()},
                landmark_visible={k: bool(b) for k, b in m["landmark_visible"].items()},
                clicked_landmarks_px={k: (float(p[0]), float(p[1])) for k, p in m["clicked_landmarks_px"].items()},
                spike_mask=z[f"{vid}/spike_mask"], missing_reason=z[f"{vid}/missing_reason"],
                true_depth_mm=z[f"{vid}/true_depth_mm"],
                rescan_spike_mask=z[f"{vid}/rescan_spike_mask"] if f"{vid}/rescan_spike_mask" in z.files else None)
        lm = z["landmarks_head"]
        return SessionTruth(seed=int(meta["seed"]), identity=meta["identity"], vertices_head=z["vertices_head"],
                            faces=z["faces"], uv=z["uv"], albedo=z["albedo"], T_model_from_head=z["T_model_from_head"],
                            landmarks_head={n: lm[i] for i, n in enumerate(names)}, views=views)


def _truth_from_capture_json(s: Session, files: list[str], seed: int | None) -> SessionTruth:
    """Truth of a ``station capture --simulate`` session: one JSON per attempt (table angle, true
    pose T_scanner_from_head, landmark projections and clicks, subject name), for the accepted views.

    The JSON holds no surface, so the subject is rebuilt from its seed (``seed``, else the one in the
    simulator calibration id ``sim-<seed>-true``) and must have the recorded subject name. The
    session's calibration must be the simulator's true one (source "simulator"): it gives each
    view's K_range and T_scanner_from_model; T_model_from_head = inv(T_scanner_from_model) @
    T_scanner_from_head is then the actual placement incl. any head motion."""
    cal = s.calibration
    if cal.source != "simulator":
        raise SessionFormatError(f"the JSON simulator truth needs the simulator's own calibration, but this session "
                                 f"stores calibration {cal.id!r} (source {cal.source!r}); capture it without "
                                 "a calibration file")
    if seed is None:
        m = re.fullmatch(r"sim-(\d+)-true", cal.id)
        if m is None:
            raise SessionFormatError(f"calibration id {cal.id!r} names no simulator seed; pass seed= to load_truth")
        seed = int(m.group(1))
    by_id = {Path(f).stem: f for f in files}
    docs: dict[str, dict[str, Any]] = {}
    for v in s.accepted_views():
        if v.id not in by_id:
            raise SessionFormatError(f"view {v.id}: no simulator-truth attachment truth/{v.id}.json; "
                                     "the session was not captured by the simulator")
        try:
            docs[v.id] = json.loads(s.path(by_id[v.id]).read_text(encoding="utf-8"))
            np.asarray(docs[v.id]["T_scanner_from_head"], np.float64).reshape(4, 4)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SessionFormatError(f"view {v.id}: simulator truth {by_id[v.id]} is unreadable ({exc}); "
                                     "re-run the simulated capture") from exc
    identity = sample_identity(seed)
    head = build_head(identity)
    name = head_scene_mesh(head).name
    for vid, d in docs.items():
        if d.get("subject") != name:
            raise SessionFormatError(f"view {vid}: the truth's subject is {d.get('subject')!r} but seed {seed} "
                                     f"gives {name!r}; pass the seed the session was captured with")
    K = cal.range_intrinsics
    axis_p, axis_d = np.asarray(cal.axis_point_mm, np.float64), np.asarray(cal.axis_direction, np.float64)
    views: dict[str, ViewTruth] = {}
    for vid, d in docs.items():
        angle = float(d["table_angle_deg"])
        T_sh = np.asarray(d["T_scanner_from_head"], np.float64).reshape(4, 4)
        T_sm = scanner_from_model(angle, axis_p, axis_d)
        views[vid] = ViewTruth(
            view_id=vid, table_angle_deg=angle, K_range=K, T_scanner_from_head=T_sh, T_scanner_from_model=T_sm,
            T_model_from_head=invert(T_sm) @ T_sh,
            landmarks_px={k: (float(p[0]), float(p[1])) for k, p in d["landmarks_px"].items()},
            landmark_visible={k: bool(b) for k, b in d["landmark_visible"].items()},
            clicked_landmarks_px={k: (float(p[0]), float(p[1])) for k, p in d["clicked_landmarks_px"].items()},
            spike_mask=None, missing_reason=None, true_depth_mm=None, rescan_spike_mask=None)
    return SessionTruth(seed=seed, identity=dataclasses.asdict(identity), vertices_head=head.vertices,
                        faces=head.faces, uv=head.uv, albedo=head.albedo,
                        T_model_from_head=homogeneous(np.eye(3), np.asarray(HEAD_IN_MODEL_MM, np.float64)),
                        landmarks_head=dict(head.landmarks), views=views)
