"""Shared pytest options: real hardware is used only when named on the command line."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware-scanner", default=None, metavar="URI",
                     help="run the scanner contract tests also against this device (usb://VID:PID[/SERIAL] or tcp://HOST:PORT)")
    parser.addoption("--hardware-turntable", default=None, metavar="PORT",
                     help="run the turntable contract tests also against this serial port or pyserial URL")


@pytest.fixture
def hardware_scanner(request: pytest.FixtureRequest) -> str:
    uri = request.config.getoption("--hardware-scanner")
    if not uri:
        pytest.skip("no --hardware-scanner given")
    return str(uri)


@pytest.fixture
def hardware_turntable(request: pytest.FixtureRequest) -> str:
    port = request.config.getoption("--hardware-turntable")
    if not port:
        pytest.skip("no --hardware-turntable given")
    return str(port)


@pytest.fixture(scope="module")
def sim_head_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Build each virtual head once per test run (capture subprocesses inherit the variable)."""
    from station.sim_rig import CACHE_ENV

    old = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.getbasetemp() / "sim-cache")
    yield
    if old is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = old
