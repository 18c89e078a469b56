"""Session format v1: the one reader and writer of capture sessions (docs/session-format.md).

A session is a directory with a manifest ``session.json`` and one folder per captured view
attempt under ``views/``. Range frames are 16-bit PNGs of device counts
(``mm = offset_mm + scale_mm · count``, count 0 = missing; depth along scanner +Z), RGB
frames are 8-bit RGB PNGs registered to them (docs/frames.md). Since format 1.1 a view may
also hold its motion re-scan (``rescan.png``, encoded like the range); readers must treat
it as optional.

Every write is atomic (temporary file, fsync, rename, fsync of the directory) and the
manifest is rewritten last, so a crash leaves the old session or the new one; a view
folder that the manifest does not list is never counted.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import fcntl
import hashlib
import json
import os
import re
import secrets
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import jsonschema
import numpy as np
from numpy.typing import NDArray

from pipeline.errors import SessionFormatError
from pipeline.geometry import Intrinsics

FORMAT_NAME = "facescan-session"
FORMAT_VERSION = "1.1"
SUPPORTED_MAJOR = 1
MANIFEST = "session.json"
LOCK = ".session.lock"
MAX_MANIFEST_BYTES = 16 * 1024 * 1024
MAX_FILE_BYTES = 256 * 1024 * 1024
VIEW_STATUSES = ("accepted", "rejected", "retaken")
LANDMARK_SOURCES = ("none", "operator", "proposed", "simulated")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SAFE_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def utc_now() -> str:
    """Current time as ISO 8601 UTC with millisecond precision."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_schema() -> dict[str, Any]:
    """The JSON Schema of the manifest, as shipped in the package."""
    text = resources.files("pipeline").joinpath("session-v1.schema.json").read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


@dataclass(frozen=True)
class Calibration:
    """Scanner projection and turntable axis, both in the scanner frame (mm, docs/frames.md)."""

    range_intrinsics: Intrinsics
    axis_point_mm: tuple[float, float, float]
    axis_direction: tuple[float, float, float]
    id: str
    source: str
    created: str
    residuals: dict[str, float] = field(default_factory=dict)
    version: int = 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "id": self.id,
            "source": self.source,
            "created": self.created,
            "range_intrinsics": self.range_intrinsics.to_dict(),
            "turntable_axis": {"point_mm": [float(x) for x in self.axis_point_mm],
                               "direction": [float(x) for x in self.axis_direction]},
            "residuals": dict(self.residuals),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Calibration:
        axis = d["turntable_axis"]
        p, v = axis["point_mm"], axis["direction"]
        return cls(
            range_intrinsics=Intrinsics.from_dict(d["range_intrinsics"]),
            axis_point_mm=(float(p[0]), float(p[1]), float(p[2])),
            axis_direction=(float(v[0]), float(v[1]), float(v[2])),
            id=str(d["id"]),
            source=str(d["source"]),
            created=str(d["created"]),
            residuals={str(k): float(x) for k, x in d.get("residuals", {}).items()},
            version=int(d.get("version", 1)),
        )


@dataclass
class ViewCapture:
    """One captured view attempt as handed to the writer.

    range_counts: (H, W) uint16 device counts, mm = range_offset_mm + range_scale_mm · count, 0 = missing.
    rgb: (2H, 2W, 3) uint8 in RGB order, registered to the range image.
    Angles are turntable angles in degrees (docs/frames.md).
    rescan_counts: optional (H, W) uint16, the same shape as range_counts: a second scan of the same
    view at the same pose, taken right after the first (the station's motion re-scan), encoded like
    the range: mm = rescan_offset_mm + rescan_scale_mm · count, 0 = missing. rescan_scale_mm and
    rescan_offset_mm (mm) default to the primary's when None.
    """

    name: str
    planned_angle_deg: float
    measured_angle_deg: float
    range_counts: NDArray[np.uint16]
    range_scale_mm: float
    range_offset_mm: float
    rgb: NDArray[np.uint8]
    scan_settings: dict[str, float] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)
    status: str = "accepted"
    reason: str = ""
    captured_at: str | None = None
    frame_sequence: int | None = None
    rescan_counts: NDArray[np.uint16] | None = None
    rescan_scale_mm: float | None = None
    rescan_offset_mm: float | None = None


