"""In-air lens models, one registry: a family claims the model names it evaluates.

| family | names | class |
|---|---|---|
| `colmap` | COLMAP / calibmar names (SIMPLE_PINHOLE … OPENCV_FISHEYE) | `models.LensModel` (numpy, analytic Jacobians) |
| `mrcal` | mrcal's `LENSMODEL_*` (splined, CAHVOR, stereographic, LATLON, OPENCV12 …) | `mrcal_lens.MrcalLens` (needs mrcal) |

A new model or family: docs/architecture.md, "Extending".
"""
from __future__ import annotations

from typing import Callable

from bubblebox_cal.geometry.lenses.models import MODEL_NAMES, PARAM_NAMES, LensModel, LensModelError, _check_lens_dict
from bubblebox_cal.geometry.lenses.mrcal_lens import MrcalLens

LENS_FAMILIES: dict[str, tuple[Callable[[str], bool], type]] = {
    "colmap": (lambda name: name in PARAM_NAMES, LensModel),
    "mrcal": (lambda name: name.startswith("LENSMODEL_"), MrcalLens),
}


def lens_class(model: str) -> type:
    """The class evaluating `model`; LensModel for unknown names (its error lists the known ones)."""
    for claims, cls in LENS_FAMILIES.values():
        if claims(model):
            return cls
    return LensModel


def lens_from_dict(d, source: str = "lens model"):
    """A lens from {"model", "parameters", "width", "height"}, of whichever family claims the model."""
    _check_lens_dict(d, source)
    model = str(d["model"])
    try:
        return lens_class(model)(model, d["parameters"], d["width"], d["height"])
    except LensModelError as e:
        raise LensModelError(f"{source}: {e}") from None


__all__ = ["LENS_FAMILIES", "MODEL_NAMES", "PARAM_NAMES", "LensModel", "LensModelError", "MrcalLens",
           "lens_class", "lens_from_dict"]
