"""Starting values that need no guesses beyond the housing type and nominal sizes.

1. Per view, a pose `camera_from_target` through the actual housing: every pixel is back-projected through the
   lens and the housing (its starting dimensions) to a ray in the outer medium; a central PnP from the rays'
   nearest common point (the housing's virtual viewpoint) starts a generalized PnP on the rays (object-space
   point-to-ray distances, `ray_pose`). No paraxial assumption: a port far from the lens, a thick tank wall or a
   decentred dome start as well as a thin port at the lens. Without a housing it is OpenCV's PnP.
2. Per view, that pose refined through the full refractive model (6 parameters, cameras fixed).
3. Rig poses `rig_from_camera` from the frames both cameras saw (rotation mean, median translation).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from bubblebox_cal.calibration.adjustment import Adjustment, Estimate, View
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_core.errors import InputError


class InitializationError(InputError):
    """Not enough information to start: the message says what is missing."""


@dataclasses.dataclass
class Start:
    """Starting values of an adjustment. `views` are the usable ones; `dropped` says why others were not."""
    rig_from_camera: dict
    rig_from_target: dict
    camera_from_target: dict
    independent_rms: dict
    views: list
    dropped: list


def perspective_pose(camera: Camera, view: View) -> np.ndarray:
    """`camera_from_target` (4x4) of one view by PnP, refraction approximated paraxially."""
    import cv2

    if len(view.pixels) < 6:
        raise InitializationError(f"view {view.camera}/{view.frame}: {len(view.pixels)} points; PnP needs >= 6")
    lens = camera.lens
    if camera.housing is not None:
        o, d, ok = camera.backproject_valid(view.pixels)
        if ok.sum() < 6:
            raise InitializationError(f"view {view.camera}/{view.frame}: {int(ok.sum())} pixels can be traced "
                                      "through the housing; PnP needs >= 6 (check the housing's dimensions)")
        T = ray_pose(o[ok], d[ok], view.object_points[ok])
        if T is None:
            raise InitializationError(f"view {view.camera}/{view.frame}: no pose fits the rays through the housing")
        return T
    K = lens.camera_matrix()
    # undistort with the lens alone, then PnP on normalized coordinates
    dirs, ok = lens.unproject(view.pixels)
    if ok.sum() < 6:
        raise InitializationError(f"view {view.camera}/{view.frame}: pixels cannot be undistorted")
    xy = dirs[ok, :2] / dirs[ok, 2:]
    Kn = np.array([[K[0, 0] / lens.camera_matrix()[0, 0], 0, 0], [0, K[1, 1] / lens.camera_matrix()[1, 1], 0],
                   [0, 0, 1.0]])
    X = view.object_points[ok]
    planar = np.ptp(X[:, 2]) < 1e-9
    flag = cv2.SOLVEPNP_IPPE if planar and len(X) >= 4 else cv2.SOLVEPNP_ITERATIVE
    good, rvec, tvec = cv2.solvePnP(X, xy.reshape(-1, 1, 2), Kn, None, flags=flag)
    if not good:
        raise InitializationError(f"view {view.camera}/{view.frame}: PnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(X, xy.reshape(-1, 1, 2), Kn, None, rvec, tvec)
    T = poses.matrix_from_rt(rvec.ravel(), tvec.ravel())
    if T[2, 3] <= 0:
        raise InitializationError(f"view {view.camera}/{view.frame}: target found behind the camera")
    return T


def ray_pose(origins: np.ndarray, dirs: np.ndarray, X: np.ndarray) -> np.ndarray | None:
    """Generalized PnP: `camera_from_target` (4x4) with the target points `X` (n,3) on the rays
    (origins, unit dirs, camera frame, m). Start: PnP from the rays' least-squares common point; then
    Gauss-Newton (scipy, soft-L1) on the point-to-ray distances. None when no pose puts the points in front."""
    import cv2

    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]            # projectors off each ray
    A, b = P.sum(axis=0), np.einsum("nij,nj->i", P, origins)
    c = np.linalg.lstsq(A, b, rcond=None)[0]                        # virtual viewpoint
    fwd = d[:, 2] > 0.05
    if fwd.sum() < 6:
        return None
    xy = (d[fwd, :2] / d[fwd, 2:]).reshape(-1, 1, 2)
    Xf = np.ascontiguousarray(X[fwd], dtype=np.float64)
    planar = np.ptp(X[:, 2]) < 1e-9
    cands = []
    try:
        if planar:
            n, rv, tv, _ = cv2.solvePnPGeneric(Xf, xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
            cands += list(zip(rv, tv))
        else:
            okp, r1, t1 = cv2.solvePnP(Xf, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
            if okp:
                cands.append((r1, t1))
    except cv2.error:
        pass
    if not cands:
        return None

    def refine(T):
        """Gauss-Newton with soft-L1 weights on the point-to-ray distances (left rotation + translation)."""
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        f = 1e-3 * scale
        for _ in range(30):
            RX = X @ R.T
            r = np.einsum("nij,nj->ni", P, RX + t - origins)                     # (n, 3)
            w = 1.0 / np.sqrt(1.0 + np.sum(r * r, axis=1) / f**2)             # soft-L1 IRLS weights
            J = np.concatenate([-np.einsum("nij,njk->nik", P, _skew3(RX)), P], axis=2)  # (n, 3, 6)
            H = np.einsum("n,nji,njk->ik", w, J, J)
            g = np.einsum("n,nji,nj->i", w, J, r)
            step = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(6), g)
            R = Rotation.from_rotvec(step[:3]).as_matrix() @ R
            t = t + step[3:]
            if np.linalg.norm(step[:3]) < 1e-9 and np.linalg.norm(step[3:]) < 1e-9 * scale:
                break
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, t
        return out

    def cost(T):
        return float(np.sum(np.einsum("nij,nj->ni", P, poses.transform(T, X) - origins) ** 2))

    best = None
    scale = float(np.median(np.linalg.norm(X - X.mean(axis=0), axis=1))) or 1.0
    axis = d.mean(axis=0) / np.linalg.norm(d.mean(axis=0))
    for rv, tv in cands:
        try:
            T = refine(poses.matrix_from_rt(np.ravel(rv), np.ravel(tv) + c))
        except np.linalg.LinAlgError:
            continue
        depth = np.einsum("ni,ni->n", poses.transform(T, X) - origins, d)
        if np.median(depth) <= 0:
            # the starting housing puts the surfaces beyond where the target's apparent size says it is: no
            # pose fits; the target just beyond the last surface lets the adjustment correct the housing
            T[:3, 3] += axis * (float(-depth.min()) + 0.1 * scale) / max(float(axis @ d.mean(axis=0)), 0.1)
            depth = np.einsum("ni,ni->n", poses.transform(T, X) - origins, d)
            if np.median(depth) <= 0:
                continue
        k = cost(T)
        if best is None or k < best[0]:
            best = (k, T)
    return None if best is None else best[1]


def refine_view_poses(cameras: Mapping[str, Camera], views: Sequence[View],
                      camera_from_target: Mapping[tuple[str, int], np.ndarray]):
    """Refine each view's pose through the full camera model, cameras held fixed (one small problem for all).

    Returns ({(camera, frame): camera_from_target}, {(camera, frame): RMS px with that independent pose})."""
    out, rms = {}, {}
    for c in {v.camera for v in views}:
        orig = [v for v in views if v.camera == c]
        vs = [dataclasses.replace(v, frame=i) for i, v in enumerate(orig)]
        T0 = {i: camera_from_target[(v.camera, v.frame)] for i, v in enumerate(orig)}
        adj = Adjustment({c: cameras[c]}, vs, {c: np.eye(4)}, T0, Estimate(target_poses=True))
        res = adj.solve(loss="soft_l1", f_scale_px=2.0)
        for i, v in enumerate(orig):
            out[(v.camera, v.frame)] = res.rig_from_target[i]
            rms[(v.camera, v.frame)] = res.view_rms[(c, i)]
    return out, rms


def initial_poses(cameras: Mapping[str, Camera], views: Sequence[View], reference: str | None = None,
                  known_rig_from_camera: Mapping[str, np.ndarray] | None = None) -> Start:
    """Starting `rig_from_camera` (per camera) and `rig_from_target` (per frame) for an adjustment, plus each
    view's `camera_from_target` and its RMS when posed on its own (the reference for synchronization checks).
    Views whose perspective pose cannot be found are dropped and listed with the reason.

    The rig frame is the `reference` camera's frame (default: the first camera with views). With
    `known_rig_from_camera` those poses are used as given (e.g. from a previous stereo calibration).
    """
    names = list(cameras)
    cft, dropped, kept = {}, [], []
    for v in views:
        try:
            cft[(v.camera, v.frame)] = perspective_pose(cameras[v.camera], v)
            kept.append(v)
        except InitializationError as e:
            dropped.append(str(e))
    views = kept
    if not views:
        raise InitializationError("no view could be posed: " + "; ".join(dropped[:5]))
    reference = reference or next(c for c in names if any(v.camera == c for v in views))
    cft, independent_rms = refine_view_poses(cameras, views, cft)
    rig_from_camera: dict[str, np.ndarray] = {reference: np.eye(4)}
    if known_rig_from_camera:
        rig_from_camera.update({k: np.asarray(T, float) for k, T in known_rig_from_camera.items()})
    frames_of = {c: {v.frame for v in views if v.camera == c} for c in names}
    pending = [c for c in names if c not in rig_from_camera]
    while pending:
        progressed = False
        for c in list(pending):
            # pair with any already placed camera through shared frames
            cands = []
            for p in list(rig_from_camera):
                for f in sorted(frames_of[c] & frames_of.get(p, set())):
                    # rig_from_c = rig_from_p . p_from_target . inv(c_from_target)
                    cands.append(rig_from_camera[p] @ cft[(p, f)] @ poses.invert(cft[(c, f)]))
            if cands:
                rig_from_camera[c] = _mean_pose(cands)
                pending.remove(c)
                progressed = True
        if not progressed:
            raise InitializationError(
                f"cameras {pending} share no synchronized frame with {sorted(rig_from_camera)}: the target must "
                "be seen by both cameras in the same frame at least once (more is better) to relate them")
    rig_from_target = {}
    for f in sorted({v.frame for v in views}):
        vs = [v for v in views if v.frame == f]
        cands = [rig_from_camera[v.camera] @ cft[(v.camera, v.frame)] for v in vs]
        if len(cands) > 1:
            cands.append(_mean_pose(cands))
        # the candidate that fits every camera of the frame best (a PnP flip in one view must not win)
        rig_from_target[f] = min(cands, key=lambda T: _frame_cost(cameras, rig_from_camera, vs, T))
    return Start({c: rig_from_camera[c] for c in names if c in rig_from_camera}, rig_from_target, cft,
                 independent_rms, views, dropped)


def _skew3(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _frame_cost(cameras, rig_from_camera, vs, rig_from_target) -> float:
    cost = 0.0
    for v in vs:
        camera_from_target = poses.invert(rig_from_camera[v.camera]) @ rig_from_target
        px, ok = cameras[v.camera].project_valid(poses.transform(camera_from_target, v.object_points))
        r = np.where(ok[:, None], px - v.pixels, 1e3)
        cost += float(np.sum(r * r))
    return cost


def _mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    Ts = np.asarray(Ts)
    R = Rotation.from_matrix(Ts[:, :3, :3]).mean().as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.median(Ts[:, :3, 3], axis=0)
    return T


SCAN_FACTORS = (0.35, 0.5, 0.71, 1.41, 2.0, 2.83)
SCAN_VIEWS = 3
SCAN_GOOD_PX = 1.0   # a start whose views already fit this well through the ray pose is not scanned


def scan_housing_lengths(cameras: Mapping[str, Camera], views: Sequence[View],
                         free: Mapping[str, Sequence[str]]) -> tuple[dict, list[str]]:
    """Starting flat-port distances / layer thicknesses that fit the views: each free length of each camera is
    scanned over SCAN_FACTORS x its given value (0.35x-2.8x, so any start within 0.5x-2x of the truth has a
candidate within a factor 1.41 of it),
    each candidate scored by the median reprojection RMS of up to SCAN_VIEWS views posed through it
    (`ray_pose`); the best is kept. Returns (cameras, lines saying what moved)."""
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_core.residuals import rms_px

    out, said = dict(cameras), []
    for c, names in free.items():
        cam = cameras[c]
        h = cam.housing
        vs = [v for v in views if v.camera == c][:SCAN_VIEWS]
        lengths = [n for n in names if n == "distance" or n.startswith("thickness_")]
        if not isinstance(h, FlatPort) or not vs or not lengths:
            continue

        def score(hh):
            cc = Camera(cam.lens, hh)
            errs = []
            for v in vs:
                o, d, ok = cc.backproject_valid(v.pixels)
                T = ray_pose(o[ok], d[ok], v.object_points[ok]) if ok.sum() >= 6 else None
                if T is None:
                    errs.append(np.inf)
                    continue
                px, good = cc.project_valid(poses.transform(T, v.object_points), check_image=False)
                e = rms_px(px - v.pixels)
                errs.append(e if good.mean() > 0.9 and np.isfinite(e) else np.inf)
            return float(np.median(errs))

        best_h, best = h, score(h)
        if best < SCAN_GOOD_PX:
            continue
        for n in lengths:
            base = h.distance if n == "distance" else h.layers[int(n.split("_")[1])][0]
            if base <= 0:
                continue
            for f in SCAN_FACTORS:
                if f == 1.0:
                    continue
                if n == "distance":
                    cand = FlatPort(best_h.normal, base * f, best_h.layers, best_h.outer_index, best_h.inner_index)
                else:
                    cand = FlatPort(best_h.normal, best_h.distance,
                                    [(base * f if k == int(n.split("_")[1]) else t, idx)
                                     for k, (t, idx) in enumerate(best_h.layers)],
                                    best_h.outer_index, best_h.inner_index)
                s = score(cand)
                if s < 0.8 * best:
                    best_h, best = cand, s
        if best_h is not h:
            out[c] = Camera(cam.lens, best_h)
            said.append(f"camera {c}: the start {h.describe()} fits the views worse than {best_h.describe()} "
                        f"({best:.3g} px median view RMS); the adjustment starts there")
    return out, said
