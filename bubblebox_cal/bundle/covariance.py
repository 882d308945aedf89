"""The calibration's covariance in a bundle (`calibration_covariance`, optional): what the bundle adjustment
says about how well it knows each camera parameter, in the adjustment's local coordinates, so that the
reconstruction can put the calibration's share into every bubble's error bars.

Coordinates (those of `calibration.adjustment.Adjustment.local_jacobian`):
- `lens`: the lens parameter itself (COLMAP order names: fx, fy, cx, cy, k1, ...), pixels / unitless;
- `housing`: the housing's own `apply_update` delta around the bundle's value (a flat port's normal tilt in its
  tangent plane, rad; distance, m; ...);
- `pose`: `rig_from_camera` moved by a small rotation about the rig axes through the camera centre,
  R' = exp([r]x) R (rx, ry, rz, rad), and a translation t' = t + (tx, ty, tz) (m).
The target poses are nuisance parameters and are marginalised out (the camera block of the full covariance).
A shared interface (`interface[cam0+cam1].*`, `--tie`) has no block: the calibration carries it into the tied
cameras' `housing` parameters, correlated with their poses (`Adjustment.camera_covariance`; pass its
`AdjustmentResult.camera_covariance` to `section`), so `perturbed_rig` moves the shared plane correctly.
numpy only (the loader's dependencies): it is read on the box.
"""
from __future__ import annotations

import re

import numpy as np

from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.geometry.rig import Rig

FIELD = "calibration_covariance"
BLOCKS = ("lens", "housing", "pose")
_NAME = re.compile(r"^(lens|housing|camera_pose)\[(.+)\]\.(.+)$")
COORDINATES = ("lens: the parameter; housing: the housing's apply_update delta; pose: R' = exp([rx,ry,rz]x) R "
               "(rad, rig axes, about the camera centre), t' = t + (tx,ty,tz) (m) of rig_from_camera")


def section(parameter_names, covariance, *, source: str = "bundle-adjustment", rms_px: float | None = None,
            description: str | None = None) -> dict | None:
    """The bundle's `calibration_covariance` section from an adjustment's parameter names
    (`lens[cam0].fx`, `housing[cam1].d`, `camera_pose[cam1].rx`, `target_pose[3].tx`, ...) and covariance
    (same order). Target poses are dropped (marginalised). None when no camera parameter was estimated or
    the covariance is not finite (an undetermined parameter): a bundle then says nothing rather than a
    wrong number."""
    C = np.asarray(covariance, float)
    keep, params = [], []
    for i, n in enumerate(parameter_names):
        m = _NAME.match(n)
        if m:
            block = "pose" if m.group(1) == "camera_pose" else m.group(1)
            keep.append(i)
            params.append({"camera": m.group(2), "block": block, "name": m.group(3)})
    if not keep:
        return None
    Cc = C[np.ix_(keep, keep)]
    if not np.all(np.isfinite(Cc)):
        return None
    Cc = 0.5 * (Cc + Cc.T)
    doc = {"parameters": params, "covariance": Cc.tolist(), "coordinates": COORDINATES, "source": source,
           "description": description or "1-sigma covariance of the camera parameters from the calibration's "
                                         "bundle adjustment (s^2 (J^T J)^-1, target poses marginalised)"}
    if rms_px is not None and np.isfinite(rms_px):
        doc["rms_px"] = float(rms_px)
    return doc


