"""``station session validate DIR``: check a session against format v1, for people and for scripts."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pipeline.session_format import read_session, validate_session


def _summary(root: Path) -> dict[str, Any]:
    s = read_session(root, verify=False)
    return {
        "session_id": s.session_id,
        "subject_id": s.manifest["subject_id"],
        "state": s.manifest["state"],
        "format_version": s.manifest["format_version"],
        "views": [{"id": v.id, "status": v.status, "landmarks": len(v.landmarks)} for v in s.views],
        "accepted": [v.name for v in s.accepted_views()],
        "missing": [n for n, _ in s.plan if n not in {v.name for v in s.accepted_views()}],
        "files": len(s.manifest["files"]),
    }


def run_validate(args: argparse.Namespace) -> int:
    root = Path(args.dir)
    report = validate_session(root, verify=True)
    summary = _summary(root) if report.ok else None
    if args.json:
        print(json.dumps({"valid": report.ok, "errors": report.errors, "warnings": report.warnings,
                          "summary": summary}, indent=2))
    else:
        for e in report.errors:
            print(f"error: {e}")
        for w in report.warnings:
            print(f"warning: {w}")
        if summary is not None:
            views = ", ".join(f"{v['id']} {v['status']}" for v in summary["views"]) or "none"
            print(f"{root}: valid session {summary['session_id']} (format {summary['format_version']}, "
                  f"{summary['state']}), subject {summary['subject_id']}")
            print(f"  views: {views}")
            print(f"  accepted: {', '.join(summary['accepted']) or 'none'}; "
                  f"still to capture: {', '.join(summary['missing']) or 'none'}; "
                  f"{summary['files']} files, all checksums match")
        else:
            print(f"{root}: INVALID session ({len(report.errors)} problem(s))")
    return 0 if report.ok else 1


def configure(p: argparse.ArgumentParser) -> None:
    ssub = p.add_subparsers(dest="session_command", metavar="SUBCOMMAND", required=True)
    v = ssub.add_parser("validate", help="check a session folder against the session format")
    v.add_argument("dir", metavar="DIR", help="session folder (holds session.json)")
    v.add_argument("--json", action="store_true", help="print the result as JSON")
    v.set_defaults(func=run_validate)
