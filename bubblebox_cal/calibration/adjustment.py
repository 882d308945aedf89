"""One bundle adjustment for every calibration workflow: lens intrinsics, housing parameters, camera poses in the
rig and target poses, any subset estimated, the rest held fixed. Cost: reprojection error (px) through the full
camera model (refraction included).

Frames: the rig frame is the frame of the reference camera (`fixed_pose_camera`, default the first camera)
unless its pose is estimated too. Each frame index `f` has one target pose `rig_from_target[f]` shared by every
camera that saw the target in that frame (synchronized images). Poses are parametrized as rotation vector (rad)
+ translation (m); housings through their own `param_names` / `apply_update` (a delta from the start values).
A flat interface can be shared by several cameras (`Estimate.shared_interfaces`): one plane in the rig frame
(normal, distance from the rig origin, the layer thicknesses), seen by each tied camera through its own pose.

The Jacobian is sparse (each residual depends on one camera's blocks and one target pose) and analytic
(`local_jacobian`: the lens's and housing's exact derivatives, chained through the poses and the solver's own
coordinates in `solver_jacobian`); `jacobian` (central differences) exists only to test it.

Domains. A trial step that leaves a parameter's domain (a negative thickness or distance, a negative focal
length) is never an exception: the residual vector there is a large, finite penalty that grows with the
violation (`_out_of_domain_residuals`), so the trust-region solver rejects the step and shortens it. A point
whose projection fails costs, per coordinate, max(INVALID_RESIDUAL_PX, 2 x the largest valid residual at the
start of the solve) (`_fill_invalid`, fixed for the solve): every state where projections fail costs more than
the start would with them valid, and the solver only accepts cost decreases, so it can never prefer a state
where (all, or more) projections fail — as it did with a fixed 100 px when the start's residuals exceeded it.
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
from bubblebox_cal.geometry.housings.flat import FlatPort, tangent_basis
from bubblebox_core.errors import InputError
from bubblebox_core.residuals import rms_px as _rms_px

INVALID_RESIDUAL_PX = 100.0          # least cost (px per coordinate) of a failed projection (see `_fill_invalid`)
DOMAIN_PENALTY_PX = 1.0e6            # residual scale of a parameter vector outside its domain
FOCAL_NAMES = ("f", "fx", "fy")      # lens parameters that must stay > 0
DENSE_MAX_PARAMS = 120               # up to this many parameters the trust-region steps are exact (dense SVD):
                                     # LSMR's inexact steps crawl along weak directions (a far port distance)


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
    # flat interfaces shared by several cameras: {group name: (cameras, free parameter names)}; the cameras'
    # own housings give the layers/indices (they must agree) and the first camera's housing the start plane
    shared_interfaces: Mapping[str, tuple[Sequence[str], Sequence[str]]] = dataclasses.field(default_factory=dict)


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
    values: list[float] = dataclasses.field(default_factory=list)   # absolute estimates (parameter order)
    starts: list[float] = dataclasses.field(default_factory=list)   # absolute start values (parameter order)
    loss: str = "linear"
    f_scale_px: float = 1.0
    robust_cost: float = float("nan")   # the solver's robust cost (sum of loss(r^2)/2 scaled), at the solution
    n_rejected_steps: int = 0           # trial steps outside a parameter's domain, turned back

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
        self._setup_interfaces()
        self._build_layout()
        self.n_rejected_steps = 0

    # -- flat interfaces shared by several cameras
    def _setup_interfaces(self):
        """Start plane of each shared interface in the rig frame, from its first camera's housing."""
        self.interfaces = {}
        self.tied = {}
        for key, (cams, free) in dict(self.estimate.shared_interfaces).items():
            cams = list(cams)
            if len(cams) < 2:
                raise InputError(f"shared interface {key}: tie two or more cameras, got {cams}")
            for c in cams:
                if c not in self.cameras0:
                    raise InputError(f"shared interface {key}: no camera {c!r} (cameras: {self.names})")
                if c in self.tied:
                    raise InputError(f"camera {c} is tied to two interfaces ({self.tied[c]} and {key})")
                if c in (self.estimate.housing or {}) and self.estimate.housing.get(c):
                    raise InputError(f"camera {c}: its housing is tied ({key}); estimate interface[{key}].* "
                                     f"instead of housing[{c}].*")
            hs = [self.cameras0[c].housing for c in cams]
            bad = [c for c, h in zip(cams, hs) if not isinstance(h, FlatPort)]
            if bad:
                raise InputError(f"shared interface {key}: cameras {bad} have no flat port "
                                 f"({[getattr(self.cameras0[c].housing, 'kind', None) for c in bad]}); only flat "
                                 "interfaces can be shared")
            h0 = hs[0]
            for c, h in zip(cams[1:], hs[1:]):
                same = (len(h.layers) == len(h0.layers) and abs(h.outer_index - h0.outer_index) < 1e-9
                        and abs(h.inner_index - h0.inner_index) < 1e-9
                        and all(abs(a[1] - b[1]) < 1e-9 for a, b in zip(h.layers, h0.layers)))
                if not same:
                    raise InputError(f"shared interface {key}: the housings of {cams[0]} ({h0.describe()}) and "
                                     f"{c} ({h.describe()}) are not the same interface (layer count and indices "
                                     "must agree); give them the same layer stack or do not tie them")
            pnames = h0.param_names
            bad = [n for n in free if n not in pnames]
            if bad:
                raise InputError(f"interface[{key}] has no parameters {bad}; it has {list(pnames)}")
            T = self.rig_from_camera0[cams[0]]
            n_rig = T[:3, :3] @ h0.normal
            d_rig = h0.distance + float(n_rig @ T[:3, 3])
            self.interfaces[key] = {"cameras": cams, "normal": n_rig, "distance": d_rig,
                                    "thickness": np.array([t for t, _ in h0.layers]), "template": h0,
                                    "free": tuple(free)}
            for c in cams:
                self.tied[c] = key

    def interface_at(self, x, key) -> tuple[np.ndarray, float, np.ndarray]:
        """(unit normal in the rig frame, distance of the first surface from the rig origin (m), thicknesses)."""
        it = self.interfaces[key]
        n, d, th = it["normal"], it["distance"], it["thickness"].copy()
        b = self._interface_block.get(key)
        if b is not None:
            delta = dict(zip(b.names, x[b.start:b.stop]))
            t1, t2 = tangent_basis(n)
            w = delta.get("normal_a", 0.0) * t1 + delta.get("normal_b", 0.0) * t2
            a = float(np.linalg.norm(w))
            if a > 0:
                n = np.cos(a) * n + np.sin(a) * w / a
                n = n / np.linalg.norm(n)
            d = d + delta.get("distance", 0.0)
            for i in range(th.size):
                th[i] += delta.get(f"thickness_{i}", 0.0)
        return n, d, th

    def _tied_housing(self, key, n_rig, d_rig, th, T):
        h0 = self.interfaces[key]["template"]
        n_c = T[:3, :3].T @ n_rig
        return FlatPort(n_c / np.linalg.norm(n_c), d_rig - float(n_rig @ T[:3, 3]),
                        [(t, idx) for t, (_, idx) in zip(th, h0.layers)], h0.outer_index, h0.inner_index)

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
        for key, it in self.interfaces.items():
            if it["free"]:
                blocks.append(Block("interface", key, tuple(it["free"]), k))
                x0 += [0.0] * len(it["free"])
                k += len(it["free"])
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
        self._interface_block = {b.key: b for b in blocks if b.kind == "interface"}

    # -- model from a parameter vector
    def cameras_at(self, x, cam_poses=None) -> dict[str, Camera]:
        """The cameras at `x`; raises HousingError / LensModelError where `x` is outside a domain (the solver's
        residuals turn that into a rejected step)."""
        out = {}
        planes = {key: self.interface_at(x, key) for key in self.interfaces}
        if planes:
            cam_poses = cam_poses or self.camera_poses_at(x)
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
            if c in self.tied:
                housing = self._tied_housing(self.tied[c], *planes[self.tied[c]], cam_poses[c])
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
        cam_poses = cam_poses or self.camera_poses_at(x)
        cams = cams or self.cameras_at(x, cam_poses)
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

    def n_residuals(self) -> int:
        return sum(2 * len(o["frame_idx"]) for o in self.obs.values())

    def domain_violation(self, x) -> float:
        """0 inside every parameter's domain, else > 0 and growing with the distance outside it (focal lengths
        > 0, flat-port distances > 0 and thicknesses >= 0, as start + delta)."""
        v = 0.0
        for c, b in self._lens_block.items():
            for i, (n, val) in enumerate(zip(b.names, x[b.start:b.stop])):
                if n in FOCAL_NAMES and not val > 0:
                    v += 1.0 + abs(float(val)) / max(abs(float(self.x0[b.start + i])), 1e-12)
        for c, b in self._housing_block.items():
            h = self.cameras0[c].housing
            if isinstance(h, FlatPort):
                for n, dv in zip(b.names, x[b.start:b.stop]):
                    if n == "distance" and not h.distance + dv > 0:
                        v += 1.0 + abs(h.distance + dv) / h.distance
                    elif n.startswith("thickness_"):
                        t0 = h.layers[int(n.split("_")[1])][0]
                        if t0 + dv < 0:
                            v += 1.0 + abs(t0 + dv) / max(t0, 1e-6)
        for key, b in self._interface_block.items():
            _, d, th = self.interface_at(x, key)
            if np.any(th < 0):
                v += 1.0 + float(-th[th < 0].sum()) / max(float(self.interfaces[key]["thickness"].max()), 1e-6)
        return v

    def _out_of_domain_residuals(self, violation: float) -> np.ndarray:
        """Large, finite, growing with the violation: a cost no in-domain state can exceed (the solver rejects
        the step and shortens it)."""
        return np.full(self.n_residuals(), DOMAIN_PENALTY_PX * (1.0 + violation))

    def residual_vector(self, x) -> np.ndarray:
        """Residuals (px) for the solver: failed projections filled by `_fill_invalid`, a state outside a
        parameter's domain by `_out_of_domain_residuals` (never an exception)."""
        from bubblebox_cal.geometry.housings.base import HousingError
        from bubblebox_cal.geometry.lenses.models import LensModelError

        v = self.domain_violation(x)
        if v == 0.0:
            try:
                per_cam = self._camera_residuals(x)
            except (HousingError, LensModelError, FloatingPointError):
                v = 1.0
        if v > 0.0:
            self.n_rejected_steps += 1
            return self._out_of_domain_residuals(v)
        return _fill_invalid(list(per_cam.values()), getattr(self, "_fill", INVALID_RESIDUAL_PX))

    def sparsity(self) -> sp.csr_matrix:
        rows, cols = [], []
        r0 = 0
        for c, o in self.obs.items():
            m = len(o["frame_idx"])
            res_rows = r0 + np.arange(2 * m)
            for b in (self._lens_block.get(c), self._housing_block.get(c), self._pose_block.get(c),
                      self._interface_block.get(self.tied.get(c))):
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
        self.loss, self.f_scale_px = loss, f_scale_px
        self._fill = INVALID_RESIDUAL_PX
        try:
            r0 = np.concatenate([r.reshape(-1) for r in self._camera_residuals(self.x0).values()])
            if np.isfinite(r0).any():
                self._fill = max(INVALID_RESIDUAL_PX, 2.0 * float(np.max(np.abs(r0[np.isfinite(r0)]))))
        except (ValueError, FloatingPointError):  # an invalid start surfaces below with its own message
            pass
        n_res = self.n_residuals()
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
                small = self.x0.size <= DENSE_MAX_PARAMS
                res = least_squares(fun, self.x0,
                                    jac=(lambda x: self.solver_jacobian(x).toarray()) if small else self.solver_jacobian,
                                    method="trf", loss=loss, f_scale=f_scale_px, x_scale="jac", max_nfev=max_nfev,
                                    ftol=1e-9, xtol=1e-9, gtol=1e-9, tr_solver="exact" if small else "lsmr",
                                    verbose=verbose)
            x = res.x
        return self._result(x, res)

    def _result(self, x, res) -> AdjustmentResult:
        per_cam = self._camera_residuals(x)
        allr = np.concatenate([r for r in per_cam.values()]) if per_cam else np.zeros((0, 2))
        ok = np.all(np.isfinite(allr), axis=1)
        n_invalid = int((~ok).sum())
        rms = _rms_px(allr)   # the project's one RMS definition: plain least squares, robust loss or not
        view_rms = {}
        for c, o in self.obs.items():
            r0 = 0
            for (cam, f, n) in o["view"]:
                view_rms[(cam, f)] = _rms_px(per_cam[c][r0:r0 + n])
                r0 += n
        cov, std, deficient = self._covariance(x, ok, allr)
        return AdjustmentResult(
            cameras=self.cameras_at(x), rig_from_camera=self.camera_poses_at(x),
            rig_from_target=self.target_poses_at(x), residuals=per_cam, view_rms=view_rms, rms_px=rms,
            n_invalid=n_invalid, parameter_names=self.parameter_names, x=x, std=std, covariance=cov,
            rank_deficient=deficient, cost=float(res.cost) if res is not None else 0.0,
            nfev=int(res.nfev) if res is not None else 0,
            status=res.message if res is not None else "nothing to estimate",
            values=self.absolute_values(x), starts=self.absolute_values(self.x0),
            loss=getattr(self, "loss", "linear"), f_scale_px=getattr(self, "f_scale_px", 1.0),
            robust_cost=float(res.cost) if res is not None else 0.0, n_rejected_steps=self.n_rejected_steps)

    def absolute_values(self, x) -> list[float]:
        """Every parameter's absolute value at `x` (parameter order): lens parameters and poses as they are;
        housing distances / thicknesses / dome centres in metres; a flat port's `normal_a`, `normal_b` as the
        normal's tilt (rad) towards +x and +y of its frame (camera, or rig for a shared interface): the
        rotation vector taking +z onto the normal, so n ~ (normal_a, normal_b, 1) for small tilts."""
        cams = self.cameras_at(x)
        out = []
        for b in self.blocks:
            if b.kind in ("lens", "camera_pose", "target_pose"):
                out += [float(v) for v in x[b.start:b.stop]]
            elif b.kind == "housing":
                out += [housing_value(cams[b.key].housing, n) for n in b.names]
            else:
                n, d, th = self.interface_at(x, b.key)
                out += [_plane_value(n, d, th, name) for name in b.names]
        return out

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
        cam_poses = self.camera_poses_at(x)
        cams = self.cameras_at(x, cam_poses)
        R, t = self._target_rt(x)
        planes = {key: self.interface_at(x, key) for key in self.interfaces}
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
            key = self.tied.get(c)
            if key is not None:  # the housing follows the shared plane and this camera's pose
                nl = len(cams[c].lens.param_names)
                Jh = Jpar[:, :, nl:nl + len(cams[c].housing.param_names)]
                n_rig, _, _ = planes[key]
                Bk = np.stack(tangent_basis(cams[c].housing.normal))  # (2, 3) local angle axes
                bi = self._interface_block.get(key)
                if bi is not None:
                    M = self._interface_chain(x, key, bi, T, Bk, solver_housing)
                    put(bi.start, np.einsum("nik,kj->nij", Jh, M))
            if b is not None:
                D = np.concatenate([np.einsum("nij,njk->nik", JpRcT, _skew(Y - T[:3, 3])), -JpRcT], axis=2)
                if key is not None:
                    P = np.zeros((Jh.shape[2], 6))
                    P[:2, :3] = Bk @ Rc.T @ _skew(n_rig[None])[0]   # n_c = Rc^T exp(-[w]) n_rig
                    P[2, 3:] = -n_rig                                # distance_c = d_rig - n_rig . t_c
                    D = D + np.einsum("nik,kj->nij", Jh, P)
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


    def _interface_chain(self, x, key, b, T, Bk, solver_housing):
        """d (camera's local housing parameters) / d (the interface block's parameters), (K, len(b.names))."""
        it = self.interfaces[key]
        n_rig, d_rig, th = self.interface_at(x, key)
        if solver_housing:  # the solver holds a delta (exponential map) from the start normal
            delta = dict(zip(b.names, x[b.start:b.stop]))
            w = np.array([delta.get("normal_a", 0.0), delta.get("normal_b", 0.0)])
            start = FlatPort(it["normal"], max(it["distance"], 1e-9), [], 1.0)
            U = start.update_jacobian(np.array([w[0], w[1], 0.0]))[:2, :2]
            Dn = np.stack(tangent_basis(n_rig), axis=1) @ U     # d n_rig / d (a, b)   (3, 2)
        else:
            Dn = np.stack(tangent_basis(n_rig), axis=1)
        K = 3 + th.size
        full = np.zeros((K, 3 + th.size))
        full[:2, :2] = Bk @ T[:3, :3].T @ Dn
        full[2, :2] = -T[:3, 3] @ Dn
        full[2, 2] = 1.0
        full[3:, 3:] = np.eye(th.size)
        order = ["normal_a", "normal_b", "distance"] + [f"thickness_{i}" for i in range(th.size)]
        return full[:, [order.index(n) for n in b.names]]


def housing_value(h, name: str) -> float:
    """Absolute value of housing parameter `name` (see `Adjustment.absolute_values`)."""
    if isinstance(h, FlatPort):
        return _plane_value(h.normal, h.distance, np.array([t for t, _ in h.layers]), name)
    if name.startswith("centre_"):
        return float(np.asarray(h.centre)["xyz".index(name[-1])])
    raise InputError(f"housing {h.kind} has no parameter {name!r}")


def _plane_value(n, d, th, name: str) -> float:
    if name in ("normal_a", "normal_b"):
        n = np.asarray(n, float)
        s = float(np.hypot(n[0], n[1]))
        theta = float(np.arctan2(s, n[2]))
        u = n[:2] / s if s > 0 else np.zeros(2)
        return float(theta * u[0 if name == "normal_a" else 1])
    if name == "distance":
        return float(d)
    return float(th[int(name.split("_")[1])])


def _fill_invalid(parts, fill: float) -> np.ndarray:
    """Flatten per-camera residuals, a failed projection costing `fill` px per coordinate (see the module
    docstring for the rule that sets it once per solve)."""
    if not parts:
        return np.zeros(0)
    allr = np.concatenate(parts)
    return np.where(np.isfinite(allr), allr, fill).reshape(-1)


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
