"""Errors raised by the station layer for operator-facing failures."""

from __future__ import annotations


class StationError(Exception):
    """A station command failed in a way the operator can act on."""
