"""Shared pytest options: real hardware is used only when named on the command line."""

from __future__ import annotations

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
