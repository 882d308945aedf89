"""Stand-ins for the recordings of issue 15, rendered with an independent refractive camera
(`refractive_truth`): a camera in air through a thick water tank (air | glass | water | glass | air) at a
non-planar 3-board target; a two-camera 90° rig through perspex walls with one plate view per camera; three
parallel cameras under one water surface. Each is solved through the CLI and compared with the truth and with a
plain scipy least_squares of the same model written in the test."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.correspondences import correspondences_document
from bubblebox_cal.calibration.workflows import calibrate_stereo, solve_correspondences
from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import refractive_truth as RT  # noqa: E402


def _cli(tmp_path, cameras, views, *args, name="corr.json"):
    doc = correspondences_document(cameras, views)
    (tmp_path / name).write_text(json.dumps(doc))
    out = tmp_path / (name + ".out")
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / name), "--out", str(out),
                        "--no-plots", "--json", *args], capture_output=True, text=True)
    return r, out


def _lens_k(lens):
    fx, fy, cx, cy, *d = lens.params
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array(d, float)


# ------------------------------------------------------------------ thick water tank, camera in air
TANK_LENS = LensModel("OPENCV", [1400, 1400, 640, 480, -0.05, 0.01, 0.0, 0.0], 1280, 960)
TANK_N = (0.03, -0.02)          # wall tilt (rad) towards +x, +y
TANK_D, GLASS, WATER = 0.05, 0.006, 0.30


def _tank(water, d=TANK_D):
    return FlatPort(RT.unit_normal(*TANK_N), d, [(GLASS, 1.49), (water, 1.333), (GLASS, 1.49)], 1.0)


def _three_boards():
    g = np.stack(np.meshgrid(np.arange(8), np.arange(6)), -1).reshape(-1, 2) * 0.02
    B = np.c_[g, np.zeros(len(g))]
    return np.vstack([B, poses.transform(poses.matrix_from_rt([0, np.radians(60), 0], [0.16, 0, 0]), B),
                      poses.transform(poses.matrix_from_rt([np.radians(-60), 0, 0], [0, 0.12, 0]), B)])


@pytest.fixture(scope="module")
def tank_scene():
    X = _three_boards()
    T = poses.matrix_from_rt([0.3, -0.4, 0.1], [-0.05, -0.04, 0.75])
    K, dist = _lens_k(TANK_LENS)
    layers = [(GLASS, 1.49), (WATER, 1.333), (GLASS, 1.49)]
    px = RT.project(K, dist, RT.unit_normal(*TANK_N), TANK_D, layers, 1.0, poses.transform(T, X))
    px += np.random.default_rng(3).normal(0, 0.2, px.shape)
    assert np.all((px > 0) & (px < [1280, 960]))
    return X, px, T


def _tank_independent(X, px, x0):
    """Plain least_squares: water thickness, wall tilt (a, b), target pose; distance fixed (unobservable)."""
    K, dist = _lens_k(TANK_LENS)

    def res(p):
        R, t = RT.rt(p[3:])
        return (RT.project(K, dist, RT.unit_normal(p[1], p[2]), TANK_D, [(GLASS, 1.49), (p[0], 1.333),
                                                                        (GLASS, 1.49)], 1.0, X @ R.T + t) - px).ravel()
    return RT.solve(res, x0).x


def test_tank_water_thickness_from_three_starts(tank_scene, tmp_path):
    """The tank's depth is estimable (`housing[cam0].thickness_1`) with the unobservable first-surface distance
    held (`--fix`): starts at 0.5x, 1x and 2x the truth give the same thickness, within 0.1 mm of an
    independent solve and within 3 sigma of the truth. The 2x start runs through the CLI."""
    X, px, T = tank_scene
    views = [View("cam0", 0, X, px)]
    spec = "housing,housing[cam0].thickness_1"
    got = []
    for th0 in (0.5 * WATER, WATER):
        r = solve_correspondences({"cam0": Camera(TANK_LENS, _tank(th0))}, views, spec,
                                  "housing[cam0].distance", loss="linear").result
        got.append(dict(zip(r.parameter_names, zip(r.values, r.std))))
    r, out = _cli(tmp_path, {"cam0": Camera(TANK_LENS, _tank(2 * WATER))}, views, "--estimate", spec,
                  "--fix", "housing[cam0].distance", "--loss", "linear")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "result.json").read_text())
    got.append({k: (v["value"], v["std"]) for k, v in doc["parameters"].items()})
    th = [g["housing[cam0].thickness_1"][0] for g in got]
    sigma = got[0]["housing[cam0].thickness_1"][1]
    assert max(th) - min(th) < 1e-4, th                      # the same optimum from every start
    rt0 = poses.rt_from_matrix(T)
    ind = _tank_independent(X, px, np.r_[0.9 * WATER, 0.0, 0.0, rt0[0], rt0[1]])
    assert abs(th[0] - ind[0]) < 1e-4, (th[0], ind[0])      # = the independent solve of the same model
    assert abs(th[0] - WATER) < 3 * sigma and 0 < sigma < 0.05
    a, b = got[0]["housing[cam0].normal_a"][0], got[0]["housing[cam0].normal_b"][0]
    assert abs(a - ind[1]) < 1e-4 and abs(b - ind[2]) < 1e-4  # absolute tilt, the independent convention
    # result.json: the absolute value (not a change from the start), the start beside it
    p = doc["parameters"]["housing[cam0].thickness_1"]
    assert p["value"] == pytest.approx(doc["cameras"]["cam0"]["housing"]["layers"][1]["thickness"])
    assert p["start"] == pytest.approx(2 * WATER) or p["start"] != p["value"]
    # rig_from_target of the frame is written; rms_px is the plain RMS, re-computed here from the written files
    Tw = np.asarray(doc["rig_from_target"]["0"])
    cam = Camera.from_dict(doc["cameras"]["cam0"])
    e = cam.project(poses.transform(Tw, X)) - px
    assert doc["rms_px"] == pytest.approx(float(np.sqrt(np.mean(np.sum(e ** 2, 1)))), rel=1e-9)
    assert doc["robust_loss"]["loss"] == "linear"


def test_tank_refusal_names_the_fix_and_writes_nothing(tank_scene, tmp_path):
    """air | slab | air: the first surface's distance cannot be seen; the refusal names it and the --fix."""
    X, px, _ = tank_scene
    r, out = _cli(tmp_path, {"cam0": Camera(TANK_LENS, _tank(WATER))}, [View("cam0", 0, X, px)],
                  "--estimate", "housing,housing[cam0].thickness_1")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "housing[cam0].distance" in r.stderr and "--fix housing[cam0].distance" in r.stderr
    assert not out.exists()


