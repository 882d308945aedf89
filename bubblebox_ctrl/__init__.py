"""bubblebox_ctrl — the hardware side of bubblebox: trigger/LED box client, GigE cameras, capture sessions.

Knows nothing about geometry and never imports `bubblebox_cal`; what both sides share is in `bubblebox_core`.
"""
from bubblebox_core import __version__

__all__ = ["__version__"]
