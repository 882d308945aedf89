"""One bundle adjustment for every calibration workflow: lens intrinsics, housing parameters, camera poses in the
rig and target poses, any subset estimated, the rest held fixed. Cost: reprojection error (px) through the full
camera model (refraction included).

Frames: the rig frame is the frame of the reference camera (`fixed_pose_camera`, default the first camera)
unless its pose is estimated too. Each frame index `f` has one target pose `rig_from_target[f]` shared by every
camera that saw the target in that frame (synchronized images). Poses are parametrized as rotation vector (rad)
+ translation (m); housings through their own `param_names` / `apply_update` (a delta from the start values).

The Jacobian is sparse (each residual depends on one camera's blocks and one target pose); it is evaluated by
finite differences grouped through `jac_sparsity` (a handful of residual evaluations per iteration).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_core.errors import InputError

INVALID_RESIDUAL_PX = 100.0


@dataclasses.dataclass(frozen=True)
class View:
    """One image: `camera` saw target points `object_points` (n,3, target frame, m) at `pixels` (n,2).

    Views of different cameras with the same `frame` were exposed together (the target did not move).
    """
    camera: str
    frame: int
    object_points: np.ndarray
    pixels: np.ndarray
    ids: np.ndarray | None = None

    def __post_init__(self):
        P = np.asarray(self.object_points, float).reshape(-1, 3)
        u = np.asarray(self.pixels, float).reshape(-1, 2)
        if P.shape[0] != u.shape[0]:
            raise InputError(f"view {self.camera}/{self.frame}: {P.shape[0]} object points but {u.shape[0]} pixels")
        object.__setattr__(self, "object_points", P)
        object.__setattr__(self, "pixels", u)


@dataclasses.dataclass
class Estimate:
    """What to estimate. Lens params and housing params by name (see LensModel.param_names and the housing's
    param_names); `None` means none for that camera."""
    lens: Mapping[str, Sequence[str]] = dataclasses.field(default_factory=dict)
    housing: Mapping[str, Sequence[str]] = dataclasses.field(default_factory=dict)
    camera_poses: Sequence[str] = ()
    target_poses: bool = True


@dataclasses.dataclass
class Block:
    kind: str          # "lens" | "housing" | "camera_pose" | "target_pose"
    key: object        # camera name or frame index
    names: tuple[str, ...]
    start: int

    @property
    def stop(self) -> int:
        return self.start + len(self.names)


@dataclasses.dataclass
class AdjustmentResult:
    cameras: dict[str, Camera]
    rig_from_camera: dict[str, np.ndarray]
    rig_from_target: dict[int, np.ndarray]
    residuals: dict[str, np.ndarray]          # per camera (M_c, 2) px, NaN where the projection failed
    view_rms: dict[tuple[str, int], float]
    rms_px: float
    n_invalid: int
    parameter_names: list[str]
    x: np.ndarray
    std: np.ndarray                           # standard deviation of every parameter (same order)
    covariance: np.ndarray
    rank_deficient: list[str]                 # parameters the data does not determine
    cost: float
    nfev: int
    status: str

    def std_of(self, block_prefix: str) -> dict[str, float]:
        return {n: float(s) for n, s in zip(self.parameter_names, self.std) if n.startswith(block_prefix)}


class Adjustment:
    """Set up once, then `solve()`. See the module docstring."""

    def __init__(self, cameras: Mapping[str, Camera], views: Sequence[View],
                 rig_from_camera: Mapping[str, np.ndarray], rig_from_target: Mapping[int, np.ndarray],
                 estimate: Estimate):
        self.names = list(cameras)
        self.cameras0 = dict(cameras)
        self.rig_from_camera0 = {k: np.asarray(rig_from_camera[k], float) for k in self.names}
        self.frames = sorted({v.frame for v in views})
        missing = [f for f in self.frames if f not in rig_from_target]
        if missing:
            raise InputError(f"no starting target pose for frames {missing[:10]}")
        self.rig_from_target0 = {f: np.asarray(rig_from_target[f], float) for f in self.frames}
        self.estimate = estimate
        # observations grouped per camera
        self.obs = {}
        for c in self.names:
            vs = [v for v in views if v.camera == c]
            if not vs:
                continue
            frame_pos = {f: i for i, f in enumerate(self.frames)}
            self.obs[c] = {
                "frame_idx": np.concatenate([np.full(len(v.pixels), frame_pos[v.frame]) for v in vs]),
                "X": np.concatenate([v.object_points for v in vs]),
                "uv": np.concatenate([v.pixels for v in vs]),
                "view": [(v.camera, v.frame, len(v.pixels)) for v in vs],
            }
        unknown = [v.camera for v in views if v.camera not in self.cameras0]
        if unknown:
            raise InputError(f"views reference unknown cameras {sorted(set(unknown))}")
        self._build_layout()

    # -- parameter layout
    def _build_layout(self):
        blocks, x0, k = [], [], 0
        for c in self.names:
            cam = self.cameras0[c]
            lens_names = tuple(self.estimate.lens.get(c) or ())
            bad = [n for n in lens_names if n not in cam.lens.param_names]
            if bad:
                raise InputError(f"camera {c}: lens {cam.lens.name} has no parameters {bad}; "
                                 f"it has {cam.lens.param_names}")
            if lens_names:
                blocks.append(Block("lens", c, lens_names, k))
                x0 += [cam.lens.params[cam.lens.param_names.index(n)] for n in lens_names]
                k += len(lens_names)
            h_names = tuple(self.estimate.housing.get(c) or ())
            if h_names:
                if cam.housing is None:
                    raise InputError(f"camera {c} has no housing; cannot estimate {list(h_names)}")
                bad = [n for n in h_names if n not in cam.housing.param_names]
                if bad:
                    raise InputError(f"camera {c}: housing has no parameters {bad}; it has "
                                     f"{cam.housing.param_names}")
                blocks.append(Block("housing", c, h_names, k))
                x0 += [0.0] * len(h_names)
                k += len(h_names)
            if c in self.estimate.camera_poses:
                blocks.append(Block("camera_pose", c, ("rx", "ry", "rz", "tx", "ty", "tz"), k))
                r, t = poses.rt_from_matrix(self.rig_from_camera0[c])
                x0 += list(r) + list(t)
                k += 6
        if self.estimate.target_poses:
            for f in self.frames:
                blocks.append(Block("target_pose", f, ("rx", "ry", "rz", "tx", "ty", "tz"), k))
                r, t = poses.rt_from_matrix(self.rig_from_target0[f])
                x0 += list(r) + list(t)
                k += 6
        self.blocks = blocks
        self.x0 = np.asarray(x0, float)
        self.parameter_names = [f"{b.kind}[{b.key}].{n}" for b in blocks for n in b.names]
        self._lens_block = {b.key: b for b in blocks if b.kind == "lens"}
        self._housing_block = {b.key: b for b in blocks if b.kind == "housing"}
        self._pose_block = {b.key: b for b in blocks if b.kind == "camera_pose"}
        self._target_block = {b.key: b for b in blocks if b.kind == "target_pose"}

    # -- model from a parameter vector
    def cameras_at(self, x) -> dict[str, Camera]:
        out = {}
        for c in self.names:
            cam = self.cameras0[c]
            lens, housing = cam.lens, cam.housing
            b = self._lens_block.get(c)
            if b is not None:
                p = lens.params.copy()
                for n, v in zip(b.names, x[b.start:b.stop]):
                    p[lens.param_names.index(n)] = v
                lens = lens.with_params(p)
            b = self._housing_block.get(c)
            if b is not None:
                delta = np.zeros(len(housing.param_names))
                for n, v in zip(b.names, x[b.start:b.stop]):
                    delta[housing.param_names.index(n)] = v
                housing = housing.apply_update(delta)
            out[c] = Camera(lens, housing)
        return out

    def camera_poses_at(self, x) -> dict[str, np.ndarray]:
        out = {}
        for c in self.names:
            b = self._pose_block.get(c)
            out[c] = (poses.matrix_from_rt(x[b.start:b.start + 3], x[b.start + 3:b.stop]) if b is not None
                      else self.rig_from_camera0[c])
        return out

    def _target_rt(self, x):
        if not self.estimate.target_poses:
            T = np.stack([self.rig_from_target0[f] for f in self.frames])
            return T[:, :3, :3], T[:, :3, 3]
        i0 = self._target_block[self.frames[0]].start
        blk = x[i0:i0 + 6 * len(self.frames)].reshape(-1, 6)
        return Rotation.from_rotvec(blk[:, :3]).as_matrix(), blk[:, 3:]

    def target_poses_at(self, x) -> dict[int, np.ndarray]:
        R, t = self._target_rt(x)
        out = {}
        for i, f in enumerate(self.frames):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[i], t[i]
            out[f] = T
        return out

    # -- residuals
    def _camera_residuals(self, x, cams=None, cam_poses=None, target_rt=None):
        cams = cams or self.cameras_at(x)
        cam_poses = cam_poses or self.camera_poses_at(x)
        R, t = target_rt if target_rt is not None else self._target_rt(x)
        out = {}
        for c, o in self.obs.items():
            fi = o["frame_idx"]
            Xr = np.einsum("nij,nj->ni", R[fi], o["X"]) + t[fi]
            T = cam_poses[c]
            Xc = (Xr - T[:3, 3]) @ T[:3, :3]  # camera_from_rig applied
            px, valid = cams[c].project_valid(Xc, check_image=False)
            r = px - o["uv"]
            r[~valid] = np.nan
            out[c] = r
        return out

    def residual_vector(self, x) -> np.ndarray:
        parts = []
        for r in self._camera_residuals(x).values():
            r = np.where(np.isnan(r), INVALID_RESIDUAL_PX, r)
            parts.append(r.reshape(-1))
        return np.concatenate(parts) if parts else np.zeros(0)

    def sparsity(self) -> sp.csr_matrix:
        rows, cols = [], []
        r0 = 0
        for c, o in self.obs.items():
            m = len(o["frame_idx"])
            res_rows = r0 + np.arange(2 * m)
            for b in (self._lens_block.get(c), self._housing_block.get(c), self._pose_block.get(c)):
                if b is None:
                    continue
                rr, cc = np.meshgrid(res_rows, np.arange(b.start, b.stop), indexing="ij")
                rows.append(rr.ravel())
                cols.append(cc.ravel())
            if self.estimate.target_poses:
                starts = np.array([self._target_block[f].start for f in self.frames])[o["frame_idx"]]
                rr = np.repeat(res_rows, 6)
                cc = (np.repeat(starts, 2)[:, None] + np.arange(6)[None, :]).ravel()
                rows.append(rr)
                cols.append(cc)
            r0 += 2 * m
        rows = np.concatenate(rows) if rows else np.zeros(0, int)
        cols = np.concatenate(cols) if cols else np.zeros(0, int)
        return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(r0, self.x0.size))

    # -- solve
    def solve(self, *, loss: str = "soft_l1", f_scale_px: float = 1.0, max_nfev: int | None = None,
              verbose: int = 0, progress=None) -> AdjustmentResult:
        """`progress`: an object with `update(n)` (bubblebox_core.progress), told of every residual evaluation."""
        n_res = sum(2 * len(o["frame_idx"]) for o in self.obs.values())
        if n_res < self.x0.size:
            raise InputError(f"{n_res} residuals cannot determine {self.x0.size} parameters: too few views")
        if self.x0.size == 0:
            x = self.x0
            res = None
        else:
            # one BLAS thread: LSMR's work is level-1 BLAS on vectors of 1e4-1e5 residuals, where threads only
            # add synchronization (3-4x the CPU time on a loaded 2-core machine, measured)
            with threadpool_limits(limits=1, user_api="blas"):
                fun = self.residual_vector
                if progress is not None:
                    def fun(x):
                        progress.update(1)
                        return self.residual_vector(x)
                res = least_squares(fun, self.x0, jac=self.solver_jacobian, method="trf",
                                    loss=loss, f_scale=f_scale_px, x_scale="jac", max_nfev=max_nfev,
                                    ftol=1e-9, xtol=1e-9, gtol=1e-9, tr_solver="lsmr", verbose=verbose)
            x = res.x
        return self._result(x, res)

    def _result(self, x, res) -> AdjustmentResult:
        per_cam = self._camera_residuals(x)
        allr = np.concatenate([r for r in per_cam.values()]) if per_cam else np.zeros((0, 2))
        ok = np.all(np.isfinite(allr), axis=1)
        n_invalid = int((~ok).sum())
        rms = float(np.sqrt(np.mean(np.sum(allr[ok] ** 2, axis=1)))) if ok.any() else float("nan")
        view_rms = {}
        for c, o in self.obs.items():
            r0 = 0
            for (cam, f, n) in o["view"]:
                rv = per_cam[c][r0:r0 + n]
                good = np.all(np.isfinite(rv), axis=1)
                view_rms[(cam, f)] = float(np.sqrt(np.mean(np.sum(rv[good] ** 2, axis=1)))) if good.any() else np.nan
                r0 += n
        cov, std, deficient = self._covariance(x, ok, allr)
        return AdjustmentResult(
            cameras=self.cameras_at(x), rig_from_camera=self.camera_poses_at(x),
            rig_from_target=self.target_poses_at(x), residuals=per_cam, view_rms=view_rms, rms_px=rms,
            n_invalid=n_invalid, parameter_names=self.parameter_names, x=x, std=std, covariance=cov,
            rank_deficient=deficient, cost=float(res.cost) if res is not None else 0.0,
            nfev=int(res.nfev) if res is not None else 0,
            status=res.message if res is not None else "nothing to estimate")

    def _covariance(self, x, ok, allr):
        """Covariance s^2 (J^T J)^-1 at the optimum, s^2 the residual variance; flags undetermined parameters."""
        n = x.size
        if n == 0:
            return np.zeros((0, 0)), np.zeros(0), []
        J = self.local_jacobian(x)
        JTJ = (J.T @ J).toarray()
        m = 2 * int(ok.sum())
        dof = max(m - n, 1)
        s2 = float(np.sum(allr[ok] ** 2)) / dof
        d = np.sqrt(np.maximum(np.diag(JTJ), 1e-300))
        C = JTJ / np.outer(d, d)  # scaled to unit diagonal: conditioning independent of units
        w, V = np.linalg.eigh(C)
        tol = 1e-10 * max(w.max(), 1e-300)
        deficient = []
        for k in np.where(w < tol)[0]:
            j = int(np.argmax(np.abs(V[:, k])))
            deficient.append(self.parameter_names[j])
        winv = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)  # pseudo-inverse
        cov = s2 * ((V * winv) @ V.T) / np.outer(d, d)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        for name in deficient:  # undetermined: say so rather than report a small pseudo-inverse spread
            std[self.parameter_names.index(name)] = np.inf
        return cov, std, sorted(set(deficient))

    def solver_jacobian(self, x) -> sp.csr_matrix:
        """Jacobian in the solver's own coordinates: the local one with each rotation block mapped through the
        left Jacobian of SO(3) (exp(r + dr) = exp(J_l(r) dr) exp(r)) and each housing block through the
        housing's `update_jacobian` (the solver holds a delta from the starting housing). Exact: the local
        columns alone are off by ~1e-3 relative for a 2° port correction, in the weak direction where a port's
        tilt trades against the camera rotation."""
        J = self.local_jacobian(x, solver_housing=True)
        rot = [b for b in self.blocks if b.kind in ("camera_pose", "target_pose")]
        if not rot:
            return J
        n = x.size
        rows, cols, vals = [np.arange(n)], [np.arange(n)], [np.ones(n)]
        keep = np.ones(n, bool)
        for b in rot:
            keep[b.start:b.start + 3] = False
        rows[0], cols[0], vals[0] = rows[0][keep], cols[0][keep], vals[0][keep]
        for b in rot:
            L = _left_jacobian(x[b.start:b.start + 3])
            i, j = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
            rows.append(b.start + i.ravel())
            cols.append(b.start + j.ravel())
            vals.append(L.ravel())
        M = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        return (J @ M).tocsr()

    def local_jacobian(self, x, solver_housing: bool = False) -> sp.csr_matrix:
        """Exact sparse Jacobian at `x` in local coordinates: lens parameters as they are, housing parameters as
        the housing's own `apply_update` around its current value, poses as a small rotation about the rig axes
        (left-multiplied, rad) plus a translation (m). The covariance is reported in these coordinates.

        Uses Camera.project_jacobians (analytic lens and housing derivatives); rows of invalid projections are
        zero (they carry no information). With `solver_housing` the housing columns are instead derivatives with
        respect to the solver's housing deltas (chained through the housing's `update_jacobian`)."""
        cams = self.cameras_at(x)
        cam_poses = self.camera_poses_at(x)
        R, t = self._target_rt(x)
        rows, cols, vals = [], [], []
        r0 = 0
        for c, o in self.obs.items():
            fi = o["frame_idx"]
            RX = np.einsum("nij,nj->ni", R[fi], o["X"])
            Y = RX + t[fi]
            T = cam_poses[c]
            Rc = T[:3, :3]
            Xc = (Y - T[:3, 3]) @ Rc
            # off-image projections keep their rows: the residuals keep them too (check_image=False), and a
            # zero row beside a non-zero residual is a wrong gradient
            _, valid, Jp, Jpar, names = cams[c].project_jacobians(Xc, check_image=False)
            Jp = np.where(valid[:, None, None], Jp, 0.0)
            Jpar = np.where(valid[:, None, None], Jpar, 0.0)
            m = len(fi)
            res_rows = r0 + np.arange(2 * m)

            def put(block_start, D):  # D (m, 2, k) -> columns block_start .. block_start + k
                k = D.shape[2]
                rows.append(np.repeat(res_rows, k))
                cols.append(np.tile(block_start + np.arange(k), 2 * m) if np.ndim(block_start) == 0
                            else (np.repeat(block_start, 2)[:, None] + np.arange(k)).ravel())
                vals.append(D.reshape(-1))

            JpRcT = np.einsum("nij,kj->nik", Jp, Rc)  # d px / d Y = Jp Rc^T  (m, 2, 3)
            b = self._lens_block.get(c)
            if b is not None:
                idx = [names.index(n) for n in b.names]
                put(b.start, Jpar[:, :, idx])
            b = self._housing_block.get(c)
            if b is not None:
                nl = len(cams[c].lens.param_names)
                hn = list(cams[c].housing.param_names)
                idx = [hn.index(n) for n in b.names]
                if solver_housing:
                    delta = np.zeros(len(hn))
                    delta[idx] = x[b.start:b.stop]
                    M = self.cameras0[c].housing.update_jacobian(delta)[:, idx]
                    put(b.start, np.einsum("nik,kj->nij", Jpar[:, :, nl:nl + len(hn)], M))
                else:
                    put(b.start, Jpar[:, :, [nl + i for i in idx]])
            b = self._pose_block.get(c)
            if b is not None:
                D = np.concatenate([np.einsum("nij,njk->nik", JpRcT, _skew(Y - T[:3, 3])), -JpRcT], axis=2)
                put(b.start, D)
            if self.estimate.target_poses:
                starts = np.array([self._target_block[f].start for f in self.frames])[fi]
                D = np.concatenate([np.einsum("nij,njk->nik", JpRcT, -_skew(RX)), JpRcT], axis=2)
                put(starts, D)
            r0 += 2 * m
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(r0, x.size))

    def jacobian(self, x, step: float = 1e-7) -> sp.csr_matrix:
        """Sparse Jacobian of the residual vector by central differences, columns grouped by the sparsity."""
        S = self.sparsity().tocsc()
        n = x.size
        groups = _column_groups(S)
        rows_all, cols_all, vals_all = [], [], []
        for g in groups:
            h = step * np.maximum(1.0, np.abs(x[g]))
            xp, xm = x.copy(), x.copy()
            xp[g] += h
            xm[g] -= h
            diff = self.residual_vector(xp) - self.residual_vector(xm)
            for j, hj in zip(g, h):
                rr = S.indices[S.indptr[j]:S.indptr[j + 1]]
                rows_all.append(rr)
                cols_all.append(np.full(rr.size, j))
                vals_all.append(diff[rr] / (2 * hj))
        return sp.csr_matrix((np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
                             shape=(S.shape[0], n))


def _left_jacobian(r: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3) at rotation vector r (3,)."""
    th = float(np.linalg.norm(r))
    K = _skew(np.asarray(r, float)[None])[0]
    if th < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * (K @ K)


def _skew(v: np.ndarray) -> np.ndarray:
    """(N,3) -> (N,3,3) cross-product matrices [v]x."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _column_groups(S: sp.csc_matrix) -> list[np.ndarray]:
    """Greedy grouping of columns with disjoint row patterns (what scipy does for jac_sparsity)."""
    n = S.shape[1]
    used_rows: list[np.ndarray] = []
    groups: list[list[int]] = []
    masks: list[np.ndarray] = []
    m = S.shape[0]
    for j in range(n):
        rr = S.indices[S.indptr[j]:S.indptr[j + 1]]
        for gi, mask in enumerate(masks):
            if not mask[rr].any():
                mask[rr] = True
                groups[gi].append(j)
                break
        else:
            mask = np.zeros(m, bool)
            mask[rr] = True
            masks.append(mask)
            groups.append([j])
    del used_rows
    return [np.asarray(g) for g in groups]
