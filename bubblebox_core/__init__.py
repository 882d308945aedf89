"""bubblebox_core — what both sides and the box share (stdlib + numpy only).

errors (one root), atomic writes, the capture-session format, CLI plumbing, versioned-JSON reading, the
calibration-target spec parser, the one reprojection-RMS definition (residuals), and the project's one version string.
"""
__version__ = "0.1.0"

__all__ = ["__version__"]
