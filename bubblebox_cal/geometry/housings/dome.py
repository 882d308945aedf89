"""Dome port: a thick spherical shell, possibly decentred from the projection centre.

Geometry (camera frame, metres): the dome's spheres are centred at `centre` (the decentering; (0,0,0) for a
perfectly centred dome), inner radius `inner_radius`, outer radius inner_radius + `thickness`; the glass has
`glass_index`, the outside `outer_index` (water), the inside `inner_index` (air). The projection centre must be
inside the inner sphere. calibmar's DOMEPORT holds the same numbers.

A dome is an axial camera too: the axis is the line through the projection centre and the dome centre, and every
ray stays in the plane spanned by the axis and its own direction. Forward projection is a 1-D Newton on the ray
angle in that plane, with the exact derivative of the hand-differentiated 2-D trace; the Jacobians use forward-
mode dual numbers through the 3-D trace.
A centred dome does not bend rays through its centre, so projection is then the identity on directions.

Calibration parameters (`param_names`): `centre_x`, `centre_y`, `centre_z` (m).
"""
from __future__ import annotations

import math

import numpy as np

from bubblebox_cal.geometry import dual as _dual
from bubblebox_cal.geometry.dual import Dual
from bubblebox_cal.geometry.housings.base import HousingError, check_index
from bubblebox_cal.geometry.refraction import refract_components


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def trace_components(d, C, r1, r2, n0, ng, nw, sqrt=np.sqrt):
    """Trace rays leaving the origin along unit `d` through the shell (component lists, any dimension, plain
    arrays or Duals). Returns (x2 on the outer sphere, d2 in the outer medium, ok) — ok is a plain bool array."""
    oc = [-c for c in C]
    b = _dot(d, oc)
    s1 = -b + sqrt(b * b - (_dot(oc, oc) - r1 * r1))
    x1 = [s1 * a for a in d]
    m1 = [(a - c) / r1 for a, c in zip(x1, C)]
    d1, k1 = refract_components(d, m1, n0 / ng, sqrt)
    y = [a - c for a, c in zip(x1, C)]
    b2 = _dot(d1, y)
    s2 = -b2 + sqrt(b2 * b2 - (_dot(y, y) - r2 * r2))
    x2 = [a + s2 * e for a, e in zip(x1, d1)]
    m2 = [(a - c) / r2 for a, c in zip(x2, C)]
    d2, k2 = refract_components(d1, m2, ng / nw, sqrt)
    with np.errstate(invalid="ignore"):
        ok = (_dual.value(k1) >= 0) & (_dual.value(k2) >= 0)
    return x2, d2, ok


