"""``station landmarks``: landmark templates for the operator, accepting their files, proposals.

Landmarks are RGB pixel coordinates (u = column, v = row, pixel centres at integers;
docs/frames.md) of the canonical names in pipeline.landmarks. The paper picks them by hand;
the proposer (pipeline.landmark_proposer) pre-fills the templates so the operator only
corrects them.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from pipeline.landmark_proposer import propose_landmarks
from pipeline.landmarks import LANDMARKS
from pipeline.session_format import Session, SessionWriter, ViewRecord, read_session, write_atomic
from station.errors import StationError

TEMPLATE_KIND = "facescan-landmarks"


def default_template_dir(session_dir: Path) -> Path:
    """Templates live beside the session (the session folder is written only by the session writer)."""
    return session_dir.parent / f"{session_dir.name}-landmarks"


def view_proposals(session: Session, view: ViewRecord) -> dict[str, tuple[float, float, float]]:
    """Proposer output for one stored view: name → (u, v, confidence)."""
    props = propose_landmarks(session.load_range_mm(view), session.load_rgb(view),
                              session.calibration.range_intrinsics, view.measured_angle_deg,
                              session.calibration.axis_point_mm, session.calibration.axis_direction)
    return {n: (p.u, p.v, p.confidence) for n, p in props.items()}


def make_template(session: Session, view: ViewRecord, propose: bool) -> dict[str, Any]:
    """The template document of one view: every canonical name, with a position or null."""
    props = view_proposals(session, view) if propose else {}
    points: dict[str, list[float] | None] = {}
    confidence: dict[str, float] = {}
    for name in LANDMARKS:
        if name in view.landmarks:
            u, v = view.landmarks[name]
            points[name] = [round(u, 2), round(v, 2)]
            confidence[name] = 1.0
        elif name in props:
            u, v, c = props[name]
            points[name] = [round(u, 2), round(v, 2)]
            confidence[name] = round(c, 3)
        else:
            points[name] = None
    h, w = view.rgb_shape
    return {
        "kind": TEMPLATE_KIND,
        "session_id": session.session_id,
        "view_id": view.id,
        "view": view.name,
        "image": str(session.path(view.rgb_file).resolve()),
        "image_size": [w, h],
        "coordinates": "RGB pixel centres: u = column 0..W-1, v = row 0..H-1 (docs/frames.md)",
        "source_of_positions": view.landmark_source if view.landmarks else ("proposed" if props else "none"),
        "landmarks": points,
        "confidence": confidence,
        "descriptions": dict(LANDMARKS),
    }


def parse_landmark_file(path: Path, session: Session) -> tuple[str, dict[str, tuple[float, float]]]:
    """Validate one operator landmark file; returns (view id, points). Nulls are skipped."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StationError(f"{path}: cannot read the landmark file ({exc})") from exc
    if not isinstance(doc, dict) or "view_id" not in doc or not isinstance(doc.get("landmarks"), dict):
        raise StationError(f"{path}: not a landmark file (needs \"view_id\" and a \"landmarks\" object; "
                           "start from the template station landmarks writes)")
    if doc.get("session_id") not in (None, session.session_id):
        raise StationError(f"{path}: written for session {doc['session_id']}, not {session.session_id}")
    view_id = str(doc["view_id"])
    try:
        view = session.view(view_id)
    except Exception as exc:
        raise StationError(f"{path}: the session has no view {view_id!r}") from exc
    h, w = view.rgb_shape
    points: dict[str, tuple[float, float]] = {}
    for name, p in doc["landmarks"].items():
        if name not in LANDMARKS:
            raise StationError(f"{path}: unknown landmark {name!r}; names are those of the template")
        if p is None:
            continue
        if (not isinstance(p, list | tuple) or len(p) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in p)):
            raise StationError(f"{path}: {name} must be [u, v] in pixels or null, got {p!r}")
        u, v = float(p[0]), float(p[1])
        if not (math.isfinite(u) and math.isfinite(v)):
            raise StationError(f"{path}: {name} has a non-finite coordinate")
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise StationError(f"{path}: {name} at ({u:g}, {v:g}) is outside the {w}x{h} image")
        points[name] = (u, v)
    return view_id, points


def _landmark_files(p: Path) -> list[Path]:
    if p.is_dir():
        files = sorted(p.glob("*.json"))
        if not files:
            raise StationError(f"{p}: no landmark files (*.json) in this folder")
        return files
    if not p.is_file():
        raise StationError(f"{p}: no such landmark file or folder")
    return [p]


def _cmd(args: argparse.Namespace) -> int:
    root = Path(args.session)
    session = read_session(root, verify=True)
    views = session.accepted_views()
    if not views:
        raise StationError(f"{root}: the session has no accepted views yet")
    if args.accept:
        parsed = [parse_landmark_file(f, session) for f in _landmark_files(Path(args.accept))]
        with SessionWriter.open(root) as w:
            for view_id, pts in parsed:
                w.set_landmarks(view_id, pts, source="operator")
                print(f"{view_id}: stored {len(pts)} operator landmarks")
        return 0
    if args.propose:
        with SessionWriter.open(root) as w:
            for view in views:
                if view.landmark_source == "operator" and not args.force:
                    print(f"{view.id}: keeps its operator landmarks (use --force to replace them)")
                    continue
                props = view_proposals(session, view)
                w.set_landmarks(view.id, {n: (u, v) for n, (u, v, _) in props.items()}, source="proposed")
                print(f"{view.id}: stored {len(props)} proposed landmarks")
        return 0
    out = Path(args.templates) if args.templates else default_template_dir(root)
    out.mkdir(parents=True, exist_ok=True)
    for view in views:
        doc = make_template(session, view, propose=not args.no_propose)
        path = out / f"{view.id}.json"
        write_atomic(path, (json.dumps(doc, indent=2) + "\n").encode("utf-8"))
        filled = sum(p is not None for p in doc["landmarks"].values())
        print(f"{view.id}: template {path} ({filled}/{len(LANDMARKS)} positions filled, "
              f"{doc['source_of_positions']})")
    print(f"Correct the positions (pixels in {views[0].rgb_shape[1]}x{views[0].rgb_shape[0]} RGB images; "
          f"null = not visible), then run: station landmarks {root} --accept {out}")
    return 0


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Without options: write one template per accepted view (pre-filled by "
                     "the proposer). --accept reads the corrected files and stores them as "
                     "operator landmarks; --propose stores the proposals directly.")
    p.add_argument("session", metavar="DIR", help="session folder")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--accept", metavar="FILE_OR_DIR", help="store landmark files (pixel coordinates)")
    mode.add_argument("--propose", action="store_true", help="store the automatic proposals (source 'proposed')")
    p.add_argument("--templates", metavar="DIR", help="where to write templates (default: DIR-landmarks beside it)")
    p.add_argument("--no-propose", action="store_true", help="write empty templates (no proposer)")
    p.add_argument("--force", action="store_true", help="with --propose: replace operator landmarks too")
    p.set_defaults(func=_cmd)
