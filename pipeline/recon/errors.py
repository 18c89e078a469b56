"""Typed errors of the reconstruction stages; every message names the view and the problem."""

from __future__ import annotations

from pipeline.errors import PipelineError


class ReconstructionError(PipelineError):
    """Base of reconstruction failures caused by the input session."""


class ViewDataError(ReconstructionError):
    """A view is missing, unreadable or has no usable range data."""


class LandmarkError(ReconstructionError):
    """Landmarks are too few, outside the image, on missing range data or degenerate (collinear)."""


class RegistrationError(ReconstructionError):
    """Views do not overlap, or registration did not converge."""
