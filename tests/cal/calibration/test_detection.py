"""Detection against independent truth: board images warped by a known homography (cv2.warpPerspective)."""
import json

import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.board_detection import (
    DetectionError,
    Detections,
    DetectorSettings,
    _Detector,
    detect_session,
)
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_core.session import CameraInfo, SessionWriter
from ti_synth import random_poses, render_view

K = np.array([[900.0, 0, 511.5], [0, 900.0, 511.5], [0, 0, 1]])
CHARUCO = "charuco:10x7:0.03:0.022:DICT_5X5_100"
CHECKER = "checkerboard:9x6:0.03"


def _views(spec, n, seed, **kw):
    b = parse_target(spec)
    rng = np.random.default_rng(seed)
    return b, [render_view(b, K, T, (1024, 1024), noise=2.0, rng=rng, **kw)
               for T in random_poses(b, n, rng)]


@pytest.mark.parametrize("spec", [CHECKER, CHARUCO])
def test_corners_match_truth(tmp_path, spec):
    b, views = _views(spec, 3, 1)
    det = _Detector(b, DetectorSettings())
    for i, (img, truth) in enumerate(views):
        cv2.imwrite(str(tmp_path / f"{i}.png"), img)
        r = det.detect(tmp_path / f"{i}.png")
        assert r["status"] == "found", r
        ids, px = np.asarray(r["ids"]), np.asarray(r["pixels"])
        assert len(ids) >= 0.9 * b.n_corners
        err = np.linalg.norm(px - truth[ids], axis=1)
        assert np.sqrt(np.mean(err ** 2)) < 0.15 and err.max() < 0.5
        q = r["quality"]
        assert 0.02 < q["board_area"] < 0.5 and q["contrast"] > 0.5 and q["blur_px"] < 1.5


def test_charuco_partial_view_gives_true_ids(tmp_path):
    """Board half out of the image (as at 45 deg in a 90 deg rig): the visible corners keep their ids."""
    b = parse_target(CHARUCO)
    T = random_poses(b, 1, np.random.default_rng(5), distance=(0.4, 0.4), tilt_deg=(40, 40))[0]
    T[0, 3] += 0.25  # about a third of the board falls off the right edge
    img, truth = render_view(b, K, T, (1024, 1024), noise=2.0)
    cv2.imwrite(str(tmp_path / "p.png"), img)
    r = _Detector(b, DetectorSettings()).detect(tmp_path / "p.png")
    assert r["status"] == "found"
    ids = np.asarray(r["ids"])
    inside = np.flatnonzero((truth[:, 0] > 20) & (truth[:, 0] < 1004))
    assert 10 <= len(ids) < b.n_corners and set(ids) <= set(range(b.n_corners))
    assert len(set(ids) & set(inside)) >= 0.8 * len(inside)
    assert np.linalg.norm(np.asarray(r["pixels"]) - truth[ids], axis=1).max() < 0.5


def test_blur_and_too_few_corners_rejected_with_reason(tmp_path):
    b, views = _views(CHARUCO, 1, 2, blur=2.5)
    cv2.imwrite(str(tmp_path / "b.png"), views[0][0])
    r = _Detector(b, DetectorSettings(max_blur_px=1.5)).detect(tmp_path / "b.png")
    assert r["status"] == "rejected" and r["reason"].startswith("blur") and r["quality"]["blur_px"] > 1.5
    assert _Detector(b, DetectorSettings()).detect(tmp_path / "b.png")["status"] == "found"
    b, views = _views(CHARUCO, 1, 2, blur=5.0)
    cv2.imwrite(str(tmp_path / "c.png"), views[0][0])
    r = _Detector(b, DetectorSettings()).detect(tmp_path / "c.png")
    assert r["status"] == "not_found" and "blurred" in r["reason"]
    _, views = _views(CHARUCO, 1, 2)
    cv2.imwrite(str(tmp_path / "s.png"), views[0][0])
    r = _Detector(b, DetectorSettings(min_corners=200)).detect(tmp_path / "s.png")
    assert r["status"] == "rejected" and "too few corners" in r["reason"]


def test_wrong_spec_is_explained(tmp_path):
    _, views = _views(CHARUCO, 1, 3)
    cv2.imwrite(str(tmp_path / "c.png"), views[0][0])
    swapped = _Detector(parse_target("charuco:7x10:0.03:0.022:DICT_5X5_100"), DetectorSettings())
    r = swapped.detect(tmp_path / "c.png")
    assert r["status"] == "not_found" and "layout" in r["reason"] and "swapped" in r["reason"]
    marker = _Detector(parse_target("charuco:10x7:0.03:0.016:DICT_5X5_100"), DetectorSettings())
    r = marker.detect(tmp_path / "c.png")
    assert r["status"] == "rejected" and "wrong marker size" in r["reason"]
    _, views = _views(CHECKER, 1, 3)
    cv2.imwrite(str(tmp_path / "k.png"), views[0][0])
    r = _Detector(parse_target("checkerboard:8x6:0.03"), DetectorSettings()).detect(tmp_path / "k.png")
    assert r["status"] == "not_found" and "8 x 6" in r["reason"]


