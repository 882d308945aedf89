"""The calibration bundle: format (format.py, schema/), `load_bundle` (loader.py), validation gates
(validation.py), deployment to the box (deploy.py, store.py), exports and imports (exports.py, imports.py).

Kept import-light: importing this package loads only the loader's dependencies (numpy, jsonschema).
"""
from bubblebox_cal.bundle.errors import BundleCorruptError, BundleError, BundleNotValidatedError, BundleVersionError
from bubblebox_cal.bundle.loader import BundleInfo, BundleRig, load_bundle

__all__ = ["load_bundle", "BundleRig", "BundleInfo", "BundleError", "BundleCorruptError",
           "BundleVersionError", "BundleNotValidatedError"]
