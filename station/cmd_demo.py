"""``station demo``: the whole station on simulated devices, from capture to an animated face.

It starts the simulated scanner and turntable, runs a complete non-interactive guided
three-view session through the real drivers, reconstructs the textured face from the
stored session, builds the physically based face and animates the six basic expressions.
Everything lands in one folder:

    OUT/session/     the captured session (session format v1, with previews and ground truth)
    OUT/model/       reconstruction outputs (face.glb, face.obj, face.ply, report.md, ...)
    OUT/animation/   expression morph targets (face_animated.glb), renders and the dynamic sequence
    OUT/summary.json what was done and measured
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.anim.animate import animate_model
from pipeline.anim.facs import ALL_BASIC
from pipeline.recon.run import ReconConfig, reconstruct
from pipeline.session_format import read_session, write_atomic
from station.cmd_capture import run_capture
from station.config import StationConfig
from station.errors import StationError
from station.progress import OperatorUI


def _capture_figures(session_dir: Path) -> dict[str, Any]:
    s = read_session(session_dir)
    views = {v.name: {"id": v.id, "angle_deg": round(v.measured_angle_deg, 3),
                      "valid_fraction": v.quality.get("valid_fraction"),
                      "landmarks": len(v.landmarks)} for v in s.accepted_views()}
    retakes = [{"id": v.id, "reason": v.reason} for v in s.views if v.status != "accepted"]
    return {"session_id": s.session_id, "views": views, "retakes": retakes}


def run_demo(out: Path, *, seed: int = 0, time_scale: float = 1.0, expressions: Sequence[str] = ALL_BASIC,
             ui: OperatorUI | None = None) -> dict[str, Any]:
    """Run the demo into ``out`` (replaced if it holds an earlier demo) and return its summary."""
    ui = ui or OperatorUI(interactive=False)
    if out.exists():
        if not (out / "summary.json").exists() and any(out.iterdir()):
            raise StationError(f"{out} exists and is not an earlier demo folder; choose an empty or new --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    summary: dict[str, Any] = {"seed": seed, "times_s": {}}
    t0 = time.perf_counter()

    ui.say(f"1/3 capture: simulated VIVID-class scanner and GRBL turntable, subject seed {seed}")
    result = run_capture(StationConfig(), out / "session", simulate=True, ui=ui,
                         sim_options={"seed": seed, "time_scale": time_scale})
    if not result.complete:
        raise StationError(f"the demo capture did not finish (missing views: {', '.join(result.missing)})")
    summary["capture"] = _capture_figures(out / "session")
    summary["times_s"]["capture"] = round(time.perf_counter() - t0, 2)

    ui.say("2/3 reconstruction: register, merge, fill holes, reduce and texture the three views")
    t1 = time.perf_counter()
    with ui.step("reconstructing the face model"):
        recon = reconstruct(read_session(out / "session"), out / "model", ReconConfig())
    summary["reconstruction"] = {"vertices": len(recon.model.vertices), "triangles": len(recon.model.faces),
                                 "figures": recon.report["figures"], "stage_times_s": recon.report["times_s"]}
    summary["times_s"]["reconstruction"] = round(time.perf_counter() - t1, 2)

    ui.say("3/3 animation: skin, skull and muscles; six basic expressions")
    t2 = time.perf_counter()
    with ui.step("simulating the expressions"):
        anim = animate_model(out / "model", out / "animation", expressions=expressions)
    summary["animation"] = anim
    summary["times_s"]["animation"] = round(time.perf_counter() - t2, 2)
    summary["times_s"]["total"] = round(time.perf_counter() - t0, 2)
    write_atomic(out / "summary.json", json.dumps(summary, indent=2, default=str).encode("utf-8"))
    return summary


def _print_summary(out: Path, s: dict[str, Any]) -> None:
    cap, rec, t = s["capture"], s["reconstruction"], s["times_s"]
    views = ", ".join(f"{n} {v['angle_deg']:+.1f}°" for n, v in cap["views"].items())
    print(f"\nDemo finished in {t['total']:.1f} s — everything is in {out}/")
    print(f"  capture        {t['capture']:6.1f} s  session {cap['session_id']}: {views}; "
          f"{len(cap['retakes'])} retake(s)")
    print(f"  reconstruction {t['reconstruction']:6.1f} s  {rec['vertices']} vertices, {rec['triangles']} triangles "
          f"→ model/face.glb, model/report.md")
    print(f"  animation      {t['animation']:6.1f} s  {', '.join(s['animation'].get('expressions', []))} "
          f"→ animation/")


def run(args: argparse.Namespace) -> int:
    if args.time_scale <= 0:
        raise StationError("--time-scale must be positive")
    out = Path(args.out)
    summary = run_demo(out, seed=args.seed, time_scale=args.time_scale)
    _print_summary(out, summary)
    return 0


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-out", metavar="DIR", help="output folder (default demo-out)")
    p.add_argument("--seed", type=int, default=0, help="virtual subject (default 0)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="run the simulated devices this many times faster than real time (default 1)")
    p.set_defaults(func=run)
