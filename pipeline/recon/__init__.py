"""Reconstruction: a session's range views → one registered, merged, hole-free, reduced, textured face.

Entry point: :func:`pipeline.recon.run.reconstruct`. Stages live in their own modules, each a pure
function of its inputs and a frozen dataclass config (docs/reconstruction.md).
"""
