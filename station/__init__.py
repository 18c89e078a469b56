"""Station layer: guided capture, calibration and the ``station`` command."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("facescan-station")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"
