"""Errors of the animation stage."""

from __future__ import annotations

from pipeline.errors import PipelineError


class AnimationError(PipelineError):
    """The face cannot be animated as asked (bad model, landmarks, expression or timeline)."""