@dataclass(frozen=True)
class ViewRecord:
    """A view attempt as listed in the manifest. Landmarks are RGB pixel coordinates (u, v).

    Shapes are (height, width) in pixels, scales and offsets in mm. The ``rescan_*`` fields
    describe the view's optional re-scan (format 1.1) and are all None when it has none.
    """

    id: str
    name: str
    attempt: int
    dir: str
    planned_angle_deg: float
    measured_angle_deg: float
    captured_at: str
    status: str
    reason: str
    quality: dict[str, Any]
    scan_settings: dict[str, float]
    range_file: str
    range_shape: tuple[int, int]
    range_scale_mm: float
    range_offset_mm: float
    rgb_file: str
    rgb_shape: tuple[int, int]
    landmarks: dict[str, tuple[float, float]]
    landmark_source: str
    frame_sequence: int | None
    rescan_file: str | None = None
    rescan_shape: tuple[int, int] | None = None
    rescan_scale_mm: float | None = None
    rescan_offset_mm: float | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViewRecord:
        rng, rgb, lm, res = d["range"], d["rgb"], d["landmarks"], d.get("rescan")
        return cls(
            id=d["id"], name=d["name"], attempt=int(d["attempt"]), dir=d["dir"],
            planned_angle_deg=float(d["planned_angle_deg"]), measured_angle_deg=float(d["measured_angle_deg"]),
            captured_at=d["captured_at"], status=d["status"], reason=d["reason"],
            quality=dict(d["quality"]), scan_settings={k: float(v) for k, v in d["scan_settings"].items()},
            range_file=rng["file"], range_shape=(int(rng["height"]), int(rng["width"])),
            range_scale_mm=float(rng["scale_mm"]), range_offset_mm=float(rng["offset_mm"]),
            rgb_file=rgb["file"], rgb_shape=(int(rgb["height"]), int(rgb["width"])),
            landmarks={k: (float(v[0]), float(v[1])) for k, v in lm["points"].items()},
            landmark_source=lm["source"], frame_sequence=d.get("frame_sequence"),
            rescan_file=None if res is None else res["file"],
            rescan_shape=None if res is None else (int(res["height"]), int(res["width"])),
            rescan_scale_mm=None if res is None else float(res["scale_mm"]),
            rescan_offset_mm=None if res is None else float(res["offset_mm"]),
        )


@dataclass
class ValidationReport:
    """Every problem found in a session: errors make it invalid, warnings do not."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors


# ----------------------------------------------------------------------------- path safety

def check_relpath(root: Path, rel: str, what: str) -> Path:
    """Resolve a manifest file name inside ``root``, refusing traversal, absolute paths and symlinks out."""
    if not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel:
        raise SessionFormatError(f"{what}: file name {rel!r} is not a relative POSIX path")
    p = PurePosixPath(rel)
    if p.is_absolute():
        raise SessionFormatError(f"{what}: file name {rel!r} is absolute; use a path relative to the session")
    if any(part in ("..", ".") or not _SAFE_PART.match(part) for part in p.parts):
        raise SessionFormatError(f"{what}: file name {rel!r} leaves the session or has unsafe parts")
    full = root.joinpath(*p.parts)
    real_root = root.resolve()
    try:
        real = full.resolve()
    except (OSError, RuntimeError) as exc:
        raise SessionFormatError(f"{what}: cannot resolve {rel!r}: {exc}") from exc
    if real != real_root and real_root not in real.parents:
        raise SessionFormatError(f"{what}: {rel!r} is a symlink that points outside the session")
    return full


# ----------------------------------------------------------------------------- PNG I/O

def _png_header(path: Path, what: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, read before any decoding."""
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise SessionFormatError(f"{what}: {path.name} is not a PNG file")
    w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
    return w, h, depth, ctype


def _read_png(path: Path, what: str, shape: tuple[int, int], depth: int, ctype: int) -> NDArray[Any]:
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise SessionFormatError(f"{what}: {path.name} is {size} bytes, above the {MAX_FILE_BYTES}-byte limit")
    w, h, d, c = _png_header(path, what)
    if (h, w) != shape:
        raise SessionFormatError(f"{what}: {path.name} is {w}x{h} pixels but the manifest says {shape[1]}x{shape[0]}")
    if (d, c) != (depth, ctype):
        kind = "16-bit greyscale" if ctype == 0 else "8-bit RGB"
        raise SessionFormatError(f"{what}: {path.name} must be a {kind} PNG (bit depth {d}, colour type {c} found)")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionFormatError(f"{what}: {path.name} could not be decoded; the file is corrupt")
    return np.asarray(img)


