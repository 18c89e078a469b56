"""Build the reconstruction's kernels ahead of time (see `pipeline.recon.compiled`).

Run: ``python -m pipeline.recon.build_kernels``. Writes the extension module and its manifest
beside ``compiled.py``; the manifest is written last, so an interrupted build leaves the JIT path.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path

from pipeline.recon import compiled


def build() -> Path:
    """Compile every export of `compiled.KERNEL_MODULES`; returns the extension's path."""
    os.environ[compiled.FORCE_JIT] = "1"  # the modules' kernels as numba functions, whatever is built
    compiled.MANIFEST.unlink(missing_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending-deprecation notice
        from numba.pycc import CC
    cc = CC(compiled.EXTENSION)
    cc.target_cpu = "host"  # as the JIT compiles: this machine's instruction set
    sources: dict[str, str] = {}
    for name in compiled.KERNEL_MODULES:
        mod = importlib.import_module(name)
        kernels: compiled.Kernels = mod.kernels
        if kernels.ahead_of_time:  # imported before the JIT was forced: its helpers are plain Python
            raise RuntimeError(f"{name} was imported before the build; run python -m pipeline.recon.build_kernels")
        for fname, (signature, fn) in kernels.exports.items():
            cc.export(compiled.symbol(name, fname), signature)(fn)
        assert mod.__file__ is not None
        sources[name] = compiled.source_sha256(mod.__file__)
    out_dir = compiled.MANIFEST.parent
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        cc.output_dir = tmp
        cc.compile()
        built = next(Path(tmp).glob(f"{compiled.EXTENSION}.*"))
        target = out_dir / built.name
        os.replace(built, target)
    import numba
    compiled.MANIFEST.write_text(json.dumps({"numba": numba.__version__, "sources": sources}, indent=1) + "\n")
    return target


if __name__ == "__main__":
    try:
        path = build()
    except Exception as exc:  # a failed build leaves the JIT path working; say why and exit non-zero
        print(f"build_kernels: the kernels could not be built ahead of time: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        sys.exit(1)
    print(f"build_kernels: {path}")
