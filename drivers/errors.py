"""Typed driver errors. Every message says what is wrong and what a technician can do."""

from __future__ import annotations


class DeviceError(Exception):
    """Base of every error a driver raises."""


class DeviceNotFound(DeviceError):
    """No device matched the discovery filter (message names VID:PID and a udev hint)."""


class DevicePermissionDenied(DeviceError):
    """The device exists but this user may not open it (message gives the udev rule)."""


class DeviceTimeout(DeviceError):
    """The device did not answer within the call's timeout."""


class ProtocolError(DeviceError):
    """The device sent bytes that break the protocol (bad header, CRC, framing)."""


class DeviceReportedError(DeviceError):
    """The device executed the command and reported an error (text from its error queue)."""


class TurntableAlarm(DeviceError):
    """The turntable firmware is in an alarm state (message has GRBL's own text)."""


class ConnectionLost(DeviceError):
    """The link to the device went away (unplugged, port closed, socket reset)."""
