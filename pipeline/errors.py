"""Errors raised by pipeline stages and the session format. Messages name the view and the problem."""

from __future__ import annotations


class PipelineError(Exception):
    """Base of every error the pipeline raises for bad input or a failed stage."""


class SessionFormatError(PipelineError):
    """A session directory or manifest breaks the session format (docs/session-format.md)."""