# ------------------------------------------------------------------ 90° rig through perspex walls
RIG_LENS = LensModel("OPENCV", [2400, 2400, 640, 512, -0.02, 0.0, 0.0, 0.0], 1280, 1024)
WALL_D, PERSPEX = 0.33, 0.010
WALL_N = {"cam0": (0.02, 0.01), "cam1": (-0.01, 0.02)}


def _rig90():
    C = np.array([0, 0, 0.55])
    T1 = np.eye(4)
    T1[:3, :3] = poses.matrix_from_rt([0, np.radians(-90), 0], [0, 0, 0])[:3, :3]
    T1[:3, 3] = C - T1[:3, :3] @ C
    Tt = np.eye(4)
    Tt[:3, :3] = poses.matrix_from_rt([0, np.radians(135), 0], [0, 0, 0])[:3, :3]
    Tt[:3, 3] = C
    return {"cam0": np.eye(4), "cam1": T1}, Tt


@pytest.fixture(scope="module")
def rig90_scene():
    rig, Tt = _rig90()
    g = np.stack(np.meshgrid(np.arange(11), np.arange(11)), -1).reshape(-1, 2) * 0.01 - 0.05
    plate = np.c_[g, np.where(np.arange(len(g)) % 2 == 0, 0.0, -0.003)]   # a two-level dot plate
    K, dist = _lens_k(RIG_LENS)
    rng = np.random.default_rng(5)
    views = []
    for k in rig:
        Xc = poses.transform(poses.invert(rig[k]) @ Tt, plate)
        px = RT.project(K, dist, RT.unit_normal(*WALL_N[k]), WALL_D, [(PERSPEX, 1.49)], 1.333, Xc)
        views.append(View(k, 0, plate, px + rng.normal(0, 0.1, px.shape)))
    return rig, Tt, plate, views


def _wall(d):
    return FlatPort([0, 0, 1], d, [(PERSPEX, 1.49)], 1.333)


