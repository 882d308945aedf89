"""Flat port: any stack of parallel refracting layers between the lens and the outer medium (water).

Geometry (camera frame, metres): unit `normal` n points away from the camera into the water; the first surface
is the plane n·x = `distance`; then each layer (thickness_m, index) in order; beyond the last surface
n·x = distance + Σ thickness lies the outer medium (`outer_index`). The lens sits in `inner_index` (air).
Examples: calibmar FLATPORT = [(0.01, 1.49)]; the Bubble Box view through its port, a water gap and the acrylic
corridor wall = [(0.012, 1.49), (0.05, 1.333), (0.008, 1.49)]; a camera in air through a water tank =
[(0.3, 1.333)] with outer_index 1.0.

A parallel stack is an axial camera (axis = the line through the projection centre along n): every ray stays in
the plane spanned by n and its own direction, and the ray invariant u = n_k sin(theta_k) is the same in every
medium. Forward projection is therefore a 1-D problem, solved here in the variable w = u / r (r = the point's
distance from the axis), which is regular on the axis:

    G(w) = w · Σ_k h_k / sqrt(n_k² - w² r²) - 1 = 0,

h_k being the axial extent of medium k on the path (distance, the layer thicknesses, and the point's axial
distance beyond the last surface). G is increasing and convex in w, so Newton's method started above the root
(from analytic upper bounds) decreases monotonically onto it: no bracketing failures, no overshoot.

Calibration parameters (`param_names`): `normal_a`, `normal_b` — rotation angles (rad) of the normal about the
tangent-plane axes `tangent_basis(normal)` (exponential map, see `apply_update`); `distance`; `thickness_<i>`.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from bubblebox_cal.geometry._compiled import COMPILED_MIN_POINTS
from bubblebox_cal.geometry.housings.base import HousingError, check_index
from bubblebox_cal.geometry.refraction import refract

_NORMAL_TOL = 1e-6


def tangent_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (t1, t2) with (t1, t2, normal) right-handed orthonormal; deterministic in `normal`."""
    n = np.asarray(normal, float)
    e = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = e - (e @ n) * n
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


