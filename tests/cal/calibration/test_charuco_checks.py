"""ChArUco detections get the checkerboard's per-detection checks where they apply (board_checks.check_charuco):
grid geometry and square contrast, against truth from the renderers (ti_synth: a known homography; the virtual
tank: bubblebox_cal.simulation). The turned-view check does not reject ChArUco views (their ids fix the
orientation): a really turned board is used, with its true corners."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.board_checks import charuco_solid_squares, check_charuco
from bubblebox_cal.calibration.board_detection import DetectorSettings, _Detector, detect_session
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.rig_file import load_rig
from ti_synth import random_poses, render_view

K = np.array([[900.0, 0, 511.5], [0, 900.0, 511.5], [0, 0, 1]])
CHARUCO = parse_target("charuco:10x7:0.03:0.022:DICT_5X5_100")


def _view(seed, **kw):
    T = random_poses(CHARUCO, 1, np.random.default_rng(seed), tilt_deg=(10, 30))[0]
    return render_view(CHARUCO, K, T, (1024, 1024), noise=2.0, rng=np.random.default_rng(seed), **kw)


def _solid():
    cb = CHARUCO.cv2_board()
    return charuco_solid_squares(CHARUCO, np.array([np.asarray(c)[:, :2].mean(axis=0) for c in cb.getObjPoints()]))


def test_true_corners_pass_and_a_displaced_corner_is_geometry():
    img, truth = _view(1)
    ids = np.arange(CHARUCO.n_corners)
    code, reason, m = check_charuco(img, CHARUCO, ids, truth, _solid(), DetectorSettings())
    assert code is None and m["max_residual_sq"] < 0.02 and m["squares_checked"] == 20
    assert m["min_square_contrast"] > 0.8
    px = truth.copy()
    step = np.linalg.norm(truth[1] - truth[0])
    px[30] += [0.3 * step, 0.0]  # 0.3 squares: a corner refined onto a marker edge
    code, reason, _ = check_charuco(img, CHARUCO, ids, px, _solid(), DetectorSettings())
    assert code == "geometry" and "corner 30 " in reason
    # a partial view (ids a subset) is checked on the ids it has
    sub = ids[ids % 9 < 5]
    assert check_charuco(img, CHARUCO, sub, truth[sub], _solid(), DetectorSettings())[0] is None


def test_square_under_a_reflection_is_contrast(tmp_path):
    img, truth = _view(2)
    # solid square (row 2, column 2): its corners are inner corners (1..2, 1..2); cover its middle with glare
    g = truth.reshape(CHARUCO.inner_y, CHARUCO.inner_x, 2)
    quad = np.array([g[1, 1], g[1, 2], g[2, 2], g[2, 1]])
    centre = quad.mean(axis=0)
    inner = (centre + 0.6 * (quad - centre)).astype(np.int32)
    assert [2, 2] in _solid().tolist()
    cv2.fillConvexPoly(img, inner, 235)
    cv2.imwrite(str(tmp_path / "g.png"), img)
    r = _Detector(CHARUCO, DetectorSettings()).detect(tmp_path / "g.png")
    assert r["status"] == "rejected" and r["reason_code"] == "contrast", r.get("reason")
    assert "square (row 2, column 2)" in r["reason"] and r["detector"] == "charuco"
    ids = np.asarray(r["ids"])
    assert np.linalg.norm(np.asarray(r["pixels"]) - truth[ids], axis=1).max() < 0.5  # the corners, kept in the file


def test_really_turned_charuco_board_is_used(tmp_path):
    from bubblebox_core.session import CameraInfo, SessionWriter

    rng = np.random.default_rng(7)
    Ts = random_poses(CHARUCO, 6, rng, tilt_deg=(10, 30))
    spin = np.eye(4)
    spin[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
    c = np.r_[np.asarray(CHARUCO.size_m) / 2, 0.0]
    spin[:3, 3] = c - spin[:3, :3] @ c  # about the board's centre
    Ts[5] = Ts[5] @ spin
    views = [render_view(CHARUCO, K, T, (1024, 1024), noise=2.0, rng=rng) for T in Ts]
    with SessionWriter(tmp_path / "s", [CameraInfo("cam0", 1024, 1024)], source="test", medium="air",
                       durable=False) as w:
        for i, (img, _) in enumerate(views):
            w.write_frame("cam0", i, img)
    det = detect_session(tmp_path / "s", CHARUCO, out=tmp_path / "d.json", workers=1, progress=False)
    res = det.results("cam0")
    angles = []
    for k, (_, truth) in enumerate(views):
        assert res[k]["status"] == "found", res[k].get("reason")
        ids = np.asarray(res[k]["ids"])
        assert np.linalg.norm(np.asarray(res[k]["pixels"]) - truth[ids], axis=1).max() < 0.5
        angles.append(res[k]["checks"]["axis_angle_deg"])
    turn = (angles[5] - np.median(angles[:5]) + 180) % 360 - 180
    assert 60 < abs(turn) < 120


@pytest.mark.parametrize("preset, medium", [("bubblebox-flatport", "water"), ("gopro-tank", "air")])
def test_rendered_charuco_sessions_no_wrong_corner_no_false_rejection(tmp_path, preset, medium):
    """Virtual-tank sessions (refractive flat ports in water; a wide-angle lens in air): every corner of every
    view used is within 1 px of the renderer's truth, and no view is rejected by the new checks whose corners
    were all right (the gopro lens: a homography of the true corners misses them by up to 0.18 squares)."""
    spec = "charuco:10x7:0.020:0.015:DICT_5X5_100"
    sess = tmp_path / "s"
    simulate_session(sess, load_rig(preset), parse_target(spec), 6, seed=3, supersample=1, medium=medium,
                     progress=False, durable=False)
    det = detect_session(sess, spec, out=tmp_path / "d.json", workers=1, progress=False)
    gt = load_ground_truth(sess)
    used = 0
    for fr in gt["frames"]:
        for cam, c in fr["cameras"].items():
            r = det.results(cam).get(fr["frame"])
            if r is None or "ids" not in r:
                continue
            ids = np.asarray(r["ids"], int)
            err = np.linalg.norm(np.asarray(r["pixels"]) - c["corners_px"][ids], axis=1)
            if r["status"] == "found":
                used += 1
                assert err.max() < 1.0, (cam, fr["frame"], err.max())
                assert r["checks"]["max_residual_sq"] < 0.1
            elif r.get("reason_code") in ("geometry", "contrast"):
                assert err.max() > 1.0, (cam, fr["frame"], r["reason"])
    assert used >= 6  # OpenCV interpolates no corner in some oblique views (docs/detections-format.md)


def test_dome_preset_corners_that_slid_along_the_marker_gap_are_dropped_not_moved(tmp_path):
    """bubblebox-deepsea (dome) in water, seed 3: in very oblique views cornerSubPix slides a few corners 1-3 px
    along the thin white gap between two markers, consistently with their neighbours. The per-corner marker
    check drops them: every corner used is within 1 px of the renderer's truth, the drops are recorded in
    `checks.marker_dropped`, and the corners kept are exactly those of a run without the check (dropped, not
    moved). A file from before the check (no `marker_dropped`) is detected again on resume."""
    import json

    spec = "charuco:10x7:0.020:0.015:DICT_5X5_100"
    sess = tmp_path / "s"
    simulate_session(sess, load_rig("bubblebox-deepsea"), parse_target(spec), 6, seed=3, supersample=1,
                     medium="water", progress=False, durable=False)
    gt = load_ground_truth(sess)
    off = detect_session(sess, spec, out=tmp_path / "off.json", workers=1, progress=False,
                         settings=DetectorSettings(max_marker_offset_px=1e9))
    det = detect_session(sess, spec, out=tmp_path / "d.json", workers=1, progress=False)
    wrong_before = dropped = found = 0
    for fr in gt["frames"]:
        for cam, c in fr["cameras"].items():
            r, r0 = det.results(cam).get(fr["frame"]), off.results(cam).get(fr["frame"])
            if r0 is not None and r0["status"] == "found":
                ids0 = np.asarray(r0["ids"], int)
                wrong_before += int((np.linalg.norm(np.asarray(r0["pixels"]) - c["corners_px"][ids0], axis=1) > 1).sum())
            if r is None or r["status"] != "found":
                continue
            found += 1
            ids = np.asarray(r["ids"], int)
            err = np.linalg.norm(np.asarray(r["pixels"]) - c["corners_px"][ids], axis=1)
            assert err.max() < 1.0, (cam, fr["frame"], err.max())
            dropped += r["checks"]["marker_dropped"]
            assert r0["status"] == "found"
            keep = np.isin(ids0 := np.asarray(r0["ids"], int), ids)
            assert len(ids0) - keep.sum() == r["checks"]["marker_dropped"]
            np.testing.assert_allclose(np.asarray(r0["pixels"])[keep], r["pixels"], atol=1e-9)
    assert wrong_before >= 2 and dropped >= wrong_before and found >= 10
    # resume: results of ours with `checks` but no `marker_dropped` predate the check and are redone
    d = json.loads((tmp_path / "off.json").read_text())
    d["settings"].pop("max_marker_offset_px")  # a file from before the check has no such setting
    for cam in d["cameras"].values():
        for r in cam["images"].values():
            (r.get("checks") or {}).pop("marker_dropped", None)
    (tmp_path / "old.json").write_text(json.dumps(d))
    redone = detect_session(sess, spec, out=tmp_path / "old.json", workers=1, progress=False)
    assert all("marker_dropped" in r["checks"] for cam in redone.camera_names
               for r in redone.results(cam).values() if r["status"] == "found")