def _rig90_independent(plate, views, x0):
    """Plain least_squares: per camera wall tilt (a, b) + distance, rig_from_cam1, rig_from_target."""
    K, dist = _lens_k(RIG_LENS)
    px = {v.camera: v.pixels for v in views}

    def res(p):
        R1, t1 = RT.rt(p[6:12])
        Rt, tt = RT.rt(p[12:18])
        Y = plate @ Rt.T + tt
        out = []
        for i, (k, (R, t)) in enumerate({"cam0": (np.eye(3), np.zeros(3)), "cam1": (R1, t1)}.items()):
            Xc = (Y - t) @ R
            out.append(RT.project(K, dist, RT.unit_normal(p[3 * i], p[3 * i + 1]), p[3 * i + 2],
                                  [(PERSPEX, 1.49)], 1.333, Xc) - px[k])
        return np.concatenate(out).ravel()
    return RT.solve(res, x0).x


def test_90_degree_rig_through_perspex_started_at_the_true_wall_distance(rig90_scene, tmp_path):
    """Started at the measured 0.33 m (which failed before: the pose start assumed the port at the lens), the
    CLI solves the rig; 0.5x and 2x starts reach the same optimum; = an independent solve; near the truth."""
    rig, Tt, plate, views = rig90_scene
    r, out = _cli(tmp_path, {k: Camera(RIG_LENS, _wall(WALL_D)) for k in rig}, views, "--estimate", "housing,pose",
                  "--loss", "linear")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "result.json").read_text())
    t_cli = np.asarray(doc["rig_from_camera"]["cam1"])[:3, 3]
    for f in (0.5, 2.0):
        res = solve_correspondences({k: Camera(RIG_LENS, _wall(f * WALL_D)) for k in rig}, views,
                                    "housing,pose", loss="linear").result
        assert np.linalg.norm(res.rig_from_camera["cam1"][:3, 3] - t_cli) < 1e-4, f
    P = doc["parameters"]
    x0 = np.r_[0, 0, WALL_D, 0, 0, WALL_D, poses.rt_from_matrix(rig["cam1"])[0], rig["cam1"][:3, 3],
               poses.rt_from_matrix(Tt)[0], Tt[:3, 3]]
    ind = _rig90_independent(plate, views, x0)
    assert np.linalg.norm(ind[9:12] - t_cli) < 2e-4, (ind[9:12], t_cli)
    for i, k in enumerate(("cam0", "cam1")):
        assert abs(P[f"housing[{k}].distance"]["value"] - ind[3 * i + 2]) < 5e-4
        assert abs(P[f"housing[{k}].normal_a"]["value"] - ind[3 * i]) < 1e-4
    s = [P[f"camera_pose[cam1].{a}"]["std"] for a in ("tx", "ty", "tz")]
    assert np.all(np.abs(t_cli - rig["cam1"][:3, 3]) < 3 * np.asarray(s) + 1e-4)


# ------------------------------------------------------------------ parallel cameras, one water surface
PAR_LENS = LensModel("OPENCV", [900, 900, 512, 384, -0.03, 0.0, 0.0, 0.0], 1024, 768)
SURF_N, SURF_D = (0.02, -0.015), 0.20
PAR = ("cam0", "cam1", "cam2")


@pytest.fixture(scope="module")
def parallel_scene():
    rig = {k: poses.matrix_from_rt([0.0, 0.0, 0.01 * i], [0.1 * i, 0.005 * i, 0.002 * i]) for i, k in enumerate(PAR)}
    n_rig = RT.unit_normal(*SURF_N)
    g = np.stack(np.meshgrid(np.arange(10), np.arange(7)), -1).reshape(-1, 2) * 0.03
    board = np.c_[g - g.mean(0), np.zeros(len(g))]
    K, dist = _lens_k(PAR_LENS)
    rng = np.random.default_rng(8)
    views, targets = [], {}
    for f in range(4):
        Tt = poses.matrix_from_rt(rng.normal(0, 0.25, 3), [0.1 + rng.normal(0, 0.03), rng.normal(0, 0.03),
                                                          0.55 + 0.05 * f])
        targets[f] = Tt
        for k in PAR:
            T = rig[k]
            Xc = poses.transform(poses.invert(T) @ Tt, board)
            n_c = T[:3, :3].T @ n_rig
            px = RT.project(K, dist, n_c, SURF_D - n_rig @ T[:3, 3], [], 1.333, Xc)
            ok = np.all((px > 0) & (px < [1024, 768]), axis=1)
            views.append(View(k, f, board[ok], px[ok] + rng.normal(0, 0.2, (ok.sum(), 2)), np.nonzero(ok)[0]))
    return rig, targets, board, views


