"""Parsing of quantities given on the command line: durations ("2ms", "500us", "0.002" s), rates ("0.1kHz")."""
from __future__ import annotations

import re

from bubblebox_core.errors import InputError

_SUFFIX = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "hz": 1.0, "khz": 1e3, "mhz": 1e6}
_QUANTITY = re.compile(r"\s*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?)\s*([a-zA-Zµ]*)\s*")


def parse_quantity(text: str, what: str = "value") -> float:
    """'2ms' -> 0.002, '-0.5ms' -> -0.0005, '0.1kHz' -> 100.0 (SI). Raises ValueError naming `what`."""
    m = _QUANTITY.fullmatch(str(text))
    if not m or m.group(2).lower() not in _SUFFIX:
        raise InputError(f"{what} {text!r}: expected a number with an optional unit (s, ms, us, ns, Hz, kHz), "
                         "e.g. 2ms, -500us, 120")
    return float(m.group(1)) * _SUFFIX[m.group(2).lower()]


def parse_duration_s(text: str, what: str = "duration") -> float:
    """'2ms' -> 0.002 (seconds). A bare number is seconds. Raises ValueError naming `what` and the forms."""
    m = _QUANTITY.fullmatch(str(text))
    if not m or m.group(2).lower() not in ("", "s", "ms", "us", "µs", "ns") or float(m.group(1)) < 0:
        raise InputError(f"{what} {text!r}: expected a number with a unit, e.g. 2ms, 500us, 0.002s")
    return parse_quantity(text, what)