def _encode_png(img: NDArray[Any]) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SessionFormatError("could not encode PNG")
    return bytes(buf.tobytes())


# ----------------------------------------------------------------------------- durable writes

def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file_durable(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically: temporary file, fsync, rename, fsync of the directory."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        _write_file_durable(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


# ----------------------------------------------------------------------------- validation

def _schema_errors(manifest: Any) -> list[str]:
    validator = jsonschema.Draft202012Validator(load_schema())
    out = []
    for err in sorted(validator.iter_errors(manifest), key=lambda e: list(map(str, e.absolute_path))):
        where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err.absolute_path).lstrip(".")
        out.append(f"{MANIFEST}: {where or 'top level'}: {err.message}")
    return out


def _check_version(manifest: Mapping[str, Any]) -> None:
    version = manifest.get("format_version")
    if not isinstance(version, str) or not re.fullmatch(r"[0-9]+\.[0-9]+", version):
        raise SessionFormatError(f"{MANIFEST}: format_version {version!r} is not of the form MAJOR.MINOR")
    major = int(version.split(".")[0])
    if major > SUPPORTED_MAJOR:
        raise SessionFormatError(
            f"{MANIFEST}: session format {version} is newer than this station reads ({SUPPORTED_MAJOR}.x); "
            "upgrade facescan-station to read it")
    if major < 1:
        raise SessionFormatError(f"{MANIFEST}: session format {version} is not a released version")


def _load_manifest(root: Path) -> dict[str, Any]:
    if not root.is_dir():
        raise SessionFormatError(f"{root}: not a session directory (it does not exist or is not a folder)")
    path = root / MANIFEST
    if path.is_symlink():
        raise SessionFormatError(f"{MANIFEST} is a symlink; a session manifest must be a regular file")
    if not path.is_file():
        raise SessionFormatError(f"{root}: {MANIFEST} is missing; this folder is not a session")
    size = path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise SessionFormatError(f"{MANIFEST} is {size} bytes, above the {MAX_MANIFEST_BYTES}-byte limit")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SessionFormatError(f"{MANIFEST} is not valid JSON: {exc}") from exc
    if not isinstance(manifest, dict):
        raise SessionFormatError(f"{MANIFEST} must hold a JSON object")
    if manifest.get("format") != FORMAT_NAME:
        raise SessionFormatError(f"{MANIFEST}: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
    _check_version(manifest)
    return manifest


def _semantic_errors(root: Path, manifest: Mapping[str, Any], verify: bool) -> tuple[list[str], list[str]]:
    errors: list[str] = []
    warnings: list[str] = []
    files: Mapping[str, Any] = manifest["files"]
    for rel, meta in files.items():
        try:
            full = check_relpath(root, rel, "files")
        except SessionFormatError as exc:
            errors.append(str(exc))
            continue
        if full.is_symlink() or not full.is_file():
            errors.append(f"files: {rel} is missing" if not full.exists() else f"files: {rel} is not a regular file")
            continue
        size = full.stat().st_size
        if size != meta["size"]:
            errors.append(f"files: {rel} is {size} bytes but the manifest says {meta['size']}")
        elif verify and sha256_file(full) != meta["sha256"]:
            errors.append(f"files: {rel} has a wrong sha256 checksum; the file is corrupt")
    plan_names = [p["name"] for p in manifest["plan"]]
    if len(set(plan_names)) != len(plan_names):
        errors.append(f"{MANIFEST}: plan lists a view name twice")
    seen_ids: set[str] = set()
    accepted: dict[str, str] = {}
    for i, v in enumerate(manifest["views"]):
        where = f"views[{i}] ({v['id']})"
        if v["id"] in seen_ids:
            errors.append(f"{where}: id is used twice")
        seen_ids.add(v["id"])
        if v["status"] == "accepted":
            if v["name"] in accepted:
                errors.append(f"{where}: a second accepted view named {v['name']!r} (first: {accepted[v['name']]})")
            accepted[v["name"]] = v["id"]
        rng, rgb, res = v["range"], v["rgb"], v.get("rescan")
        if (rgb["width"], rgb["height"]) != (2 * rng["width"], 2 * rng["height"]):
            errors.append(f"{where}: rgb is {rgb['width']}x{rgb['height']} but must be twice the range size "
                          f"({2 * rng['width']}x{2 * rng['height']}) to be registered")
        if res is not None and (res["width"], res["height"]) != (rng["width"], rng["height"]):
            errors.append(f"{where}: rescan is {res['width']}x{res['height']} but must be the range size "
                          f"({rng['width']}x{rng['height']})")
        for key in [k for k in ("range", "rgb", "rescan") if k in v]:  # rescan is optional
            rel = v[key]["file"]
            if rel not in files:
                errors.append(f"{where}: {key} file {rel} is not listed in files")
            elif not rel.startswith(v["dir"].rstrip("/") + "/"):
                errors.append(f"{where}: {key} file {rel} is outside the view folder {v['dir']}")
        w, h = rgb["width"], rgb["height"]
        for name, (u, vv) in v["landmarks"]["points"].items():
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= vv <= h - 0.5):
                errors.append(f"{where}: landmark {name} at ({u:g}, {vv:g}) is outside the {w}x{h} RGB image")
    for j, a in enumerate(manifest.get("attachments", [])):
        if a["file"] not in files:
            errors.append(f"attachments[{j}]: {a['file']} is not listed in files")
    views_dir = root / "views"
    if views_dir.is_dir():
        listed = {v["dir"] for v in manifest["views"]}
        for child in sorted(views_dir.iterdir()):
            rel = f"views/{child.name}"
            if rel not in listed:
                warnings.append(f"{rel} is not listed in the manifest and is ignored "
                                "(left by an interrupted write; no data in it counts as captured)")
    return errors, warnings


