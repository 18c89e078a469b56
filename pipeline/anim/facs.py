"""FACS action units as muscle activations, the basic expressions (Ekman & Friesen 1978), JSON input.

An expression is a mapping AU number -> intensity 0..1; muscle activation = min(1, Σ intensity · weight).
AU26/27 (jaw drop, mouth stretch) drive the jaw hinge, not a muscle. AUs whose muscle is not in the
23-muscle set (AU5 levator palpebrae, AU16 depressor labii inferioris) are listed with no muscles.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from pipeline.anim.errors import AnimationError
from pipeline.anim.muscles import MUSCLE_INDEX, MUSCLE_NAMES

F64 = NDArray[np.float64]


def _both(base: str, w: float = 1.0) -> dict[str, float]:
    return {f"{base}_right": w, f"{base}_left": w}


AU_MUSCLES: dict[int, dict[str, float]] = {
    1: _both("frontalis_inner"),
    2: _both("frontalis_outer"),
    4: _both("corrugator_supercilii"),
    5: {},                                   # upper lid raiser: levator palpebrae, not modelled
    6: {"orbicularis_oculi_right": 1.0, "orbicularis_oculi_left": 1.0},
    7: {"orbicularis_oculi_right": 0.5, "orbicularis_oculi_left": 0.5},
    9: _both("levator_labii_superioris_alaeque_nasi"),
    10: _both("levator_labii_superioris"),
    11: _both("zygomaticus_minor"),
    12: _both("zygomaticus_major"),
    15: _both("depressor_anguli_oris"),
    16: {},                                  # lower lip depressor: not modelled
    17: _both("mentalis"),
    20: _both("risorius"),
    23: {"orbicularis_oris": 1.0},
    24: {"orbicularis_oris": 0.7},
    26: {},                                  # jaw drop: jaw hinge
    27: {},                                  # mouth stretch: jaw hinge, fully open
}
AU_JAW: dict[int, float] = {26: 0.5, 27: 1.0}

# Prototypes after Ekman & Friesen (FACS 1978; EMFACS), intensities 0..1.
BASIC_EXPRESSIONS: dict[str, dict[int, float]] = {
    "neutral": {},
    "happiness": {6: 0.8, 12: 1.0},
    "sadness": {1: 0.8, 4: 0.6, 15: 1.0},
    "surprise": {1: 1.0, 2: 1.0, 5: 1.0, 26: 0.8},
    "fear": {1: 1.0, 2: 0.6, 4: 0.6, 5: 1.0, 7: 0.5, 20: 1.0, 26: 0.5},
    "anger": {4: 1.0, 5: 0.5, 7: 1.0, 23: 1.0},
    "disgust": {9: 1.0, 15: 0.6, 16: 0.5, 17: 0.5},
}
ALL_BASIC: tuple[str, ...] = tuple(k for k in BASIC_EXPRESSIONS if k != "neutral")


def controls_from_aus(aus: Mapping[int, float]) -> tuple[F64, float]:
    """Muscle activations (23,) and jaw opening 0..1 for AU intensities."""
    act = np.zeros(len(MUSCLE_NAMES))
    jaw = 0.0
    for au, val in aus.items():
        if au not in AU_MUSCLES:
            raise AnimationError(f"AU{au} is not supported; use one of {sorted(AU_MUSCLES)}")
        v = float(val)
        if not 0.0 <= v <= 1.0:
            raise AnimationError(f"AU{au} intensity {v} is outside 0..1")
        for m, w in AU_MUSCLES[au].items():
            act[MUSCLE_INDEX[m]] += v * w
        jaw = max(jaw, v * AU_JAW.get(au, 0.0))
    return np.minimum(act, 1.0), jaw


def _num(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise AnimationError(f"{where}: must be a number, got {value!r}")
    try:
        return float(value)
    except ValueError as exc:
        raise AnimationError(f"{where}: must be a number, got {value!r}") from exc


def parse_controls(spec: Mapping[str, object], where: str) -> tuple[F64, float]:
    """Controls from a JSON object with optional "aus" {"12": 0.8} and "muscles" {name: 0.5}, "jaw"."""
    if not isinstance(spec, Mapping):
        raise AnimationError(f"{where}: must be an object with \"aus\" and/or \"muscles\"")
    unknown = set(spec) - {"aus", "muscles", "jaw", "time_s", "name"}
    if unknown:
        raise AnimationError(f"{where}: unknown keys {sorted(unknown)}; use aus, muscles, jaw")
    aus_raw = spec.get("aus", {})
    if not isinstance(aus_raw, Mapping):
        raise AnimationError(f"{where}.aus: must map AU numbers to 0..1")
    try:
        aus = {int(str(k).upper().removeprefix("AU")): _num(v, f"{where}.aus.{k}") for k, v in aus_raw.items()}
    except (TypeError, ValueError) as exc:
        raise AnimationError(f"{where}.aus: AU keys must be numbers like \"12\" or \"AU12\" ({exc})") from exc
    try:
        act, jaw = controls_from_aus(aus)
    except AnimationError as exc:
        raise AnimationError(f"{where}: {exc}") from exc
    mus = spec.get("muscles", {})
    if not isinstance(mus, Mapping):
        raise AnimationError(f"{where}.muscles: must map muscle names to 0..1")
    for name, val in mus.items():
        if name not in MUSCLE_INDEX:
            raise AnimationError(f"{where}.muscles: unknown muscle {name!r}; names: {', '.join(MUSCLE_NAMES)}")
        v = _num(val, f"{where}.muscles.{name}")
        if not 0.0 <= v <= 1.0:
            raise AnimationError(f"{where}.muscles.{name}: {v} is outside 0..1")
        act[MUSCLE_INDEX[name]] = v
    if "jaw" in spec:
        j = _num(spec["jaw"], f"{where}.jaw")
        if not 0.0 <= j <= 1.0:
            raise AnimationError(f"{where}.jaw: {j} is outside 0..1")
        jaw = j
    return act, jaw


def parse_timeline(doc: object) -> list[tuple[float, F64, float]]:
    """Keyframes (time s, activations, jaw) from {"keyframes": [{"time_s": 0, "aus": {...}}, ...]}."""
    if not isinstance(doc, Mapping) or not isinstance(doc.get("keyframes"), list) or not doc["keyframes"]:
        raise AnimationError("timeline: must be an object with a non-empty \"keyframes\" list")
    out = []
    last = -np.inf
    for i, kf in enumerate(doc["keyframes"]):
        where = f"timeline.keyframes[{i}]"
        if not isinstance(kf, Mapping) or "time_s" not in kf:
            raise AnimationError(f"{where}: needs \"time_s\" (seconds)")
        t = _num(kf["time_s"], f"{where}.time_s")
        if not np.isfinite(t) or t < 0 or t <= last:
            raise AnimationError(f"{where}.time_s: {t} must be ≥ 0 and increase along the list")
        last = t
        act, jaw = parse_controls(kf, where)
        out.append((t, act, jaw))
    return out


def controls_at(keys: list[tuple[float, F64, float]], t: float) -> tuple[F64, float]:
    """Linear interpolation of keyframed controls at time ``t`` (held outside the keyframe range)."""
    times = np.array([k[0] for k in keys])
    if t <= times[0]:
        return keys[0][1].copy(), keys[0][2]
    if t >= times[-1]:
        return keys[-1][1].copy(), keys[-1][2]
    i = int(np.searchsorted(times, t)) - 1
    w = (t - times[i]) / (times[i + 1] - times[i])
    return (1 - w) * keys[i][1] + w * keys[i + 1][1], (1 - w) * keys[i][2] + w * keys[i + 1][2]
