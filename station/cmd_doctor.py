"""``station doctor``: what this machine has for capture, rendering and storage, with a fix per failure."""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from drivers.environment import SCANNER_PID, SCANNER_VID, matching_usb_devices, serial_ports, usb_backend_info
from pipeline.recon import compiled

PACKAGES = ("numpy", "scipy", "trimesh", "opencv-contrib-python-headless", "moderngl", "pyusb",
            "libusb-package", "pyserial", "jsonschema", "pyfqmr", "xatlas", "rich", "numba")
MIN_FREE_GB = 2.0


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    fix: str = ""


def _packages() -> Check:
    versions, missing = [], []
    for name in PACKAGES:
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            missing.append(name)
    detail = f"Python {platform.python_version()}; " + ", ".join(versions)
    if missing:
        return Check("packages", False, detail + f"; missing: {', '.join(missing)}",
                     "pip install -e . (from the project folder) to install the declared dependencies")
    ok = sys.version_info >= (3, 11)
    return Check("packages", ok, detail, "" if ok else "use Python 3.11 or newer")


def _libusb() -> Check:
    info = usb_backend_info()
    if info.library is None:
        return Check("libusb", False, "no libusb-1.0 library loads",
                     "pip install libusb-package, or apt-get install libusb-1.0-0")
    return Check("libusb", True, f"pyusb backend {info.backend} using {info.library}")


def _usb_devices() -> Check:
    found = matching_usb_devices()
    ident = f"{SCANNER_VID:04x}:{SCANNER_PID:04x}"
    if not found:
        return Check("scanner (USB)", True, f"no device {ident} attached (fine with --simulate)",
                     "")
    return Check("scanner (USB)", True, f"{len(found)} device(s) {ident}: " + "; ".join(found))


def _serial() -> Check:
    ports = serial_ports()
    return Check("serial ports", True, "; ".join(ports) if ports else "none (fine with --simulate)")


def _egl() -> Check:
    try:
        import moderngl

        settings: dict[str, Any] = {"backend": "egl"}  # moderngl's inferred **kwargs type is wrong for mypy
        ctx = moderngl.create_context(standalone=True, **settings)
        renderer = ctx.info.get("GL_RENDERER", "?")
        version = ctx.version_code
        ctx.release()
    except Exception as exc:  # moderngl raises plain Exception when EGL is absent
        return Check("headless OpenGL (EGL)", False, f"no EGL context: {exc}",
                     "apt-get install libegl1 libgl1-mesa-dri (Mesa EGL with llvmpipe)")
    if version < 330:
        return Check("headless OpenGL (EGL)", False, f"{renderer}, OpenGL {version} < 3.3",
                     "install a Mesa with OpenGL 3.3 core (apt-get install libgl1-mesa-dri)")
    return Check("headless OpenGL (EGL)", True, f"{renderer}, OpenGL {version}")


def _disk(sessions: Path) -> Check:
    probe = sessions
    while not probe.exists():
        probe = probe.parent
    free_gb = shutil.disk_usage(probe).free / 1e9
    detail = f"{free_gb:.1f} GB free at {sessions}"
    if free_gb < MIN_FREE_GB:
        return Check("disk", False, detail, f"free space or choose another --sessions folder (need {MIN_FREE_GB} GB)")
    return Check("disk", True, detail)


def _kernels() -> Check:
    served, jit = compiled.status()
    if not jit:
        return Check("reconstruction kernels", True, f"built ahead of time for this source ({len(served)} modules)")
    # numba's JIT runs the same kernels, only ≈ 0.5 s slower a reprocess: not a failure
    why = (f"{compiled.FORCE_JIT} is set" if compiled.jit_forced()
           else "not built for this source; python -m pipeline.recon.build_kernels makes station reprocess "
                "≈ 0.5 s faster")
    return Check("reconstruction kernels", True,
                 f"numba's JIT for {', '.join(n.rsplit('.', 1)[-1] for n in jit)} ({why})")


def run_checks(sessions: Path) -> list[Check]:
    return [_packages(), _libusb(), _usb_devices(), _serial(), _egl(), _kernels(), _disk(sessions)]


def run(args: argparse.Namespace) -> int:
    checks = run_checks(Path(args.sessions).expanduser())
    if args.json:
        print(json.dumps({"ok": all(c.ok for c in checks), "checks": [asdict(c) for c in checks]}, indent=2))
    else:
        for c in checks:
            print(f"[{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
            if not c.ok:
                print(f"       fix: {c.fix}")
        print("all checks passed" if all(c.ok for c in checks) else "some checks failed")
    return 0 if all(c.ok for c in checks) else 1


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sessions", default="~/facescan-sessions", help="where sessions are stored (for the disk check)")
    p.add_argument("--json", action="store_true", help="print the checks as JSON")
    p.set_defaults(func=run)
