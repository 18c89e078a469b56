"""``station simulate``: run the simulated scanner (TCP) and turntable (pty) until stopped,
or write a gallery of simulated frames with ``--preview DIR``."""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from station.errors import StationError


def _serve(args: argparse.Namespace) -> int:
    from station.sim_rig import start_rig

    try:
        rig = start_rig(seed=args.seed, transport="tcp", tcp_address=(args.host, args.port))
    except OSError as exc:
        raise StationError(f"cannot listen on {args.host}:{args.port} ({exc.strerror}); "
                           "choose another --port or stop the program using it") from exc
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with rig:
        print(f"scanner:   {rig.scanner_uri}   (VIVID-class, SCPI over TCP; subject seed {args.seed})")
        print(f"turntable: {rig.grbl.port}   (GRBL 1.1h, 115200 8N1)")
        print("example:   station capture --config FILE  with these two addresses; Ctrl-C stops", flush=True)
        stop.wait(args.duration)
    print("simulated devices stopped")
    return 0


def _preview(args: argparse.Namespace) -> int:
    from simulator.gallery import write_gallery

    if args.subjects < 1:
        raise StationError("--subjects must be at least 1")
    written = write_gallery(Path(args.preview), subjects=args.subjects)
    print(f"wrote {len(written)} PNGs for {args.subjects} subjects × 3 views to {args.preview}")
    return 0


def run(args: argparse.Namespace) -> int:
    return _preview(args) if args.preview else _serve(args)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="virtual subject (default 0)")
    p.add_argument("--host", default="127.0.0.1", help="address the scanner listens on")
    p.add_argument("--port", type=int, default=5025, help="scanner TCP port (SCPI convention 5025; 0 = any)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--preview", metavar="DIR", help="write colour-mapped range and RGB PNGs to DIR and exit")
    p.add_argument("--subjects", type=int, default=4, help="subjects in the --preview gallery")
    p.set_defaults(func=run)
