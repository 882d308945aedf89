"""A shared (tied) interface in the bundle's calibration_covariance: its parameters are carried into the tied
cameras' housing parameters (`Adjustment.camera_covariance`), so the reconstruction's calibration error bars
(bundle.covariance -> principal directions -> perturbed_rig -> re-triangulation, as reconstruction/uncertainty
does) include the interface's uncertainty. Checked against a brute-force perturbation of the plane and the
camera pose written out here (the housing of each camera re-derived from the moved plane and pose)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bubblebox_cal.bundle import covariance
from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.workflows import solve_correspondences
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort, tangent_basis
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.geometry.triangulation import triangulate_midpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "calibration"))
import refractive_truth as RT  # noqa: E402

LENS = LensModel("OPENCV", [900, 900, 512, 384, -0.03, 0.0, 0.0, 0.0], 1024, 768)
CAMS = ("cam0", "cam1")
KEY = "interface[cam0+cam1]"


@pytest.fixture(scope="module")
def tied():
    """Two parallel cameras under one water surface (rendered by the independent refractive camera), solved
    with the surface tied; the result and the exact rig."""
    rig = {"cam0": np.eye(4), "cam1": poses.matrix_from_rt([0.0, 0.0, 0.02], [0.12, 0.006, 0.003])}
    n_rig, d_rig = RT.unit_normal(0.02, -0.015), 0.20
    g = np.stack(np.meshgrid(np.arange(10), np.arange(7)), -1).reshape(-1, 2) * 0.03
    board = np.c_[g - g.mean(0), np.zeros(len(g))]
    K, dist = np.array([[900, 0, 512], [0, 900, 384], [0, 0, 1.0]]), np.array([-0.03, 0, 0, 0.0])
    rng = np.random.default_rng(5)
    views = []
    for f in range(4):
        Tt = poses.matrix_from_rt(rng.normal(0, 0.25, 3), [0.06 + rng.normal(0, 0.03), rng.normal(0, 0.03),
                                                          0.55 + 0.05 * f])
        for k in CAMS:
            T = rig[k]
            Xc = poses.transform(poses.invert(T) @ Tt, board)
            px = RT.project(K, dist, T[:3, :3].T @ n_rig, d_rig - n_rig @ T[:3, 3], [], 1.333, Xc)
            ok = np.all((px > 0) & (px < [1024, 768]), axis=1)
            views.append(View(k, f, board[ok], px[ok] + rng.normal(0, 0.2, (ok.sum(), 2)), np.nonzero(ok)[0]))
    start = {k: Camera(LENS, FlatPort([0, 0, 1], 0.25, [], 1.333)) for k in CAMS}
    res = solve_correspondences(start, views, "housing,pose", ties=[list(CAMS)], loss="linear",
                                compare_perspective="never").result
    return res


def _points(rig):
    """Pixels of 3-D points in the water seen by both cameras (fixed: only the calibration moves)."""
    g = np.stack(np.meshgrid(np.linspace(-0.1, 0.2, 5), np.linspace(-0.1, 0.1, 4)), -1).reshape(-1, 2)
    X = np.c_[g, np.full(len(g), 0.6)]
    return X, {k: rig.project(k, X) for k in CAMS}


def _triangulate(rig, px):
    (o0, d0), (o1, d1) = (rig.backproject(k, px[k]) for k in CAMS)
    X, _, ok = triangulate_midpoint(o0, d0, o1, d1)
    assert ok.all()
    return X


def _sigma(base, px, rigs_pm, eps):
    """sigma of each triangulated coordinate, linearised: sqrt(sum_k dX_k^2), central differences."""
    d = [(_triangulate(rp, px) - _triangulate(rm, px)) / (2 * eps) for rp, rm in rigs_pm]
    return np.sqrt(np.sum(np.square(d), axis=0))


def _brute_rig(res, delta, base):
    """The rig moved by `delta` in the adjustment's local coordinates (interface: tangent-plane tilts about
    tangent_basis(n), distance from the rig origin; cam1's pose: R' = exp([r]x) R, t' = t + dt), each camera's
    housing re-derived from the moved plane in the rig frame."""
    names = res.parameter_names
    v = dict(zip(names, delta))
    h0 = base.cameras["cam0"].housing
    n = base.rig_from_camera["cam0"][:3, :3] @ h0.normal
    d = h0.distance + n @ base.rig_from_camera["cam0"][:3, 3]
    t1, t2 = tangent_basis(n)
    n2 = n + v.get(f"{KEY}.normal_a", 0.0) * t1 + v.get(f"{KEY}.normal_b", 0.0) * t2
    n2 /= np.linalg.norm(n2)
    d2 = d + v.get(f"{KEY}.distance", 0.0)
    cams, T = {}, {}
    for k in CAMS:
        Tk = base.rig_from_camera[k].copy()
        if k == "cam1":
            r = [v[f"camera_pose[cam1].{a}"] for a in ("rx", "ry", "rz")]
            Tk[:3, :3] = Rotation.from_rotvec(r).as_matrix() @ Tk[:3, :3]
            Tk[:3, 3] += [v[f"camera_pose[cam1].{a}"] for a in ("tx", "ty", "tz")]
        T[k] = Tk
        cams[k] = Camera(LENS, FlatPort(Tk[:3, :3].T @ n2, d2 - n2 @ Tk[:3, 3], [], 1.333))
    return Rig(cams, T)


def test_tied_interface_is_carried_into_the_bundle_covariance(tied):
    res = tied
    names, C = res.camera_covariance
    assert not any(n.startswith("interface[") for n in names)
    assert {f"housing[{k}].{p}" for k in CAMS for p in ("normal_a", "normal_b", "distance")} <= set(names)
    sec = covariance.section(names, C, rms_px=res.rms_px)
    base = Rig(dict(res.cameras), dict(res.rig_from_camera))
    params, Cs = covariance.parse(sec, base)                     # finite, symmetric, PSD, names of the rig
    P, S = covariance.principal_directions(params, Cs)
    X, px = _points(base)
    assert np.abs(_triangulate(base, px) - X).max() < 1e-9
    eps = 1e-3
    got = _sigma(base, px, [(covariance.perturbed_rig(base, P, eps * s), covariance.perturbed_rig(base, P, -eps * s))
                            for s in S], eps)
    # brute force: the full covariance (interface + pose + target poses, local coordinates), marginal over
    # the interface and cam1's pose, its principal directions applied to the plane and the pose directly
    keep = [i for i, n in enumerate(res.parameter_names) if n.startswith((KEY, "camera_pose["))]
    w, V = np.linalg.eigh(res.covariance[np.ix_(keep, keep)])
    dirs = []
    for wk, vk in zip(w, V.T):
        full = np.zeros(len(res.parameter_names))
        full[keep] = np.sqrt(max(wk, 0.0)) * vk
        dirs.append((_brute_rig(res, eps * full, base), _brute_rig(res, -eps * full, base)))
    want = _sigma(base, px, dirs, eps)
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    assert np.all(np.abs(got - want) < 1e-4 * want), np.abs(got / want - 1).max()     # measured 1.4e-8
    # without carrying the interface (the section of the raw names: interface dropped, housing fixed to the
    # camera) the error bars were 2-4x too small here
    old = covariance.section(res.parameter_names, res.covariance)
    Po, So = covariance.principal_directions(*covariance.parse(old, base))
    before = _sigma(base, px, [(covariance.perturbed_rig(base, Po, eps * s),
                                covariance.perturbed_rig(base, Po, -eps * s)) for s in So], eps)
    assert np.all(before < 0.7 * want)
