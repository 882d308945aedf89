"""When the geometry's compiled (numba) kernels are used: calls with at least COMPILED_MIN_POINTS points.

Smaller calls (one centre, a few epipolar depths, a bundle check on the box) take the numpy path the kernels
are tested equal to: for them the kernel saves microseconds, while the first kernel call of a process costs
numba's import (0.3-0.8 s) and, with scipy and yaml, most of what `load_bundle` is kept free of.
"""

COMPILED_MIN_POINTS = 64

__all__ = ["COMPILED_MIN_POINTS"]
