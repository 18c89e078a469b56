"""Content-addressed cache of stage outputs: OUT/.cache/<stage>-<key>.npz.

A stage's key hashes its name, a format version, the code's hash, its parameters and the keys
(content hashes) of its inputs, so changing one parameter recomputes only the stages downstream of it. Outputs are
dataclasses of numpy arrays, numbers, strings, lists and dicts, stored without pickle: arrays go to
npz members, the structure to a JSON member.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")
CACHE_VERSION = 1


def _code_hash() -> str:
    """Hash of the reconstruction code and the shared modules it uses: a changed algorithm must not
    reuse outputs cached by the old one."""
    here = Path(__file__).resolve().parent
    files = sorted(here.glob("*.py")) + [here.parent / "geometry.py", here.parent / "render.py"]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


CODE_HASH = _code_hash()


def hash_array(a: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(str((a.dtype.str, a.shape)).encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items())}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__array__": hash_array(obj)}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def stage_key(stage: str, params: Any, inputs: dict[str, str]) -> str:
    """Content hash of a stage run: name, cache version, parameters, input hashes."""
    doc = {"stage": stage, "version": CACHE_VERSION, "code": CODE_HASH, "params": _jsonable(params),
           "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _encode(obj: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(obj, np.ndarray):
        name = f"a{len(arrays)}"
        arrays[name] = obj
        return {"__nd__": name}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        return {"__dc__": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: _encode(getattr(obj, f.name), arrays) for f in dataclasses.fields(obj)}}
    if isinstance(obj, dict):
        return {"__dict__": [[_encode(k, arrays), _encode(v, arrays)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, arrays) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _decode(doc: Any, arrays: Any) -> Any:
    if isinstance(doc, dict):
        if "__nd__" in doc:
            return arrays[doc["__nd__"]]
        if "__dc__" in doc:
            mod, name = doc["__dc__"].split(":")
            if not mod.startswith("pipeline."):
                raise ValueError(f"cache entry names a class outside pipeline: {mod}")
            cls = getattr(importlib.import_module(mod), name)
            return cls(**{k: _decode(v, arrays) for k, v in doc["fields"].items()})
        if "__dict__" in doc:
            return {_decode(k, arrays): _decode(v, arrays) for k, v in doc["__dict__"]}
        if "__tuple__" in doc:
            return tuple(_decode(v, arrays) for v in doc["__tuple__"])
    if isinstance(doc, list):
        return [_decode(v, arrays) for v in doc]
    return doc


def save(path: Path, obj: Any) -> None:
    arrays: dict[str, np.ndarray] = {}
    doc = _encode(obj, arrays)
    buf = io.BytesIO()
    arrays["__doc__"] = np.frombuffer(json.dumps(doc).encode(), dtype=np.uint8)
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getvalue())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load(path: Path) -> Any:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    doc = json.loads(arrays.pop("__doc__").tobytes().decode())
    return _decode(doc, arrays)


class StageCache:
    """Runs stages through the cache and records provenance (stage, params, input hashes, hit/miss)."""

    def __init__(self, root: Path | None) -> None:
        self.root = root
        self.provenance: list[dict[str, Any]] = []

    def run(self, stage: str, params: Any, inputs: dict[str, str], compute: Callable[[], T]) -> tuple[T, str, bool]:
        """Return (output, key, hit). ``inputs`` maps input names to content hashes (or upstream keys)."""
        key = stage_key(stage, params, inputs)
        path = self.root / f"{stage}-{key}.npz" if self.root is not None else None
        hit = False
        out: Any = None
        if path is not None and path.is_file():
            try:
                out, hit = load(path), True
            except (OSError, ValueError, KeyError, TypeError):
                path.unlink(missing_ok=True)  # a damaged entry is recomputed
        if not hit:
            out = compute()
            if path is not None:
                save(path, out)
        self.provenance.append({"stage": stage, "key": key, "params": _jsonable(params),
                                "inputs": inputs, "cached": hit})
        return out, key, hit
