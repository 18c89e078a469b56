"""The station configuration file (JSON): devices, calibration, view plan, scan settings, gates.

Every value has a default, so ``{}`` is a valid configuration for the simulator. Loading
checks every field and names the one that is wrong (``views[1].angle_deg must be ...``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from drivers.scanner_protocol import DEFAULT_SETTINGS, SETTING_LIMITS
from station.errors import StationError
from station.quality import GateThresholds


class ConfigError(StationError):
    """The configuration file has a wrong or missing value (the message names the field)."""


@dataclass(frozen=True)
class ViewPlan:
    """One planned view: a name and the turntable angle in degrees (docs/frames.md)."""

    name: str
    angle_deg: float


DEFAULT_VIEWS: tuple[ViewPlan, ...] = (ViewPlan("right45", 45.0), ViewPlan("front", 0.0), ViewPlan("left45", -45.0))

def default_scan_settings() -> dict[str, float]:
    """The scanner's power-up settings; their keys and limits are the device's own (docs/scanner-protocol.md)."""
    return dict(DEFAULT_SETTINGS)


@dataclass(frozen=True)
class StationConfig:
    """Everything a capture session needs to know about the station."""

    scanner_uri: str = "usb://1209:FACE"
    scanner_timeout_s: float = 10.0
    turntable_port: str = "/dev/ttyACM0"
    turntable_feed_deg_min: float = 3600.0
    turntable_tolerance_deg: float = 0.05
    settle_s: float = 0.2                     # wait after the table reports the target, before scanning
    home_on_start: bool = False               # $H homing cycle (needs a switch) instead of zeroing here
    calibration_file: str | None = None
    views: tuple[ViewPlan, ...] = DEFAULT_VIEWS
    scan_settings: dict[str, float] = field(default_factory=default_scan_settings)
    gates: GateThresholds = field(default_factory=GateThresholds)
    max_retakes: int = 2
    motion_rescan: bool = True                # a quick second scan per view for the motion gate
    subject_id: str = "subject"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["views"] = [{"name": v.name, "angle_deg": v.angle_deg} for v in self.views]
        d["gates"] = self.gates.to_dict()
        return d

    def with_views(self, names: list[str]) -> StationConfig:
        """The same plan restricted to ``names`` (in the plan's order); unknown names are an error."""
        known = {v.name for v in self.views}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ConfigError(f"--views: unknown view {unknown[0]!r}; the plan has {', '.join(sorted(known))}")
        return replace(self, views=tuple(v for v in self.views if v.name in names))


def _num(where: str, v: Any, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where} must be a number, got {v!r}")
    x = float(v)
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ConfigError(f"{where} must be between {lo:g} and {hi:g}, got {x:g}")
    return x


def _str(where: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where} must be a non-empty string, got {v!r}")
    return v


def _views(where: str, v: Any) -> tuple[ViewPlan, ...]:
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where} must be a non-empty list of {{\"name\", \"angle_deg\"}} objects")
    out: list[ViewPlan] = []
    for i, item in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(f"{w} must be an object with name and angle_deg")
        extra = set(item) - {"name", "angle_deg"}
        if extra:
            raise ConfigError(f"{w}: unknown field {sorted(extra)[0]!r}")
        name = _str(f"{w}.name", item.get("name"))
        if not name.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"{w}.name {name!r} may use only letters, digits, '-' and '_'")
        if "angle_deg" not in item:
            raise ConfigError(f"{w}.angle_deg is missing")
        out.append(ViewPlan(name, _num(f"{w}.angle_deg", item["angle_deg"], -180.0, 180.0)))
    names = [p.name for p in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup:
        raise ConfigError(f"{where}: view name {dup!r} is used twice")
    return tuple(out)


def _settings(where: str, v: Any) -> dict[str, float]:
    if not isinstance(v, dict):
        raise ConfigError(f"{where} must be an object")
    out = default_scan_settings()
    for k, x in v.items():
        if k not in SETTING_LIMITS:
            raise ConfigError(f"{where}: unknown setting {k!r} (known: {', '.join(SETTING_LIMITS)})")
        lo, hi = SETTING_LIMITS[k]
        out[k] = _num(f"{where}.{k}", x, lo, hi)
    return out


def _gates(where: str, v: Any) -> GateThresholds:
    if not isinstance(v, dict):
        raise ConfigError(f"{where} must be an object")
    known = {f.name for f in fields(GateThresholds)}
    vals: dict[str, float] = {}
    for k, x in v.items():
        if k not in known:
            raise ConfigError(f"{where}: unknown gate threshold {k!r} (known: {', '.join(sorted(known))})")
        vals[k] = _num(f"{where}.{k}", x, 0.0)
    g = GateThresholds(**vals)
    if g.standoff_min_mm >= g.standoff_max_mm:
        raise ConfigError(f"{where}: standoff_min_mm must be below standoff_max_mm")
    return g


def config_from_dict(d: Mapping[str, Any], where: str = "config") -> StationConfig:
    """Validate a parsed configuration; raises ConfigError naming the first bad field."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: the file must hold a JSON object")
    known = {f.name for f in fields(StationConfig)}
    for k in d:
        if k not in known:
            raise ConfigError(f"{where}: unknown field {k!r} (known: {', '.join(sorted(known))})")
    kw: dict[str, Any] = {}
    for k, v in d.items():
        w = f"{where}: {k}"
        if k in ("scanner_uri", "turntable_port", "subject_id"):
            kw[k] = _str(w, v)
        elif k == "calibration_file":
            kw[k] = None if v is None else _str(w, v)
        elif k == "scanner_timeout_s":
            kw[k] = _num(w, v, 0.1, 600.0)
        elif k == "turntable_feed_deg_min":
            kw[k] = _num(w, v, 1.0, 100000.0)
        elif k == "turntable_tolerance_deg":
            kw[k] = _num(w, v, 0.001, 5.0)
        elif k == "settle_s":
            kw[k] = _num(w, v, 0.0, 60.0)
        elif k in ("home_on_start", "motion_rescan"):
            if not isinstance(v, bool):
                raise ConfigError(f"{w} must be true or false, got {v!r}")
            kw[k] = v
        elif k == "views":
            kw[k] = _views(w, v)
        elif k == "scan_settings":
            kw[k] = _settings(w, v)
        elif k == "gates":
            kw[k] = _gates(w, v)
        elif k == "max_retakes":
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 20:
                raise ConfigError(f"{w} must be a whole number from 0 to 20, got {v!r}")
            kw[k] = v
    return StationConfig(**kw)


def load_config(path: Path | str) -> StationConfig:
    """Read and validate a station configuration file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: configuration file not found") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc
    cfg = config_from_dict(data, where=str(p.name))
    if cfg.calibration_file is not None and not Path(cfg.calibration_file).is_absolute():
        cfg = replace(cfg, calibration_file=str((p.parent / cfg.calibration_file).resolve()))
    return cfg