def validate_session(root: Path, verify: bool = True) -> ValidationReport:
    """Check a session completely and collect every problem (used by ``station session validate``)."""
    report = ValidationReport()
    try:
        manifest = _load_manifest(Path(root))
    except SessionFormatError as exc:
        report.errors.append(str(exc))
        return report
    report.errors.extend(_schema_errors(manifest))
    if report.errors:
        return report
    errors, warnings = _semantic_errors(Path(root), manifest, verify)
    report.errors.extend(errors)
    report.warnings.extend(warnings)
    return report


# ----------------------------------------------------------------------------- reader

def _counts_to_mm(counts: NDArray[np.uint16], scale_mm: float, offset_mm: float) -> NDArray[np.float32]:
    """Device counts → depth in mm (``offset_mm + scale_mm · count``) as float32, NaN where count is 0."""
    mm = (offset_mm + scale_mm * counts.astype(np.float64)).astype(np.float32)
    mm[counts == 0] = np.nan
    return mm


class Session:
    """A validated session on disk, read-only. Use ``read_session`` to open one."""

    def __init__(self, root: Path, manifest: dict[str, Any], warnings: list[str]) -> None:
        self.root = root
        self.manifest = manifest
        self.warnings = warnings
        self.calibration = Calibration.from_dict(manifest["calibration"])
        self.views = [ViewRecord.from_dict(v) for v in manifest["views"]]

    @property
    def session_id(self) -> str:
        return str(self.manifest["session_id"])

    @property
    def plan(self) -> list[tuple[str, float]]:
        return [(p["name"], float(p["angle_deg"])) for p in self.manifest["plan"]]

    def accepted_views(self) -> list[ViewRecord]:
        """The accepted attempt of each view name, in capture order."""
        return [v for v in self.views if v.status == "accepted"]

    def view(self, view_id: str) -> ViewRecord:
        for v in self.views:
            if v.id == view_id:
                return v
        raise SessionFormatError(f"session {self.session_id} has no view {view_id!r}")

    def path(self, rel: str) -> Path:
        return check_relpath(self.root, rel, "file")

    def load_range_counts(self, view: ViewRecord) -> NDArray[np.uint16]:
        """Raw range counts (H, W) uint16; 0 = missing."""
        img = _read_png(self.path(view.range_file), f"view {view.id} range", view.range_shape, 16, 0)
        return np.ascontiguousarray(img, dtype=np.uint16)

    def load_range_mm(self, view: ViewRecord) -> NDArray[np.float32]:
        """Depth along scanner +Z in mm, (H, W) float32, NaN where the scanner saw nothing."""
        return _counts_to_mm(self.load_range_counts(view), view.range_scale_mm, view.range_offset_mm)

    def load_rescan_mm(self, view: ViewRecord) -> NDArray[np.float32] | None:
        """The view's re-scan as depth along scanner +Z in mm, (H, W) float32, NaN where missing.

        None when the view has no re-scan (format 1.0, or a station that took none).
        """
        if (view.rescan_file is None or view.rescan_shape is None or view.rescan_scale_mm is None
                or view.rescan_offset_mm is None):
            return None
        img = _read_png(self.path(view.rescan_file), f"view {view.id} rescan", view.rescan_shape, 16, 0)
        return _counts_to_mm(np.asarray(img, dtype=np.uint16), view.rescan_scale_mm, view.rescan_offset_mm)

    def load_rgb(self, view: ViewRecord) -> NDArray[np.uint8]:
        """RGB image (2H, 2W, 3) uint8 in RGB order."""
        img = _read_png(self.path(view.rgb_file), f"view {view.id} rgb", view.rgb_shape, 8, 2)
        return np.ascontiguousarray(img[:, :, ::-1])

    def attachments(self, kind: str | None = None) -> list[str]:
        return [a["file"] for a in self.manifest.get("attachments", []) if kind is None or a["kind"] == kind]

    def file_sha256(self, rel: str) -> str:
        return str(self.manifest["files"][rel]["sha256"])


