"""Physically based face (paper Sec. 3–4): multi-layer skin, fitted skull, FACS muscles, dynamics."""