class FlatPort:
    """A flat port with parallel layers. See the module docstring for the geometry and parameters."""
    kind = "flat"
    default_free_params = ("normal_a", "normal_b", "distance")

    def __init__(self, normal, distance: float, layers: Sequence, outer_index: float, inner_index: float = 1.0):
        try:
            n = np.asarray(normal, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            n = np.array([np.nan])
        if n.size != 3 or not np.all(np.isfinite(n)):
            raise HousingError(f"flat port normal must be 3 finite numbers, got {normal!r}")
        norm = float(np.linalg.norm(n))
        if abs(norm - 1.0) > _NORMAL_TOL:
            raise HousingError(f"flat port normal {n.tolist()} has length {norm:.9g}; it must be a unit vector "
                               "(divide it by its length)")
        self.normal = n / norm
        self.normal.setflags(write=False)
        try:
            d = float(distance)
        except (TypeError, ValueError):
            raise HousingError(f"flat port distance must be a number (m), got {distance!r}") from None
        if not math.isfinite(d) or d <= 0:
            raise HousingError(f"flat port distance = {distance!r} m: the projection centre must be on the camera "
                               "side of the port (distance > 0 along a normal that points into the water)")
        self.distance = d
        lay = []
        for i, layer in enumerate(layers):
            try:
                t, idx = layer
                t = float(t)
            except (TypeError, ValueError):
                raise HousingError(f"flat port layers[{i}] must be (thickness_m, index), got {layer!r}") from None
            if not math.isfinite(t) or t < 0:
                raise HousingError(f"flat port layers[{i}] thickness = {t!r} m: must be finite and >= 0")
            lay.append((t, check_index(f"flat port layers[{i}] index", idx)))
        self.layers = tuple(lay)
        self.outer_index = check_index("flat port outer_index", outer_index)
        self.inner_index = check_index("flat port inner_index", inner_index)

    # -- derived geometry
    @property
    def total_depth(self) -> float:
        """Distance (m) from the projection centre to the last surface along the normal."""
        return self.distance + sum(t for t, _ in self.layers)

    @property
    def param_names(self) -> tuple[str, ...]:
        return ("normal_a", "normal_b", "distance") + tuple(f"thickness_{i}" for i in range(len(self.layers)))

    def apply_update(self, delta) -> "FlatPort":
        """The port moved by `delta` (in `param_names` order): normal rotated by the tangent-plane angles
        (a, b) (n' = cos|w| n + sin|w| w/|w|, w = a t1 + b t2), distance and thicknesses added."""
        delta = np.asarray(delta, float).reshape(-1)
        if delta.size != len(self.param_names):
            raise HousingError(f"flat port update needs {len(self.param_names)} values {self.param_names}, "
                               f"got {delta.size}")
        t1, t2 = tangent_basis(self.normal)
        w = delta[0] * t1 + delta[1] * t2
        a = float(np.linalg.norm(w))
        n = self.normal if a == 0 else math.cos(a) * self.normal + math.sin(a) * w / a
        layers = [(t + dt, idx) for (t, idx), dt in zip(self.layers, delta[3:])]
        return FlatPort(n / np.linalg.norm(n), self.distance + delta[2], layers, self.outer_index,
                        self.inner_index)

    def update_jacobian(self, delta) -> np.ndarray:
        """(K, K) derivative of the updated port's parameters in local coordinates (tangent-plane angles about
        `tangent_basis` of the updated normal, as `solve_in_jacobian` uses them; distance; thicknesses) with
        respect to `delta` of `apply_update`, at `delta`. The identity at zero; away from zero the exponential map
        and the change of tangent basis mix the two angles (an optimizer that holds `delta` needs this to have
        the exact Jacobian in its own coordinates)."""
        delta = np.asarray(delta, float).reshape(-1)
        n = self.normal
        t1, t2 = tangent_basis(n)
        w = delta[0] * t1 + delta[1] * t2
        th = float(np.linalg.norm(w))
        B = np.stack([t1, t2], axis=1)
        if th < 1e-12:
            D = B
        else:
            u = w / th
            s, c = math.sin(th), math.cos(th)
            dn_dw = (-s * np.outer(n, u) + c * np.outer(u, u)
                     + (s / th) * (np.eye(3) - np.outer(u, u) - np.outer(n, n)))
            D = dn_dw @ B  # d n' / d(a, b), tangent at n'
        n_new = self.apply_update(delta).normal
        s1, s2 = tangent_basis(n_new)
        M = np.eye(len(self.param_names))
        M[:2, :2] = np.stack([s1, s2]) @ D
        return M

    def with_outer_index(self, n: float) -> "FlatPort":
        return FlatPort(self.normal, self.distance, self.layers, n, self.inner_index)

    # -- back-projection (vector Snell at every surface)
    def trace_out(self, dirs: np.ndarray):
        """Unit directions from the projection centre (N,3) -> (origins on the last surface (N,3), unit
        directions in the outer medium (N,3), valid (N,)). Invalid: ray misses the port (n·d <= 0), total
        internal reflection, non-finite input."""
        d = np.asarray(dirs, float).reshape(-1, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
            n = self.normal
            c = d @ n
            valid = c > 0
            x = d * (self.distance / c)[:, None]
            n_prev = self.inner_index
            for t, idx in self.layers:
                d, ok = refract(d, n, n_prev, idx)
                valid &= ok
                x += d * (t / (d @ n))[:, None]
                n_prev = idx
            d, ok = refract(d, n, n_prev, self.outer_index)
            valid &= ok & np.isfinite(x[:, 0] + x[:, 1] + x[:, 2])   # all finite <=> the sum is (|x| < 1e300)
        if not valid.all():
            x[~valid] = np.nan
            d[~valid] = np.nan
        return x, d, valid

    # -- forward projection (1-D Newton in the plane of refraction)
    def _media(self):
        """(heights, indices) of the media with fixed positive height: inner medium, then the layers."""
        h = [self.distance] + [t for t, _ in self.layers]
        n = [self.inner_index] + [i for _, i in self.layers]
        keep = [k for k in range(len(h)) if h[k] > 0]
        return [h[k] for k in keep], [n[k] for k in keep]

    def _solve_w(self, rho: np.ndarray, h_out: np.ndarray, max_iter: int = 60, tol: float = 4e-16):
        """Solve G(w) = 0 for every point; returns (w, converged)."""
        hs, ns = self._media()
        n_out = self.outer_index
        n_min = min([self.inner_index, n_out] + [i for _, i in self.layers])
        with np.errstate(divide="ignore", invalid="ignore"):
            # Upper bound of the root (keeps every iterate in the domain u < n_min): the paraxial bound (tan >= sin)
            # and, for the lowest-index media (where the singularity is), each medium alone (its term <= the sum).
            w_upper = 1.0 / (sum(h / n for h, n in zip(hs, ns)) + h_out / n_out)
            n_low = min(ns + [n_out])
            for h, n in zip(hs, ns):
                if n == n_low:
                    w_upper = np.minimum(w_upper, n / np.sqrt(rho + h * h))
            if n_out == n_low:
                w_upper = np.minimum(w_upper, np.where(h_out > 0, n_out / np.sqrt(rho + h_out * h_out), np.inf))
            if n_min < n_low:  # a zero-thickness layer of lower index still refracts (TIR)
                w_upper = np.minimum(w_upper, n_min / np.sqrt(rho))
            # start: all media as outer medium of their paraxially equivalent height (either side of the root;
            # Newton on a convex G lands above the root after one step, and is clamped to the upper bound)
            h_eff = h_out + sum(h * n_out / n for h, n in zip(hs, ns))
            w = np.minimum(w_upper, n_out / np.sqrt(rho + h_eff * h_eff))
        terms = [(h, n * n) for h, n in zip(hs, ns)]
        n2_out = n_out * n_out
        n2_min = n_min * n_min
        c_num = 1.5 * n2_min
        idx = np.arange(w.size)
        conv = np.zeros(w.size, bool)
        wa, ra, ha = w, rho, h_out
        for it in range(max_iter):
            u2 = wa * wa * ra
            with np.errstate(divide="ignore", invalid="ignore"):
                ia = 1.0 / np.sqrt(n2_out - u2)
                s = ha * ia
                ds = ha * n2_out * ia * ia * ia
                for h, n2 in terms:
                    ia = 1.0 / np.sqrt(n2 - u2)
                    s += h * ia
                    ds += (h * n2) * (ia * ia * ia)
                step = (wa * s - 1.0) / ds
            wa = wa - step
            if it == 0:
                wa = np.minimum(wa, w_upper)
            if it < 2:
                continue  # from the paraxial-equivalent start nothing has converged before the third step
            # Quadratic convergence from above: the error left after this step is about C·(step/w)² with
            # C <= 1 + 1.5 n_min²/(n_min² - u²) (large only at grazing incidence); stop when that is < tol.
            with np.errstate(invalid="ignore"):
                r = step / wa
                a = n2_min - u2
                done = ~(r * r * (a + c_num) > tol * a)  # NaN counts as done (caught below)
            if done.all():
                w[idx] = wa
                conv[idx] = np.isfinite(wa)
                break
            if done.sum() * 2 > wa.size:  # compress the active set once most points have converged
                w[idx[done]] = wa[done]
                conv[idx[done]] = np.isfinite(wa[done])
                keep = ~done
                idx, wa, ra, ha = idx[keep], wa[keep], ra[keep], ha[keep]
        else:
            w[idx] = wa
        return w, conv

    def _geometry(self, P: np.ndarray):
        n = self.normal
        z = P @ n
        perp = P - z[:, None] * n  # not |P|² - z²: that cancels catastrophically near the axis
        rho = np.einsum("ij,ij->i", perp, perp)
        return z, perp, rho, z - self.total_depth

    def solve_in(self, points: np.ndarray):
        """Points in the outer medium (N,3, camera frame, m) -> (unit directions from the projection centre
        (N,3), valid (N,)). Invalid (NaN, False): the point is not beyond the last surface (inside the port or
        behind the camera), unreachable (total internal reflection), or non-finite."""
        P = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        if P.shape[0] < COMPILED_MIN_POINTS:
            return self._solve_in_numpy(P)
        from bubblebox_cal.geometry.housings import _flat_kernel  # lazy: numba's import is ~0.3 s

        hs, ns = self._media()
        n_out = self.outer_index
        dirs = np.empty((P.shape[0], 3))
        valid = np.empty(P.shape[0], bool)
        _flat_kernel.solve_in(P, np.ascontiguousarray(self.normal), self.total_depth, np.array(hs, float),
                              np.array(ns, float), n_out, min([self.inner_index, n_out] + [i for _, i in self.layers]),
                              min(ns + [n_out]), self.inner_index, 60, 4e-16, dirs, valid)
        return dirs, valid

    def _solve_in_numpy(self, points: np.ndarray):
        """`solve_in` in whole-array numpy (the reference the compiled kernel is tested against)."""
        P = np.asarray(points, float).reshape(-1, 3)
        block = 1 << 15
        if P.shape[0] <= block:
            return self._solve(P)[:2]
        # blocks that stay in cache (~2x faster than whole-array passes at 1e6 points), written in place
        dirs = np.empty((P.shape[0], 3))
        valid = np.empty(P.shape[0], bool)
        for i in range(0, P.shape[0], block):
            dirs[i:i + block], valid[i:i + block] = self._solve(P[i:i + block])[:2]
        return dirs, valid

    def _solve(self, points, block: int = 1 << 15):
        P = np.asarray(points, float).reshape(-1, 3)
        if P.shape[0] > block:  # blocks that stay in cache: ~2x faster than whole-array passes at 1e6 points
            parts = [self._solve(P[i:i + block], block) for i in range(0, P.shape[0], block)]
            return tuple(np.concatenate([p[k] for p in parts]) if k != 2 else P for k in range(8))
        z, perp, rho, h_out = self._geometry(P)
        with np.errstate(invalid="ignore"):
            beyond = h_out >= 0
        w, conv = self._solve_w(rho, np.where(beyond, h_out, np.nan))
        n0 = self.inner_index
        with np.errstate(invalid="ignore"):
            c = np.sqrt(n0 * n0 - w * w * rho)
            valid = beyond & conv & (c > 0)  # NaN anywhere upstream makes one of these False
            dirs = c[:, None] * self.normal
            dirs += w[:, None] * perp
            if n0 != 1.0:
                dirs /= n0
        if not valid.all():
            dirs[~valid] = np.nan
        return dirs, valid, P, w, z, perp, rho, h_out

    def solve_in_jacobian(self, points: np.ndarray):
        """`solve_in` plus exact derivatives (implicit function theorem through G(w) = 0).

        Returns (dirs (N,3), valid (N,), d dirs/d point (N,3,3), d dirs/d params (N,3,K)) with the parameters
        in `param_names` order (normal_a, normal_b: tangent-plane angles about `tangent_basis(normal)`).
        Derivative rows are NaN where invalid.
        """
        dirs, valid, P, w, z, perp, rho, h_out = self._solve(points)
        n, n0 = self.normal, self.inner_index
        with np.errstate(invalid="ignore", divide="ignore"):
            u2 = w * w * rho
            heights = [self.distance] + [t for t, _ in self.layers] + [h_out]
            indices = [n0] + [i for _, i in self.layers] + [self.outer_index]
            G_w = np.zeros_like(w)
            G_rho = np.zeros_like(w)
            G_h = []
            for h, idx in zip(heights, indices):
                ia = 1.0 / np.sqrt(idx * idx - u2)
                G_w += h * idx * idx * ia ** 3
                G_rho += h * ia ** 3
                G_h.append(w * ia)
            G_rho *= 0.5 * w ** 3
            c = np.sqrt(n0 * n0 - u2)
        N = P.shape[0]
        t1, t2 = tangent_basis(n)

        def d_dirs(dw, drho, dP, dz, dn):
            """Variation of dirs from variations of w, rho, P, z, n (arrays broadcast to (N,3))."""
            dc = -(w * rho * dw + 0.5 * w * w * drho) / c
            return (dc[:, None] * n + c[:, None] * dn + dw[:, None] * perp
                    + w[:, None] * (dP - dz[:, None] * n - z[:, None] * dn)) / n0

        J_P = np.empty((N, 3, 3))
        zero3 = np.zeros((N, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1.0
            dz = np.full(N, n[k])
            drho = 2.0 * (P[:, k] - z * n[k])
            dw = -(G_rho * drho + G_h[-1] * dz) / G_w
            J_P[:, :, k] = d_dirs(dw, drho, np.broadcast_to(e, (N, 3)), dz, zero3)
        K = len(self.param_names)
        J_th = np.empty((N, 3, K))
        for k, t in enumerate((t1, t2)):
            dz = P @ t
            drho = -2.0 * z * dz
            dw = -(G_rho * drho + G_h[-1] * dz) / G_w
            J_th[:, :, k] = d_dirs(dw, drho, zero3, dz, np.broadcast_to(t, (N, 3)))
        zN = np.zeros(N)
        for j in range(1 + len(self.layers)):  # distance, then each thickness: h_j grows, h_out shrinks
            dw = -(G_h[j] - G_h[-1]) / G_w
            J_th[:, :, 2 + j] = d_dirs(dw, zN, zero3, zN, zero3)
        J_P[~valid] = np.nan
        J_th[~valid] = np.nan
        return dirs, valid, J_P, J_th

    # -- serialization
    @classmethod
    def example(cls) -> "FlatPort":
        """A typical instance (the Bubble Box view: port, water gap, acrylic wall; tilted 1.3°) for tests and docs."""
        n = np.array([0.02, 0.01, 1.0])
        return cls(n / np.linalg.norm(n), 0.012, [(0.012, 1.49), (0.05, 1.333), (0.008, 1.49)], 1.34)

    def paraxial_magnification(self) -> float:
        """Near the axis a flat port scales the focal length by outer / inner index."""
        return self.outer_index / self.inner_index

    def describe(self) -> str:
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(self.normal[2])))))
        stack = " | ".join([f"n={self.inner_index:g}"] + [f"{t * 1e3:g} mm n={i:.4g}" for t, i in self.layers]
                           + [f"n={self.outer_index:.4g}"])
        return f"flat port, {self.distance * 1e3:g} mm from the centre, tilt {tilt:.2f}°: {stack}"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "normal": self.normal.tolist(), "distance": self.distance,
                "layers": [{"thickness": t, "index": i} for t, i in self.layers],
                "outer_index": self.outer_index, "inner_index": self.inner_index}

    @classmethod
    def from_dict(cls, d: dict, source: str = "housing") -> "FlatPort":
        if not isinstance(d, dict):
            raise HousingError(f"{source}: a flat port must be a mapping, got {type(d).__name__}")
        if d.get("kind", "flat") != "flat":
            raise HousingError(f"{source}: kind is {d.get('kind')!r}, expected 'flat'")
        for k in ("normal", "distance", "layers", "outer_index"):
            if k not in d:
                raise HousingError(f"{source}: flat port is missing field {k!r}")
        if not isinstance(d["layers"], (list, tuple)):
            raise HousingError(f"{source}: flat port field 'layers' must be a list of {{thickness, index}}, "
                               f"got {d['layers']!r}")
        layers = []
        for i, layer in enumerate(d["layers"]):
            if isinstance(layer, dict):
                if "thickness" not in layer or "index" not in layer:
                    raise HousingError(f"{source}: layers[{i}] needs 'thickness' (m) and 'index'")
                layers.append((layer["thickness"], layer["index"]))
            else:
                layers.append(layer)
        try:
            return cls(d["normal"], d["distance"], layers, d["outer_index"], d.get("inner_index", 1.0))
        except HousingError as e:
            raise HousingError(f"{source}: {e}") from None

    def __eq__(self, other):
        return isinstance(other, FlatPort) and self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(repr(self.to_dict()))

    def __repr__(self):
        return (f"FlatPort(normal={self.normal.tolist()}, distance={self.distance}, layers={list(self.layers)}, "
                f"outer_index={self.outer_index}, inner_index={self.inner_index})")