def _write_session(root, spec, n, seed, cams=("cam0", "cam1"), meta=None):
    b, views = _views(spec, n, seed)
    with SessionWriter(root, [CameraInfo(c, 1024, 1024) for c in cams], source="virtual-tank", medium="air",
                       meta=meta or {}, durable=False) as w:
        for i, (img, _) in enumerate(views):
            for c in cams:
                w.write_frame(c, i, img)
    return b, views


def test_session_parallel_resume_and_bad_images(tmp_path):
    root = tmp_path / "s"
    b, views = _write_session(root, CHARUCO, 4, 4)
    # a truncated PNG and a garbage file, both listed in frames.jsonl
    data = (root / "cam0" / "000001.png").read_bytes()
    (root / "cam0" / "000001.png").write_bytes(data[: len(data) // 2])
    (root / "cam1" / "000002.png").write_bytes(b"not an image at all")
    det = detect_session(root, CHARUCO, workers=2, progress=False)
    c0, c1 = det.results("cam0"), det.results("cam1")
    assert c0[1]["status"] == "unreadable" and "truncated" in c0[1]["reason"]
    assert c1[2]["status"] == "unreadable"
    assert det.counts("cam0")["found"] == 3 and det.counts("cam1")["found"] == 3
    obs = det.observations("cam0")
    assert sorted(obs) == [0, 2, 3]
    ids, px = obs[3]
    assert np.linalg.norm(px - views[3][1][ids], axis=1).max() < 0.5
    # the file on disk is complete JSON and loads back equal
    loaded = Detections.load(root / "detections.json")
    assert loaded.board == b and sorted(loaded.observations("cam1")) == [0, 1, 3]
    assert json.loads((root / "detections.json").read_text())["format"] == "bubblebox-detections"
    # resume: a finished image is not redone (its file is now garbage, the result stays), unreadable retried
    (root / "cam0" / "000000.png").write_bytes(b"garbage")
    (root / "cam0" / "000001.png").write_bytes(data)
    again = detect_session(root, CHARUCO, workers=1, progress=False)
    assert again.results("cam0")[0]["status"] == "found"
    assert again.results("cam0")[1]["status"] == "found"
    fresh = detect_session(root, CHARUCO, workers=1, progress=False, resume=False)
    assert fresh.results("cam0")[0]["status"] == "unreadable"
    with pytest.raises(DetectionError, match="made with target"):
        detect_session(root, "charuco:10x7:0.03:0.02:DICT_5X5_100", progress=False)


def test_folders_and_errors(tmp_path):
    b, views = _views(CHECKER, 2, 6)
    for d in ("left", "right"):
        (tmp_path / d).mkdir()
        for i, (img, _) in enumerate(views):
            cv2.imwrite(str(tmp_path / d / f"IMG_{i:04d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    det = detect_session(tmp_path / "left", CHECKER, out=tmp_path / "d1.json", progress=False)
    assert det.camera_names == ["cam0"] and det.counts("cam0")["found"] == 2
    det = detect_session([tmp_path / "left", tmp_path / "right"], CHECKER, out=tmp_path / "d2.json",
                         progress=False)
    assert det.camera_names == ["cam0", "cam1"] and det.counts("cam1")["found"] == 2
    ids, px = det.observations("cam1")[1]
    assert np.linalg.norm(px - views[1][1][ids], axis=1).max() < 0.6  # JPEG
    empty = tmp_path / "empty"
    with SessionWriter(empty, [CameraInfo("cam0", 64, 64)], source="capture", durable=False):
        pass
    with pytest.raises(DetectionError, match=f"{empty}.*no frames"):
        detect_session(empty, CHECKER, progress=False)
    with pytest.raises(DetectionError, match="no such session"):
        detect_session(tmp_path / "nope", CHECKER, progress=False)
    rec = tmp_path / "rec"
    _write_session(rec, CHECKER, 1, 7, cams=("cam0",), meta={"target": CHARUCO})
    with pytest.raises(DetectionError, match="recorded with target"):
        detect_session(rec, CHECKER, progress=False)


def test_checkerboard_ids_follow_the_board_under_a_half_turn(tmp_path):
    """9x6 inner corners = 10x7 squares: not symmetric under a half turn, so ids must stay on the board."""
    from bubblebox_cal.geometry.poses import matrix_from_rt

    b = parse_target(CHECKER)
    det = _Detector(b, DetectorSettings())
    w, h = b.size_m
    for k, angle in enumerate((0.0, np.pi, np.pi / 2 + 0.2, -np.pi / 2 - 0.3)):
        T = matrix_from_rt([0.25, -0.2, angle], [0, 0, 0])
        T[:3, 3] = np.array([0.01, -0.01, 0.6]) - T[:3, :3] @ np.array([w / 2, h / 2, 0])
        img, truth = render_view(b, K, T, (1024, 1024), noise=2.0)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img)
        r = det.detect(tmp_path / f"{k}.png")
        assert r["status"] == "found"
        err = np.linalg.norm(np.asarray(r["pixels"]) - truth[np.asarray(r["ids"])], axis=1)
        assert err.max() < 0.5, angle
