"""argparse `type=` converters for numeric options: a bad value is refused while parsing (exit 2, the option
named by argparse), before any file is opened or written.

Plain `type=float` accepts `nan`, `inf` and `1e999`, and `type=int` accepts `-5` for a count; these do not.
Every numeric option of the CLIs uses one of them (a test walks the parsers).
"""
from __future__ import annotations

import argparse
import math


def _number(text: str, kind: type):
    try:
        v = kind(text)
    except (TypeError, ValueError, OverflowError):
        word = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"{text!r} is not {word}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def number_in(kind: type = float, low: float | None = None, high: float | None = None, *,
              low_open: bool = False, what: str | None = None):
    """A converter to `kind` (float or int) accepting only finite values in [low, high] ((low, high] with
    `low_open`); `None` leaves that side unbounded."""
    def convert(text: str):
        v = _number(text, kind)
        below = low is not None and (v <= low if low_open else v < low)
        above = high is not None and v > high
        if below or above:
            lo = "" if low is None else (f"> {low:g}" if low_open else f">= {low:g}")
            hi = "" if high is None else f"<= {high:g}"
            rng = " and ".join(x for x in (lo, hi) if x)
            raise argparse.ArgumentTypeError(f"{text!r}: {what or 'the value'} must be {rng}")
        return v
    convert.__name__ = "integer" if kind is int else "number"  # argparse names the type in its messages
    convert.bubblebox_range = (kind, low, high, low_open)
    return convert


finite_float = number_in(float)
positive_float = number_in(float, 0.0, low_open=True)
nonneg_float = number_in(float, 0.0)
positive_int = number_in(int, 1)
nonneg_int = number_in(int, 0)
fraction = number_in(float, 0.0, 1.0)

__all__ = ["number_in", "finite_float", "positive_float", "nonneg_float", "positive_int", "nonneg_int",
           "fraction"]
