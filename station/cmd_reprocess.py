"""``station reprocess SESSION_DIR --out DIR [--config FILE]``: rebuild the face model of a stored session.

Stage outputs are cached in ``DIR/.cache`` by the content hash of their inputs and parameters,
so a second run with one parameter changed recomputes only the stages that depend on it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.recon.run import ReconConfig, load_config, reconstruct
from pipeline.session_format import read_session


def run_reprocess(args: argparse.Namespace) -> int:
    cfg = load_config(Path(args.config)) if args.config else ReconConfig()
    session = read_session(Path(args.session_dir), verify=True)
    result = reconstruct(session, Path(args.out), cfg, use_cache=not args.no_cache)
    rep = result.report
    if args.json:
        print(json.dumps({"out": str(result.out_dir), "times_s": rep["times_s"],
                          "vertices": len(result.model.vertices),
                          "cached": [p["stage"] for p in rep["provenance"] if p["cached"]]}, indent=2))
    else:
        fig = rep["figures"]
        cached = [p["stage"] for p in rep["provenance"] if p["cached"]]
        print(f"{result.out_dir}: face model of session {rep['session']['id']} — "
              f"{len(result.model.vertices)} vertices, {len(result.model.faces)} triangles, "
              f"{fig['edit']['holes_filled']} holes filled, total {rep['times_s']['total']:.2f} s"
              + (f" ({len(cached)} stages from cache)" if cached else ""))
        print("  files: face.glb, face.obj (+ .mtl, face_texture.png), face.ply, landmarks.json, report.md")
    return 0


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("session_dir", metavar="SESSION_DIR", help="session folder (holds session.json)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; outputs replaced)")
    p.add_argument("--config", metavar="FILE", help="JSON file of per-stage parameters (docs/reconstruction.md)")
    p.add_argument("--no-cache", action="store_true", help="recompute every stage")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    # its files are written and moved into place, its GL contexts released, before it returns
    p.set_defaults(func=run_reprocess, exit_at_once=True)
