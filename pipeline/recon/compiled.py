"""The reconstruction's compiled kernels: built ahead of time where they can be, else numba's JIT.

A kernel module makes ``kernels = Kernels(__name__, __file__)`` and decorates with
``@kernels.export(signature)`` each kernel that Python code calls (numba's signature string, e.g.
``"float64[::1](float64[:, ::1])"``), and with ``@kernels.helper()`` those that only kernels call.

``python -m pipeline.recon.build_kernels`` (run by ``.ci/setup``) compiles every export of the
modules in `KERNEL_MODULES` ahead of time (``numba.pycc``, for this machine's CPU) into one extension
module beside this file, with a manifest of each module's source SHA-256. A module whose source is
the one built takes its exports from the extension and numba is never imported: that saves a
``station reprocess`` its import, start-up and kernel cache loads (a median 0.45 s a run over 28
subjects, tests/benchmarks/bench_reprocess_command.py).
Otherwise — no extension, a module edited since the build, or ``FACE_RECON_JIT=1`` in the
environment — the module's kernels are numba JIT functions, compiled on first call and cached on
disk, as before.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
from collections.abc import Callable
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

import numpy as np

KERNEL_MODULES = ("pipeline.recon.edit", "pipeline.recon.merge", "pipeline.recon.metrics",
                  "pipeline.recon.powell", "pipeline.recon.register")
EXTENSION = "_recon_kernels"
MANIFEST = Path(__file__).with_name(f"{EXTENSION}.json")
FORCE_JIT = "FACE_RECON_JIT"

Fn = TypeVar("Fn", bound=Callable[..., Any])


def source_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def symbol(module: str, name: str) -> str:
    """The extension's name for kernel ``name`` of ``module``."""
    return f"{module.rsplit('.', 1)[-1]}__{name}"


def jit_forced() -> bool:
    """``FACE_RECON_JIT`` is set (to anything but 0): every module's kernels under numba's JIT."""
    return os.environ.get(FORCE_JIT, "") not in ("", "0")


@cache
def _extension() -> tuple[ModuleType, dict[str, str]] | None:
    """The built extension and its manifest's source hashes, or None (absent, unreadable, or JIT forced)."""
    if jit_forced():
        return None
    try:
        sources = json.loads(MANIFEST.read_text())["sources"]
        ext = importlib.import_module(f"{__package__}.{EXTENSION}")
    except (OSError, ValueError, KeyError, TypeError, ImportError):
        return None
    return ext, sources


_DTYPES = {"float64": np.dtype(np.float64), "int64": np.dtype(np.int64), "boolean": np.dtype(np.bool_)}
_SCALARS: dict[str, Callable[[Any], Any]] = {"float64": float, "int64": int, "boolean": bool}


def _split_top(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and parentheses."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    return [*parts, text[start:].strip()] if text.strip() else parts


def argument_converters(signature: str) -> list[Callable[[Any], Any]]:
    """Per argument of a numba signature string, a function giving exactly that type: an array
    C-contiguous of its dtype (a copy only if needed; wrong dimensions are an error) or a scalar."""
    depth = 0
    for i in range(len(signature) - 1, -1, -1):  # the argument list is the last top-level (...)
        depth += {")": 1, "(": -1}.get(signature[i], 0)
        if depth == 0:
            break
    convs: list[Callable[[Any], Any]] = []
    for arg in _split_top(signature[i + 1:-1]):
        if "[" not in arg:
            convs.append(_SCALARS[arg])
            continue
        dtype, ndim = _DTYPES[arg[:arg.index("[")]], arg.count(",") + 1

        def array(a: Any, dtype: np.dtype[Any] = dtype, ndim: int = ndim) -> Any:
            out = np.ascontiguousarray(a, dtype=dtype)
            if out.ndim != ndim:
                raise ValueError(f"kernel argument of {out.ndim} dimensions where {ndim} are expected")
            return out
        convs.append(array)
    return convs


def _guarded(aot: Callable[..., Any], signature: str) -> Callable[..., Any]:
    """An ahead-of-time kernel behind its argument types: it does not check them itself (another
    dtype crashes it, another layout reads the wrong memory)."""
    convs = argument_converters(signature)

    def call(*args: Any) -> Any:
        return aot(*[c(a) for c, a in zip(convs, args, strict=True)])
    call.__name__ = call.__qualname__ = aot.__name__
    return call


def _built_for(module: str, file: str | None) -> ModuleType | None:
    """The extension, if it was built from this very source of ``module``."""
    built = _extension()
    if built is None or file is None or built[1].get(module) != source_sha256(file):
        return None
    return built[0]


def status() -> tuple[list[str], list[str]]:
    """(modules whose kernels the extension serves, modules left to numba's JIT), without importing them."""
    served: list[str] = []
    jit: list[str] = []
    for name in KERNEL_MODULES:
        spec = importlib.util.find_spec(name)
        (served if _built_for(name, spec.origin if spec else None) else jit).append(name)
    return served, jit


def _jit(fn: Fn, **options: Any) -> Fn:
    from numba import njit  # only here: the built path never imports numba

    return njit(cache=True, nogil=True, **options)(fn)


class Kernels:
    """One module's kernels: from the extension when it was built from this very source, else JIT."""

    def __init__(self, module: str, file: str) -> None:
        self.module = module
        self.exports: dict[str, tuple[str, Callable[..., Any]]] = {}  # name → (signature, Python function)
        self._ext = _built_for(module, file)

    @property
    def ahead_of_time(self) -> bool:
        return self._ext is not None

    def export(self, signature: str) -> Callable[[Fn], Fn]:
        """A kernel that Python calls, with its argument and result types."""
        def decorate(fn: Fn) -> Fn:
            self.exports[fn.__name__] = (signature, fn)
            if self._ext is not None:
                return _guarded(getattr(self._ext, symbol(self.module, fn.__name__)), signature)  # type: ignore[return-value]
            return _jit(fn)
        return decorate

    def helper(self, **options: Any) -> Callable[[Fn], Fn]:
        """A kernel only other kernels call (compiled into them; plain Python when built ahead of time)."""
        def decorate(fn: Fn) -> Fn:
            return fn if self._ext is not None else _jit(fn, **options)
        return decorate