class DomePort:
    """A thick, possibly decentred spherical dome port. See the module docstring."""
    kind = "dome"
    default_free_params = ("centre_x", "centre_y", "centre_z")

    def __init__(self, centre, inner_radius: float, thickness: float, glass_index: float, outer_index: float,
                 inner_index: float = 1.0):
        try:
            c = np.asarray(centre, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            c = np.array([np.nan])
        if c.size != 3 or not np.all(np.isfinite(c)):
            raise HousingError(f"dome port centre must be 3 finite numbers (m), got {centre!r}")
        self.centre = c.copy()
        self.centre.setflags(write=False)
        r = _float("dome port inner_radius", inner_radius)
        if r <= 0:
            raise HousingError(f"dome port inner_radius = {r!r} m: must be > 0")
        t = _float("dome port thickness", thickness)
        if t < 0:
            raise HousingError(f"dome port thickness = {t!r} m: must be >= 0")
        if np.linalg.norm(c) >= r:
            raise HousingError(f"dome port centre {c.tolist()} is {np.linalg.norm(c):.6g} m from the projection "
                               f"centre, not inside the inner sphere (radius {r} m): the camera would be outside "
                               "the dome (check the units: metres)")
        self.inner_radius, self.thickness = r, t
        self.glass_index = check_index("dome port glass_index", glass_index)
        self.outer_index = check_index("dome port outer_index", outer_index)
        self.inner_index = check_index("dome port inner_index", inner_index)

    @property
    def outer_radius(self) -> float:
        return self.inner_radius + self.thickness

    @property
    def param_names(self) -> tuple[str, ...]:
        return ("centre_x", "centre_y", "centre_z")

    def apply_update(self, delta) -> "DomePort":
        delta = np.asarray(delta, float).reshape(-1)
        if delta.size != 3:
            raise HousingError(f"dome port update needs 3 values {self.param_names}, got {delta.size}")
        return DomePort(self.centre + delta, self.inner_radius, self.thickness, self.glass_index,
                        self.outer_index, self.inner_index)

    def update_jacobian(self, delta) -> np.ndarray:
        """(3, 3) derivative of the updated centre with respect to `delta` of `apply_update`: the identity (the
        centre moves additively)."""
        return np.eye(3)

    def with_outer_index(self, n: float) -> "DomePort":
        return DomePort(self.centre, self.inner_radius, self.thickness, self.glass_index, n, self.inner_index)

    def _trace(self, d, C, sqrt=np.sqrt):
        return trace_components(d, C, self.inner_radius, self.outer_radius, self.inner_index,
                                self.glass_index, self.outer_index, sqrt)

    # -- back-projection
    def trace_out(self, dirs: np.ndarray):
        """Unit directions from the projection centre (N,3) -> (origins on the outer sphere (N,3), unit
        directions in the outer medium (N,3), valid (N,)). Invalid: total internal reflection, non-finite."""
        d = np.asarray(dirs, float).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            x2, d2, ok = self._trace(list(d.T), list(self.centre))
        x, v = np.stack(x2, axis=1), np.stack(d2, axis=1)
        valid = ok & np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(v), axis=1)
        x[~valid] = np.nan
        v[~valid] = np.nan
        return x, v, valid

    # -- forward projection
    def _axis(self):
        c = float(np.linalg.norm(self.centre))
        if c <= 1e-12 * self.inner_radius:
            return c, None
        return c, self.centre / c

    def _solve_phi(self, pa, pe, c, max_iter: int = 50, tol: float = 1e-14):
        """Ray angle phi from the axis in the plane of refraction reaching the 2-D point (pa, pe)."""
        phi = np.arctan2(pe, pa)
        conv = np.zeros(phi.shape, bool)
        idx = np.arange(phi.size)
        # the axis ray (phi = 0) meets both spheres head-on and never reflects totally: a safe fallback
        fa, pa_a, pe_a, good, prev = phi, pa, pe, np.zeros_like(phi), np.zeros_like(phi)
        for _ in range(max_iter):
            with np.errstate(invalid="ignore", divide="ignore"):
                res, dres = self._residual_2d(fa, pa_a, pe_a, c)
                step = np.clip(res / dres, -0.2, 0.2)
                # a trial angle beyond total internal reflection: back off halfway to the last good angle
                tir = ~np.isfinite(step) & np.isfinite(pa_a) & np.isfinite(pe_a)
                step = np.where(tir, 0.5 * (fa - good), step)
                good = np.where(tir, good, fa)
            fa = np.clip(fa - step, 0.0, np.pi)
            a = np.abs(step)
            # quadratic convergence: the error left is about a³/prev² (C = a/prev² estimated from the last two
            # steps); stop when that is below 1e-17 rad, or when the step itself is below tol
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                done = ~(a > tol) | ~(a * a * a > 1e-17 * prev * prev)
            done &= ~tir
            prev = np.where(tir, 0.0, a)
            if done.all():
                phi[idx] = fa
                conv[idx] = np.isfinite(fa) & ~tir
                break
            if done.sum() * 2 > fa.size:
                phi[idx[done]] = fa[done]
                conv[idx[done]] = np.isfinite(fa[done]) & ~tir[done]
                keep = ~done
                idx, fa, pa_a, pe_a, good, prev = (idx[keep], fa[keep], pa_a[keep], pe_a[keep], good[keep],
                                                   prev[keep])
        else:
            phi[idx] = fa
        return phi, conv

    def _residual_2d(self, phi, pa, pe, c):
        """Signed distance (times |v|=1) of the 2-D point (pa, pe) from the ray leaving the origin at angle phi
        from the axis through the dome (centre at (c, 0)), and its exact derivative in phi (hand-differentiated
        trace; the same law as `trace_components`, which the Jacobians differentiate with dual numbers)."""
        r1, r2 = self.inner_radius, self.outer_radius
        cp, sp = np.cos(phi), np.sin(phi)
        b, db = -c * cp, c * sp                       # inner sphere seen from the origin
        q = np.sqrt(b * b - c * c + r1 * r1)
        s1, ds1 = q - b, b * db / q - db
        x, y = s1 * cp, s1 * sp
        dx, dy = ds1 * cp - s1 * sp, ds1 * sp + s1 * cp
        mx, my, dmx, dmy = (x - c) / r1, y / r1, dx / r1, dy / r1
        tx, ty, dtx, dty = _snell_2d(cp, sp, -sp, cp, mx, my, dmx, dmy, self.inner_index / self.glass_index)
        b2 = r1 * (tx * mx + ty * my)                 # outer sphere seen from the inner intersection
        db2 = r1 * (dtx * mx + dty * my + tx * dmx + ty * dmy)
        q2 = np.sqrt(b2 * b2 - r1 * r1 + r2 * r2)
        s2, ds2 = q2 - b2, b2 * db2 / q2 - db2
        x2, y2 = x + s2 * tx, y + s2 * ty
        dx2, dy2 = dx + ds2 * tx + s2 * dtx, dy + ds2 * ty + s2 * dty
        nx, ny, dnx, dny = (x2 - c) / r2, y2 / r2, dx2 / r2, dy2 / r2
        vx, vy, dvx, dvy = _snell_2d(tx, ty, dtx, dty, nx, ny, dnx, dny, self.glass_index / self.outer_index)
        res = vx * (pe - y2) - vy * (pa - x2)
        dres = dvx * (pe - y2) - vx * dy2 - dvy * (pa - x2) + vy * dx2
        return res, dres

    def solve_in(self, points: np.ndarray):
        """Points in the outer medium (N,3, camera frame, m) -> (unit directions from the projection centre
        (N,3), valid (N,)). Invalid (NaN, False): not outside the outer sphere, no ray reaches it (total internal
        reflection), non-finite input. Every returned ray is re-traced and checked.

        Only with total internal reflection (inner index above the outer one, e.g. an oil-filled dome) can two
        rays reach one point; points Newton misses there are found by a scan over the ray angle, and the ray
        closest in angle to the point's own direction is returned.
        """
        P = np.asarray(points, float).reshape(-1, 3)
        block = 1 << 14
        if P.shape[0] > block:  # cache-sized blocks
            parts = [self.solve_in(P[i:i + block]) for i in range(0, P.shape[0], block)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        C = self.centre
        with np.errstate(invalid="ignore"):
            outside = np.linalg.norm(P - C, axis=1) >= self.outer_radius
        c, a = self._axis()
        if a is None:
            with np.errstate(invalid="ignore", divide="ignore"):
                dirs = P / np.linalg.norm(P, axis=1, keepdims=True)
            valid = self._verify(P, dirs, outside)
        else:
            pa = P @ a
            perp = P - pa[:, None] * a
            pe = np.linalg.norm(perp, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                e = np.where(pe[:, None] > 0, perp / pe[:, None], 0.0)
            pan = np.where(outside, pa, np.nan)
            phi, conv = self._solve_phi(pan, pe, c)
            dirs = np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * e
            valid = self._verify(P, dirs, outside & conv)
            retry = np.flatnonzero(outside & ~valid & np.isfinite(pan) & np.isfinite(pe))
            for i in range(0, retry.size, 4096):
                r = retry[i:i + 4096]
                phr = self._scan_phi(pa[r], pe[r], c)
                dr = np.cos(phr)[:, None] * a + np.sin(phr)[:, None] * e[r]
                ok = self._verify(P[r], dr, np.isfinite(phr))
                dirs[r[ok]] = dr[ok]
                valid[r[ok]] = True
        dirs[~valid] = np.nan
        return dirs, valid

    def _verify(self, P, dirs, candidate):
        """Independent check: the traced ray passes through the point, ahead of its origin."""
        candidate = candidate & np.all(np.isfinite(dirs), axis=1)
        x, v, ok = self.trace_out(np.where(candidate[:, None], dirs, np.nan))
        with np.errstate(invalid="ignore"):
            rel = P - x
            lam = np.einsum("ij,ij->i", rel, v)
            miss = np.linalg.norm(rel - lam[:, None] * v, axis=1)
            return candidate & ok & (lam >= 0) & (miss <= 1e-9 * (1.0 + np.abs(lam)))

    def _scan_phi(self, pa, pe, c, n_grid: int = 256, n_bisect: int = 60):
        """Fallback: bracket the roots of the 2-D residual on a grid of ray angles, take the bracket closest to
        the point's own angle, bisect. NaN where no bracket exists (no ray reaches the point)."""
        grid = np.linspace(0.0, np.pi, n_grid + 1)

        def residual(ph, pa_, pe_):
            with np.errstate(invalid="ignore", divide="ignore"):
                x2, d2, ok = self._trace([np.cos(ph), np.sin(ph)], [c, 0.0])
                res = d2[0] * (pe_ - x2[1]) - d2[1] * (pa_ - x2[0])
                lam = d2[0] * (pa_ - x2[0]) + d2[1] * (pe_ - x2[1])
            return np.where(ok & (lam > 0), res, np.nan)

        m = pa.size
        R = residual(np.broadcast_to(grid, (m, grid.size)).ravel(), np.repeat(pa, grid.size),
                     np.repeat(pe, grid.size)).reshape(m, -1)
        with np.errstate(invalid="ignore"):
            br = np.isfinite(R[:, :-1]) & np.isfinite(R[:, 1:]) & (np.sign(R[:, :-1]) != np.sign(R[:, 1:]))
        mid = 0.5 * (grid[:-1] + grid[1:])
        dist = np.where(br, np.abs(mid[None, :] - np.arctan2(pe, pa)[:, None]), np.inf)
        j = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(m), j])
        lo, hi = grid[j], grid[j + 1]
        flo = R[np.arange(m), j]
        for _ in range(n_bisect):
            md = 0.5 * (lo + hi)
            fm = residual(md, pa, pe)
            same = np.sign(fm) == np.sign(flo)
            lo = np.where(same, md, lo)
            flo = np.where(same, fm, flo)
            hi = np.where(same, hi, md)
        return np.where(found, 0.5 * (lo + hi), np.nan)

    def solve_in_jacobian(self, points: np.ndarray):
        """`solve_in` plus exact derivatives by the implicit function theorem on the 3-D trace.

        The traced ray must pass through the point: R(v, centre, P) = Eᵀ[(P - x2) - ((P - x2)·d2) d2] = 0 with
        E two unit vectors normal to the outgoing direction d2. Forward-mode duals give dR/dv (in the tangent
        plane of v) and dR/dcentre exactly. Returns (dirs (N,3), valid (N,), d dirs/d point (N,3,3),
        d dirs/d params (N,3,3)) with params (centre_x, centre_y, centre_z); NaN rows where invalid.
        """
        P = np.asarray(points, float).reshape(-1, 3)
        dirs, valid = self.solve_in(P)
        N = P.shape[0]
        b1, b2 = _perp_basis(np.where(valid[:, None], dirs, [0.0, 0.0, 1.0]))
        K = 5  # tangents: alpha, beta (direction), centre x, y, z
        d = []
        for i in range(3):
            der = np.zeros((N, K))
            der[:, 0], der[:, 1] = b1[:, i], b2[:, i]
            d.append(Dual(np.where(valid, dirs[:, i], 0.0), der))
        C = [Dual.seed(self.centre[i], N, K, 2 + i) for i in range(3)]
        with np.errstate(invalid="ignore", divide="ignore"):
            x2, d2, _ = self._trace(d, C, _dual.sqrt)
            v2 = np.stack([a.val for a in d2], axis=1)
            e1, e2 = _perp_basis(np.where(valid[:, None], v2, [0.0, 0.0, 1.0]))
            rel = [P[:, i] - x2[i] for i in range(3)]
            lam = _dot(rel, d2)
            R = []
            for e in (e1, e2):
                R.append(_dot([e[:, i] for i in range(3)], rel) - lam * _dot([e[:, i] for i in range(3)], d2))
            M = np.stack([R[0].der[:, :2], R[1].der[:, :2]], axis=1)  # (N,2,2) dR/d(alpha,beta)
            Minv = np.linalg.inv(np.where(valid[:, None, None], M, np.eye(2)))
            E = np.stack([e1, e2], axis=1)                               # (N,2,3) = dR/dP
            RC = np.stack([R[0].der[:, 2:], R[1].der[:, 2:]], axis=1)    # (N,2,3) dR/dcentre
            B = np.stack([b1, b2], axis=2)                               # (N,3,2)
            J_P = -np.einsum("nij,njk,nkl->nil", B, Minv, E)
            J_C = -np.einsum("nij,njk,nkl->nil", B, Minv, RC)
        J_P[~valid] = np.nan
        J_C[~valid] = np.nan
        return dirs, valid, J_P, J_C

    # -- serialization
    @classmethod
    def example(cls) -> "DomePort":
        """A typical instance (10 cm borosilicate dome, decentred by a few mm) for tests and docs."""
        return cls([0.001, -0.0005, 0.002], 0.05, 0.007, 1.4734, 1.34)

    def paraxial_magnification(self) -> float:
        """A dome centred on the projection centre does not change the focal length."""
        return 1.0

    def describe(self) -> str:
        c = self.centre * 1e3
        return (f"dome port, inner radius {self.inner_radius * 1e3:g} mm, {self.thickness * 1e3:g} mm glass "
                f"n={self.glass_index:g}, centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) mm, "
                f"water n={self.outer_index:.4g}")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "centre": self.centre.tolist(), "inner_radius": self.inner_radius,
                "thickness": self.thickness, "glass_index": self.glass_index, "outer_index": self.outer_index,
                "inner_index": self.inner_index}

    @classmethod
    def from_dict(cls, d: dict, source: str = "housing") -> "DomePort":
        if not isinstance(d, dict):
            raise HousingError(f"{source}: a dome port must be a mapping, got {type(d).__name__}")
        if d.get("kind", "dome") != "dome":
            raise HousingError(f"{source}: kind is {d.get('kind')!r}, expected 'dome'")
        for k in ("centre", "inner_radius", "thickness", "glass_index", "outer_index"):
            if k not in d:
                raise HousingError(f"{source}: dome port is missing field {k!r}")
        try:
            return cls(d["centre"], d["inner_radius"], d["thickness"], d["glass_index"], d["outer_index"],
                       d.get("inner_index", 1.0))
        except HousingError as e:
            raise HousingError(f"{source}: {e}") from None

    def __eq__(self, other):
        return isinstance(other, DomePort) and self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(repr(self.to_dict()))

    def __repr__(self):
        return (f"DomePort(centre={self.centre.tolist()}, inner_radius={self.inner_radius}, "
                f"thickness={self.thickness}, glass_index={self.glass_index}, outer_index={self.outer_index}, "
                f"inner_index={self.inner_index})")


def _float(name, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise HousingError(f"{name} must be a number (m), got {v!r}") from None
    if not math.isfinite(v):
        raise HousingError(f"{name} must be finite, got {v!r}")
    return v


def _snell_2d(dx, dy, ddx, ddy, mx, my, dmx, dmy, mu):
    """2-D vector Snell (unit direction d, unit normal m along travel, mu = n1/n2) with derivatives; NaN on TIR."""
    ci = dx * mx + dy * my
    dci = ddx * mx + ddy * my + dx * dmx + dy * dmy
    sq = np.sqrt(1.0 - mu * mu * (1.0 - ci * ci))
    g = sq - mu * ci
    dg = mu * mu * ci * dci / sq - mu * dci
    return (mu * dx + g * mx, mu * dy + g * my, mu * ddx + dg * mx + g * dmx, mu * ddy + dg * my + g * dmy)


def _perp_basis(v: np.ndarray):
    """Two unit vectors (N,3) normal to the unit vectors v (N,3) and to each other."""
    e = np.where((np.abs(v[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    t1 = e - np.einsum("ij,ij->i", e, v)[:, None] * v
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(v, t1)
