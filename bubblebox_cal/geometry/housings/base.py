"""What every housing is: the `Housing` protocol, its error, and the shared checks.

A housing is a condition of a camera (camera frame, OpenCV axes, metres): the refracting surfaces between the
lens's projection centre (in `inner_index`, air) and the outer medium (`outer_index`, water). Kinds are
registered in `bubblebox_cal.geometry.housings.HOUSINGS`; docs/architecture.md ("Extending") has the recipe.
"""
from __future__ import annotations

import math
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from bubblebox_core.errors import InputError


class HousingError(InputError):
    """Invalid housing parameters; the message names the field and the fix."""


@runtime_checkable
class Housing(Protocol):
    """The interface `Camera`, the calibration and every file format use; nothing else is assumed."""

    kind: ClassVar[str]                        # registry key, the `kind` field of files
    default_free_params: ClassVar[tuple[str, ...]]  # what `--estimate housing` frees
    outer_index: float
    inner_index: float

    @property
    def param_names(self) -> tuple[str, ...]:
        """Calibration parameters, in the order of `apply_update` deltas."""

    def trace_out(self, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit directions leaving the projection centre (N,3) -> (origins on the last surface (N,3), unit
        directions in the outer medium (N,3), valid (N,))."""

    def solve_in(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points in the outer medium (N,3) -> (unit directions leaving the projection centre (N,3), valid)."""

    def solve_in_jacobian(self, points: np.ndarray):
        """`solve_in` with d dirs / d points (N,3,3) and d dirs / d params (N,3,P), exact."""

    def apply_update(self, delta) -> "Housing":
        """The housing moved by `delta` (in `param_names` order, the kind's own update rule)."""

    def update_jacobian(self, delta) -> np.ndarray:
        """d (the parameters `apply_update(delta)` sets) / d delta, for chaining solver Jacobians."""

    def with_outer_index(self, n: float) -> "Housing":
        """The same housing in another outer medium."""

    @classmethod
    def example(cls) -> "Housing":
        """A typical instance; the housing contract test runs every registered kind through its example."""

    def paraxial_magnification(self) -> float:
        """Focal-length factor of the best paraxial pinhole through this housing (for pose starts)."""

    def describe(self) -> str:
        """One line for people: the kind and its dimensions in mm."""

    def to_dict(self) -> dict:
        """The housing's file form (`kind` + fields); the classmethod `from_dict(d, source)` inverts it."""


def check_index(name: str, n) -> float:
    """`n` as a refractive index (finite, >= 1), or a HousingError naming `name`."""
    try:
        n = float(n)
    except (TypeError, ValueError):
        raise HousingError(f"{name} must be a number, got {n!r}") from None
    if not math.isfinite(n) or n < 1.0:
        raise HousingError(f"{name} = {n!r}: a refractive index must be finite and >= 1 "
                           "(air 1.0, water ~1.33, acrylic ~1.49)")
    return n


__all__ = ["Housing", "HousingError", "check_index"]
