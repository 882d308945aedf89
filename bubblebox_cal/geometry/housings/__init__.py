"""Refractive housings, one registry: `kind` -> class. Each class implements `base.Housing`.

| kind | class | docs |
|---|---|---|
| `flat` | `flat.FlatPort`: any stack of parallel layers | docs/housings.md |
| `dome` | `dome.DomePort`: thick, possibly decentred spherical dome | docs/housings.md |

A new kind: docs/architecture.md, "Extending".
"""
from __future__ import annotations

from bubblebox_cal.geometry.housings.base import Housing, HousingError, check_index
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort

HOUSINGS: dict[str, type] = {"flat": FlatPort, "dome": DomePort}


def housing_class(kind, source: str = "housing") -> type:
    """The registered class of `kind`, or a HousingError listing the kinds."""
    try:
        return HOUSINGS[kind]
    except (KeyError, TypeError):
        raise HousingError(f"{source}.kind is {kind!r}; expected one of "
                           f"{', '.join(repr(k) for k in HOUSINGS)}") from None


def housing_from_dict(d, source: str = "housing") -> Housing:
    """A housing from its file form (`to_dict`)."""
    if not isinstance(d, dict):
        raise HousingError(f"{source}: expected a mapping with 'kind', got {type(d).__name__}")
    return housing_class(d.get("kind"), source).from_dict(d, source=source)


__all__ = ["HOUSINGS", "Housing", "HousingError", "DomePort", "FlatPort", "check_index", "housing_class",
           "housing_from_dict"]