def parse(sec: dict, rig, source: str = "bundle") -> tuple[list[dict], np.ndarray]:
    """(parameters, covariance (n,n)) of a section, checked against the rig: every camera and parameter
    exists, the matrix is square, symmetric and positive semi-definite (to rounding)."""
    params = list(sec["parameters"])
    C = np.asarray(sec["covariance"], float)
    n = len(params)
    if C.shape != (n, n):
        raise BundleError(f"{source}: {FIELD}.covariance is {C.shape}, expected {n}x{n} (one row per parameter)")
    for k, p in enumerate(params):
        cam = rig.cameras.get(p["camera"])
        if cam is None:
            raise BundleError(f"{source}: {FIELD}.parameters.{k}: camera {p['camera']!r} is not in the rig "
                              f"({', '.join(rig.cameras)})")
        names = (cam.lens.param_names if p["block"] == "lens" else
                 (cam.housing.param_names if cam.housing is not None else []) if p["block"] == "housing" else
                 ("rx", "ry", "rz", "tx", "ty", "tz"))
        if p["name"] not in names:
            raise BundleError(f"{source}: {FIELD}.parameters.{k}: {p['block']} of {p['camera']} has no parameter "
                              f"{p['name']!r} (it has {list(names)})")
    scale = max(float(np.max(np.abs(C))) if C.size else 0.0, 1e-300)
    if not np.all(np.isfinite(C)) or np.max(np.abs(C - C.T), initial=0.0) > 1e-9 * scale:
        raise BundleError(f"{source}: {FIELD}.covariance is not a finite symmetric matrix; rebuild the bundle")
    if n and np.linalg.eigvalsh(C).min() < -1e-9 * scale:
        raise BundleError(f"{source}: {FIELD}.covariance is not positive semi-definite; rebuild the bundle")
    return params, C


def principal_directions(params, C, cameras=None, *, rel_tol: float = 1e-12):
    """(parameters kept, S (K, n)): the rows of S are sqrt(lambda_k) v_k, the covariance's principal directions
    scaled to one standard deviation (sum_k s_k s_k^T = C), restricted to the parameters of `cameras` (the
    marginal covariance of a subset is its sub-matrix). Directions with lambda below rel_tol * max are
    dropped."""
    keep = [i for i, p in enumerate(params) if cameras is None or p["camera"] in cameras]
    P = [params[i] for i in keep]
    Cs = C[np.ix_(keep, keep)]
    if not keep:
        return P, np.zeros((0, 0))
    w, V = np.linalg.eigh(0.5 * (Cs + Cs.T))
    ok = w > rel_tol * max(w.max(), 1e-300)
    return P, (V[:, ok] * np.sqrt(w[ok])).T


def perturbed_rig(rig, params, delta, frame_from_rig=None) -> Rig:
    """The exact rig moved by `delta` (n,) in the section's coordinates. `rig`'s poses are `frame_from_camera`
    = `frame_from_rig` @ rig_from_camera (e.g. the world frame of `BundleRig.in_world`); the pose
    perturbation is applied in the rig frame the covariance was computed in."""
    from scipy.spatial.transform import Rotation

    W = np.eye(4) if frame_from_rig is None else np.asarray(frame_from_rig, float)
    Wi = np.linalg.inv(W)
    cams, T = dict(rig.cameras), {k: np.array(v, float) for k, v in rig.rig_from_camera.items()}
    by_cam: dict[str, dict] = {}
    for p, v in zip(params, np.asarray(delta, float)):
        by_cam.setdefault(p["camera"], {}).setdefault(p["block"], {})[p["name"]] = float(v)
    for c, blocks in by_cam.items():
        cam = cams[c]
        if "lens" in blocks:
            pv = cam.lens.params.copy()
            for n, v in blocks["lens"].items():
                pv[cam.lens.param_names.index(n)] += v
            cam = type(cam)(cam.lens.with_params(pv), cam.housing)
        if "housing" in blocks and cam.housing is not None:
            hd = np.zeros(len(cam.housing.param_names))
            for n, v in blocks["housing"].items():
                hd[cam.housing.param_names.index(n)] = v
            cam = type(cam)(cam.lens, cam.housing.apply_update(hd))
        cams[c] = cam
        if "pose" in blocks:
            b = blocks["pose"]
            Tr = Wi @ T[c]
            Tr[:3, :3] = Rotation.from_rotvec([b.get("rx", 0.0), b.get("ry", 0.0), b.get("rz", 0.0)]).as_matrix() \
                @ Tr[:3, :3]
            Tr[:3, 3] += [b.get("tx", 0.0), b.get("ty", 0.0), b.get("tz", 0.0)]
            T[c] = W @ Tr
    return Rig(cams, T)
