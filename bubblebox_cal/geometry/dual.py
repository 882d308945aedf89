"""Forward-mode dual numbers over numpy arrays: exact first derivatives through the housing ray traces.

A `Dual` holds a value `val` (N,) and its derivatives `der` (N,K) with respect to K chosen inputs. Only the
operations the ray traces need are provided (+, -, *, /, sqrt).
"""
from __future__ import annotations

import numpy as np


class Dual:
    __slots__ = ("val", "der")
    __array_ufunc__ = None  # make numpy defer to our reflected operators

    def __init__(self, val, der):
        self.val = np.asarray(val, float)
        self.der = np.asarray(der, float)

    @classmethod
    def const(cls, val, n: int, k: int) -> "Dual":
        return cls(np.broadcast_to(np.asarray(val, float), (n,)).copy(), np.zeros((n, k)))

    @classmethod
    def seed(cls, val, n: int, k: int, i: int) -> "Dual":
        d = cls.const(val, n, k)
        d.der[:, i] = 1.0
        return d

    @staticmethod
    def _split(o):
        if isinstance(o, Dual):
            return o.val, o.der
        o = np.asarray(o, float)
        return o, None

    def __add__(self, o):
        v, d = self._split(o)
        return Dual(self.val + v, self.der if d is None else self.der + d)

    __radd__ = __add__

    def __sub__(self, o):
        v, d = self._split(o)
        return Dual(self.val - v, self.der if d is None else self.der - d)

    def __rsub__(self, o):
        v, d = self._split(o)
        return Dual(v - self.val, -self.der if d is None else d - self.der)

    def __neg__(self):
        return Dual(-self.val, -self.der)

    def __mul__(self, o):
        v, d = self._split(o)
        vv = v[..., None] if np.ndim(v) else v
        if d is None:
            return Dual(self.val * v, self.der * vv)
        return Dual(self.val * v, self.der * vv + d * self.val[..., None])

    __rmul__ = __mul__

    def __truediv__(self, o):
        v, d = self._split(o)
        vv = v[..., None] if np.ndim(v) else v
        q = self.val / v
        if d is None:
            return Dual(q, self.der / vv)
        return Dual(q, (self.der - d * q[..., None]) / vv)

    def __rtruediv__(self, o):
        v, d = self._split(o)
        q = v / self.val
        dd = -self.der * (q / self.val)[..., None]
        if d is not None:
            dd = dd + d / self.val[..., None]
        return Dual(q, dd)


def sqrt(x):
    """sqrt for Duals and plain arrays."""
    if isinstance(x, Dual):
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.sqrt(x.val)
            return Dual(r, x.der * (0.5 / r)[..., None])
    with np.errstate(invalid="ignore"):
        return np.sqrt(x)


def value(x):
    return x.val if isinstance(x, Dual) else np.asarray(x, float)