def _parallel_independent(board, views, x0):
    """Plain least_squares of one surface in the rig frame: (a, b, d), rig_from_cam1, rig_from_cam2, targets."""
    K, dist = _lens_k(PAR_LENS)

    def res(p):
        n_rig = RT.unit_normal(p[0], p[1])
        cams = {"cam0": (np.eye(3), np.zeros(3)), "cam1": RT.rt(p[3:9]), "cam2": RT.rt(p[9:15])}
        out = []
        for k, (R, t) in cams.items():   # one projection call per camera (same surface in its frame)
            vs = [v for v in views if v.camera == k]
            Xc = np.concatenate([(v.object_points @ RT.rt(p[15 + 6 * v.frame:21 + 6 * v.frame])[0].T
                                  + p[18 + 6 * v.frame:21 + 6 * v.frame] - t) @ R for v in vs])
            out.append(RT.project(K, dist, R.T @ n_rig, p[2] - n_rig @ t, [], 1.333, Xc)
                       - np.concatenate([v.pixels for v in vs]))
        return np.concatenate(out).ravel()
    return RT.solve(res, x0).x


def test_parallel_cameras_under_one_shared_water_surface(parallel_scene, tmp_path):
    """--tie: one surface for three cameras, estimated once; the rig is closer to the truth than with a port
    per camera, = an independent solve of the shared-surface model; stereo on parallel cameras warns (no
    corridor centre) instead of failing after its solve."""
    rig, targets, board, views = parallel_scene
    start = {k: Camera(PAR_LENS, FlatPort([0, 0, 1], 0.25, [], 1.333)) for k in PAR}
    r, out = _cli(tmp_path, start, views, "--estimate", "housing,pose", "--tie", ",".join(PAR), "--loss", "linear")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "result.json").read_text())
    P = doc["parameters"]
    key = "interface[cam0+cam1+cam2]"
    assert {f"{key}.normal_a", f"{key}.normal_b", f"{key}.distance"} <= set(P)
    assert not any(n.startswith("housing[") for n in P)           # estimated once, not per camera
    t_tied = {k: np.asarray(doc["rig_from_camera"][k])[:3, 3] for k in PAR}
    sep = solve_correspondences(start, views, "housing,pose", loss="linear").result
    err_tied = max(np.linalg.norm(t_tied[k] - rig[k][:3, 3]) for k in PAR)
    err_sep = max(np.linalg.norm(sep.rig_from_camera[k][:3, 3] - rig[k][:3, 3]) for k in PAR)
    assert err_tied < 0.6e-3 and err_tied < err_sep, (err_tied, err_sep)
    # the independent solve starts at the truth (its optimum, not its basin, is what is compared)
    x0 = np.r_[SURF_N, SURF_D, poses.rt_from_matrix(rig["cam1"])[0], rig["cam1"][:3, 3],
               poses.rt_from_matrix(rig["cam2"])[0], rig["cam2"][:3, 3],
               *[np.r_[poses.rt_from_matrix(targets[f])[0], targets[f][:3, 3]] for f in sorted(targets)]]
    ind = _parallel_independent(board, views, x0)
    assert abs(P[f"{key}.distance"]["value"] - ind[2]) < 1e-4
    assert abs(P[f"{key}.normal_a"]["value"] - ind[0]) < 1e-4 and abs(P[f"{key}.normal_b"]["value"] - ind[1]) < 1e-4
    assert np.linalg.norm(t_tied["cam2"] - ind[12:15]) < 1e-4
    assert abs(P[f"{key}.distance"]["value"] - SURF_D) < 3 * P[f"{key}.distance"]["std"] + 1e-4
    # a housing shared by every camera is in every camera file, expressed in that camera's frame
    n_rig = RT.unit_normal(*SURF_N)
    h2 = doc["cameras"]["cam2"]["housing"]
    assert abs(h2["distance"] - (P[f"{key}.distance"]["value"] - n_rig @ t_tied["cam2"])) < 1e-3
    rep = calibrate_stereo(start, views, estimate="pose,housing", ties=[list(PAR)], compare_perspective=False,
                           n_samples=5)
    assert rep.corridor_centre_rig is None and any("corridor centre" in w for w in rep.warnings)
