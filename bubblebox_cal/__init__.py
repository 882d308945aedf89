"""bubblebox_cal — the geometry side of bubblebox: camera and housing models, calibration, bundle, pipeline."""
from bubblebox_core import __version__

__all__ = ["__version__", "load_bundle", "load_camera", "save_camera"]

# lazy exports: keep `import bubblebox_cal` light (the box imports only the bundle loader)
_LAZY = {
    "load_bundle": "bubblebox_cal.bundle.loader",
    "load_camera": "bubblebox_cal.io.camera_files",
    "save_camera": "bubblebox_cal.io.camera_files",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'bubblebox_cal' has no attribute {name!r}")
