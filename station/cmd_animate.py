"""``station animate MODEL (--expression NAME | --timeline FILE) --out DIR``: animate a face model.

MODEL is a reconstruction output folder (face.obj, face.mtl, face_texture.png, landmarks.json).
The physics runs on a simulation mesh decimated to --sim-elements triangles; the full-resolution
textured mesh follows it through an embedding.
Writes face_animated.glb, expression_<name>.png (front | 60°), dynamics.png (APNG) and animation.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.anim.animate import SIM_ELEMENTS, animate_model
from pipeline.anim.facs import ALL_BASIC, BASIC_EXPRESSIONS


def run(args: argparse.Namespace) -> int:
    if args.expression == "all":
        expressions: tuple[str, ...] = ALL_BASIC
    elif args.expression:
        expressions = (args.expression,)
    else:
        expressions = ()
    summary = animate_model(Path(args.model), Path(args.out), expressions, timeline=args.timeline,
                            render=not args.no_render, sim_elements=args.sim_elements or None)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for name, e in summary["expressions"].items():
            eq = "equilibrium" if e["at_equilibrium"] else "NOT at equilibrium"
            print(f"{name}: {e['steps']} steps ({eq}), max displacement {e['max_displacement_mm']} mm")
        if "timeline" in summary:
            t = summary["timeline"]
            print(f"timeline: {t['frames']} frames over {t['duration_s']:.2f} s")
        m = summary["simulation_mesh"]
        print(f"physics on {m['triangles']} tissue elements, {summary['render_mesh']['vertices']} render vertices "
              f"embedded (largest offset {summary['embedding']['max_offset_mm']} mm)")
        print(f"wrote {', '.join(summary['files'])} and animation.json to {args.out}")
    return 0


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__
    p.add_argument("model", metavar="MODEL", help="reconstruction output folder")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--expression", choices=[*BASIC_EXPRESSIONS, "all"], help="basic expression, or all six")
    g.add_argument("--timeline", metavar="FILE",
                   help="JSON timeline: {\"keyframes\": [{\"time_s\": 0, \"aus\": {...}}]}")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--sim-elements", type=int, default=SIM_ELEMENTS, metavar="N",
                   help=f"triangles of the simulation mesh (default {SIM_ELEMENTS}, the paper's size; "
                        "0 = simulate the full mesh)")
    p.add_argument("--no-render", action="store_true", help="skip the PNG/APNG renders")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)
