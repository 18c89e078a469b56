"""The import rules of docs/architecture.md, checked on the source of every package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "pipeline", "simulator", "station")
# Wire codecs the emulators share with the drivers; everything else in drivers is off limits to simulator.
SIMULATOR_MAY_USE = {"drivers.usbtmc", "drivers.scanner_protocol", "drivers.scpi", "drivers.grbl"}
FORBIDDEN = {
    "drivers": {"pipeline", "simulator", "station"},
    "pipeline": {"drivers", "simulator", "station", "usb", "serial"},
    "simulator": {"station"},
    "station": {"usb", "serial"},
}


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_package_respects_layers(package: str) -> None:
    problems = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in imports_of(path):
            top = name.split(".")[0]
            if top in FORBIDDEN[package]:
                problems.append(f"{path.relative_to(ROOT)} imports {name}")
            if package == "simulator" and top == "drivers":
                module = ".".join(name.split(".")[:2])
                if module not in SIMULATOR_MAY_USE and name not in SIMULATOR_MAY_USE:
                    problems.append(f"{path.relative_to(ROOT)} imports {name} (only wire codecs are shared)")
    assert not problems, "\n".join(problems)