def read_session(root: Path | str, verify: bool = True) -> Session:
    """Open and validate a session; raises SessionFormatError naming the first problem found."""
    root = Path(root)
    report = validate_session(root, verify)
    if report.errors:
        more = f" (and {len(report.errors) - 1} more problems)" if len(report.errors) > 1 else ""
        raise SessionFormatError(f"{root}: {report.errors[0]}{more}")
    return Session(root, _load_manifest(root), report.warnings)


# ----------------------------------------------------------------------------- writer

class SessionWriter:
    """The only code that changes a session directory. Holds an exclusive lock while open."""

    def __init__(self, root: Path, manifest: dict[str, Any], lock_fd: int) -> None:
        self.root = root
        self._manifest = manifest
        self._lock_fd = lock_fd

    # -- opening
    @staticmethod
    def _lock(root: Path) -> int:
        fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            os.close(fd)
            raise SessionFormatError(f"{root}: another station process is writing this session") from exc
        return fd

    @classmethod
    def create(cls, root: Path | str, subject_id: str, devices: Mapping[str, str], calibration: Calibration,
               software_version: str, session_id: str | None = None,
               plan: Sequence[tuple[str, float]] = (("right45", 45.0), ("front", 0.0), ("left45", -45.0))
               ) -> SessionWriter:
        """Start a new session in an empty or absent directory."""
        root = Path(root)
        if (root / MANIFEST).exists():
            raise SessionFormatError(f"{root} already holds a session; resume it instead of creating a new one")
        root.mkdir(parents=True, exist_ok=True)
        (root / "views").mkdir(exist_ok=True)
        now = utc_now()
        sid = session_id or f"{_dt.datetime.now(_dt.UTC):%Y%m%dT%H%M%SZ}-{secrets.token_hex(3)}"
        manifest: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "session_id": sid,
            "created": now,
            "updated": now,
            "software": {"name": "facescan-station", "version": software_version},
            "subject_id": subject_id,
            "devices": {"scanner": devices.get("scanner", ""), "turntable": devices.get("turntable", "")},
            "calibration": calibration.to_dict(),
            "state": "capturing",
            "plan": [{"name": n, "angle_deg": float(a)} for n, a in plan],
            "views": [],
            "files": {},
            "attachments": [],
            "provenance": [],
        }
        errors = _schema_errors(manifest)
        if errors:
            raise SessionFormatError(errors[0])
        writer = cls(root, manifest, cls._lock(root))
        writer._commit()
        return writer

    @classmethod
    def open(cls, root: Path | str) -> SessionWriter:
        """Open an existing session for appending (resume). Unknown manifest fields are kept."""
        root = Path(root)
        read_session(root, verify=True)
        fd = cls._lock(root)
        return cls(root, _load_manifest(root), fd)

    def close(self) -> None:
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state
    @property
    def manifest(self) -> dict[str, Any]:
        return copy.deepcopy(self._manifest)

    def session(self) -> Session:
        return Session(self.root, copy.deepcopy(self._manifest), [])

    def _commit(self) -> None:
        self._manifest["updated"] = utc_now()
        data = json.dumps(self._manifest, indent=2, sort_keys=False).encode("utf-8") + b"\n"
        write_atomic(self.root / MANIFEST, data)

    def _view(self, view_id: str) -> dict[str, Any]:
        for v in self._manifest["views"]:
            if v["id"] == view_id:
                return v
        raise SessionFormatError(f"session has no view {view_id!r}")

    # -- views
    def add_view(self, cap: ViewCapture) -> str:
        """Write one view attempt durably, then list it in the manifest. Returns its id (``name-attempt``).

        The attempt's files (range, RGB and, when given, the re-scan) go into its folder in one
        atomic rename.
        """
        counts = np.asarray(cap.range_counts)
        rgb = np.asarray(cap.rgb)
        rescan = None if cap.rescan_counts is None else np.asarray(cap.rescan_counts)
        if counts.dtype != np.uint16 or counts.ndim != 2:
            raise SessionFormatError(
                f"view {cap.name}: range must be a 2-D uint16 array, got {counts.dtype} {counts.shape}")
        h, w = counts.shape
        if rgb.dtype != np.uint8 or rgb.shape != (2 * h, 2 * w, 3):
            raise SessionFormatError(
                f"view {cap.name}: rgb must be uint8 ({2 * h}, {2 * w}, 3), got {rgb.dtype} {rgb.shape}")
        if rescan is not None and (rescan.dtype != np.uint16 or rescan.shape != counts.shape):
            raise SessionFormatError(
                f"view {cap.name}: rescan must be uint16 {counts.shape} like the range, "
                f"got {rescan.dtype} {rescan.shape}")
        if cap.status not in VIEW_STATUSES:
            raise SessionFormatError(f"view {cap.name}: status {cap.status!r} is not one of {VIEW_STATUSES}")
        if cap.status == "accepted" and any(
                v["name"] == cap.name and v["status"] == "accepted" for v in self._manifest["views"]):
            raise SessionFormatError(
                f"view {cap.name} already has an accepted attempt; reject it before adding another")
        views_dir = self.root / "views"
        attempts = [v["attempt"] for v in self._manifest["views"] if v["name"] == cap.name]
        attempt = max(attempts, default=0) + 1
        while (views_dir / f"{cap.name}-{attempt}").exists():  # skip folders left by an interrupted write
            attempt += 1
        view_id = f"{cap.name}-{attempt}"
        rel_dir = f"views/{view_id}"
        blobs = {"range.png": _encode_png(counts), "rgb.png": _encode_png(np.ascontiguousarray(rgb[:, :, ::-1]))}
        if rescan is not None:
            blobs["rescan.png"] = _encode_png(rescan)
        tmp = views_dir / f".tmp-{view_id}-{secrets.token_hex(4)}"
        tmp.mkdir()
        try:
            for name, data in blobs.items():
                _write_file_durable(tmp / name, data)
            _fsync_dir(tmp)
            os.rename(tmp, views_dir / view_id)
        except BaseException:
            for child in tmp.glob("*"):
                with contextlib.suppress(OSError):
                    child.unlink()
            with contextlib.suppress(OSError):
                tmp.rmdir()
            raise
        _fsync_dir(views_dir)
        for name, data in blobs.items():
            self._manifest["files"][f"{rel_dir}/{name}"] = _file_entry(data)
        record = {
            "id": view_id,
            "name": cap.name,
            "attempt": attempt,
            "dir": rel_dir,
            "planned_angle_deg": float(cap.planned_angle_deg),
            "measured_angle_deg": float(cap.measured_angle_deg),
            "captured_at": cap.captured_at or utc_now(),
            "status": cap.status,
            "reason": cap.reason,
            "frame_sequence": cap.frame_sequence,
            "quality": _jsonable(cap.quality),
            "scan_settings": {k: float(v) for k, v in cap.scan_settings.items()},
            "range": _range_entry(f"{rel_dir}/range.png", w, h, cap.range_scale_mm, cap.range_offset_mm),
            "rgb": {"file": f"{rel_dir}/rgb.png", "width": 2 * w, "height": 2 * h},
            "landmarks": {"source": "none", "points": {}},
        }
        if rescan is not None:
            record["rescan"] = _range_entry(
                f"{rel_dir}/rescan.png", w, h,
                cap.range_scale_mm if cap.rescan_scale_mm is None else cap.rescan_scale_mm,
                cap.range_offset_mm if cap.rescan_offset_mm is None else cap.rescan_offset_mm)
            # A resumed 1.0 session now holds a 1.1 field; its version must say so.
            if _version_tuple(self._manifest["format_version"]) < _version_tuple(FORMAT_VERSION):
                self._manifest["format_version"] = FORMAT_VERSION
        self._manifest["views"].append(record)
        self._validated_commit(f"view {view_id}")
        return view_id

    def set_view_status(self, view_id: str, status: str, reason: str = "") -> None:
        if status not in VIEW_STATUSES:
            raise SessionFormatError(f"view {view_id}: status {status!r} is not one of {VIEW_STATUSES}")
        v = self._view(view_id)
        if status == "accepted" and any(o["name"] == v["name"] and o["status"] == "accepted" and o["id"] != view_id
                                        for o in self._manifest["views"]):
            raise SessionFormatError(f"view {v['name']} already has an accepted attempt")
        v["status"], v["reason"] = status, reason
        self._validated_commit(f"view {view_id}")

    def set_landmarks(self, view_id: str, points: Mapping[str, Sequence[float]], source: str) -> None:
        """Store landmarks of one view as RGB pixel coordinates (u, v)."""
        if source not in LANDMARK_SOURCES:
            raise SessionFormatError(f"view {view_id}: landmark source {source!r} is not one of {LANDMARK_SOURCES}")
        v = self._view(view_id)
        v["landmarks"] = {"source": source, "points": {k: [float(p[0]), float(p[1])] for k, p in points.items()}}
        self._validated_commit(f"view {view_id} landmarks")

    def add_attachment(self, rel: str, data: bytes, kind: str) -> None:
        """Store an extra file (e.g. simulator ground truth) atomically and checksum it."""
        full = check_relpath(self.root, rel, "attachment")
        if rel in self._manifest["files"]:
            raise SessionFormatError(f"attachment {rel} already exists in this session")
        full.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(full, data)
        self._manifest["files"][rel] = _file_entry(data)
        self._manifest.setdefault("attachments", []).append({"file": rel, "kind": kind})
        self._validated_commit(f"attachment {rel}")

    def add_provenance(self, stage: str, params: Mapping[str, Any], inputs: Mapping[str, str],
                       outputs: Sequence[str] = ()) -> None:
        """Record how a derived output was made: stage, parameters and sha256 of each input."""
        self._manifest.setdefault("provenance", []).append({
            "stage": stage, "params": _jsonable(dict(params)), "inputs": dict(inputs),
            "outputs": list(outputs), "created": utc_now(),
            "software_version": self._manifest["software"]["version"],
        })
        self._validated_commit(f"provenance {stage}")

    def mark_complete(self) -> None:
        self._manifest["state"] = "complete"
        self._validated_commit("state")

    def _validated_commit(self, what: str) -> None:
        errors = _schema_errors(self._manifest)
        if errors:
            raise SessionFormatError(f"{what}: {errors[0]}")
        self._commit()


def _range_entry(rel: str, width: int, height: int, scale_mm: float, offset_mm: float) -> dict[str, Any]:
    """The manifest entry of a range-encoded image (range or re-scan): counts, mm = offset + scale · count."""
    return {"file": rel, "width": width, "height": height, "sample": "uint16",
            "scale_mm": float(scale_mm), "offset_mm": float(offset_mm), "missing_value": 0}


def _version_tuple(version: str) -> tuple[int, int]:
    """(major, minor) of a checked ``MAJOR.MINOR`` format version."""
    major, minor = version.split(".")
    return int(major), int(minor)


def _file_entry(data: bytes) -> dict[str, Any]:
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _jsonable(obj: Any) -> Any:
    """Plain JSON types from numpy scalars/arrays nested in dicts and lists."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        f = float(obj)
        return f if np.isfinite(f) else None
    return obj

