"""Every reason a found checkerboard grid is rejected (board_checks), against truth from a known homography.

Images: a 9 x 7-square (8 x 6 inner corners) 30 mm board on paper with a 10 mm white margin, on a dark backing,
warped into a 1440 x 1080 image (cv2.warpPerspective); the true corners are the homography's image of the
board's corners. Grids that are wrong in the ways real detectors are wrong (a row on the border, turned,
shifted, a spec smaller or larger than the board) are built from the same homography.
"""
import dataclasses

import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration import board_detection as bd
from bubblebox_cal.calibration.board_checks import board_axis_angles, check_checkerboard, turned_views
from bubblebox_cal.calibration.board_detection import DetectionError, Detections, DetectorSettings, detect_session
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.cli.options import DETECTOR_CHOICES

BOARD = parse_target("checkerboard:8x6:0.03")
S = BOARD.square_size
MARGIN = 0.010
RES = 0.0005  # m per texture pixel
K = np.array([[2416.0, 0, 719.5], [0, 2416.0, 539.5], [0, 0, 1]])


def _texture():
    gw, gh = BOARD.size_m
    bk = MARGIN + 0.06
    w, h = int(round((gw + 2 * bk) / RES)), int(round((gh + 2 * bk) / RES))
    x = (np.arange(w) + 0.5) * RES - bk
    y = (np.arange(h) + 0.5) * RES - bk
    X, Y = np.meshgrid(x, y)
    paper = (X >= -MARGIN) & (X <= gw + MARGIN) & (Y >= -MARGIN) & (Y <= gh + MARGIN)
    grid = (X >= 0) & (X < gw) & (Y >= 0) & (Y < gh)
    black = grid & ((np.floor(X / S) + np.floor(Y / S)) % 2 == 0)
    img = np.where(paper, np.where(black, 20, 205), 12).astype(np.uint8)
    board_from_tex = np.array([[RES, 0, RES / 2 - bk], [0, RES, RES / 2 - bk], [0, 0, 1]])
    return img, board_from_tex


TEX, BOARD_FROM_TEX = _texture()


def _homography(rot_deg=(10.0, -15.0, 5.0), centre=(0.0, 0.0, 1.0)):
    """image_from_board (board metres, z = 0) for a board centred `centre` (m, camera frame), turned by
    rot_deg (x, y tilts, spin in its plane)."""
    rx, ry, rz = np.radians(rot_deg)
    R = cv2.Rodrigues(np.array([rx, ry, 0.0]))[0] @ cv2.Rodrigues(np.array([0, 0, rz]))[0]
    gw, gh = BOARD.size_m
    t = np.asarray(centre) - R @ np.array([gw / 2, gh / 2, 0.0])
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def _image(H, blur=1.0, noise=2.0, seed=0):
    img = cv2.warpPerspective(TEX, H @ BOARD_FROM_TEX, (1440, 1080), flags=cv2.INTER_AREA,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=90)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
    img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _project(H, pts):
    q = (H @ np.column_stack([pts, np.ones(len(pts))]).T).T
    return q[:, :2] / q[:, 2:]


def _grid(H, xs, ys):
    """Pixels of the grid of board points xs (columns) x ys (rows), row-major (m)."""
    X, Y = np.meshgrid(xs, ys)
    return _project(H, np.column_stack([X.ravel(), Y.ravel()]))


INNER_X = (np.arange(8) + 1) * S
INNER_Y = (np.arange(6) + 1) * S


def test_true_grid_passes_every_check():
    H = _homography()
    code, reason, m = check_checkerboard(_image(H), BOARD, _grid(H, INNER_X, INNER_Y), DetectorSettings())
    assert code is None, reason
    assert m["max_residual_sq"] < 0.02 and m["min_square_contrast"] > 0.5
    assert all(v > 0.3 for v in m["ring_alternation"].values())


def test_row_on_the_border_is_rejected():
    """The real failure: a column of 'corners' on the paper's edge against the backing (spacing 1 square +
    margin) in place of the last inner column."""
    H = _homography()
    xs = np.r_[INNER_X[1:], BOARD.size_m[0] + MARGIN]
    code, reason, _ = check_checkerboard(_image(H), BOARD, _grid(H, xs, INNER_Y), DetectorSettings())
    assert code in ("geometry", "border"), reason


def test_grid_on_the_squares_edge_is_a_border():
    """Corners on the lines where the last squares meet the margin (shifted a square right and down: the
    colours still match): regular spacing, every square a square, but no squares beyond two sides."""
    H = _homography()
    xs = np.r_[INNER_X[1:], BOARD.size_m[0]]
    ys = np.r_[INNER_Y[1:], BOARD.size_m[1]]
    code, reason, m = check_checkerboard(_image(H), BOARD, _grid(H, xs, ys), DetectorSettings())
    assert code == "border" and "bottom and right" in reason, (code, reason)
    assert m["max_residual_sq"] < 0.05  # the geometry alone cannot tell


def test_turned_grid_with_border_rows_is_rejected():
    """8 x 6 'corners' turned 90°: 6 inner rows + 2 border lines one way, 1 border + 5 inner the other."""
    H = _homography()
    gh = BOARD.size_m[1]
    xs = np.r_[-MARGIN, INNER_X[:5]]  # the detection's 6 rows run along the board's x
    ys = np.r_[-MARGIN, INNER_Y, gh + MARGIN]  # its 8 columns along the board's y
    Y, X = np.meshgrid(ys, xs)  # (6, 8)
    px = _project(H, np.column_stack([X.ravel(), Y.ravel()]))
    code, reason, _ = check_checkerboard(_image(H), BOARD, px, DetectorSettings())
    assert code is not None, reason


def test_shifted_grid_is_inverted():
    """A 7 x 5-corner board (8 x 6 squares: even, so the colour fixes the order) given in the mirrored order."""
    b = parse_target("checkerboard:7x5:0.03")
    H = _homography()
    # the 8 x 6 board's inner corners 0..6 x 1..5 seen as a 7 x 5 grid: its square (0, 0) is white
    px = _grid(H, INNER_X[:7], INNER_Y[1:])
    code, reason, _ = check_checkerboard(_image(H), b, px, DetectorSettings())
    assert code == "inverted", reason


def test_smaller_spec_than_the_board_is_beyond():
    b = parse_target("checkerboard:6x4:0.03")  # 7 x 5 squares: odd, the colour pattern matches
    H = _homography()
    px = _grid(H, INNER_X[1:7], INNER_Y[1:5])
    code, reason, _ = check_checkerboard(_image(H), b, px, DetectorSettings())
    assert code == "beyond" and "more squares" in reason, (code, reason)


def test_square_without_contrast_is_rejected():
    H = _homography()
    img = _image(H)
    quad = _project(H, np.array([[2 * S, 2 * S], [3 * S, 2 * S], [3 * S, 3 * S], [2 * S, 3 * S]]))
    cv2.fillConvexPoly(img, np.round(quad).astype(np.int32), 190)  # a reflection hiding a black square
    code, reason, _ = check_checkerboard(img, BOARD, _grid(H, INNER_X, INNER_Y), DetectorSettings())
    assert code == "contrast" and "row 2, column 2" in reason, (code, reason)


def test_displaced_corner_is_geometry():
    H = _homography()
    px = _grid(H, INNER_X, INNER_Y)
    px[20] += [9.0, -7.0]  # ~0.2 squares
    code, reason, _ = check_checkerboard(_image(H), BOARD, px, DetectorSettings())
    assert code == "geometry" and "corner 20" in reason, (code, reason)


def test_turned_views_against_consensus():
    angles = {k: np.radians(5 + k) for k in range(8)} | {8: np.radians(95.0)}
    assert set(turned_views(angles, 45.0)) == {8}
    assert turned_views(angles, 180.0) == {}  # off
    spread = {k: np.radians(k * 20.0) for k in range(9)}  # a session that turns the board on purpose
    assert turned_views(spread, 45.0) == {}
    H = _homography(rot_deg=(0, 0, 90))
    assert abs(np.degrees(board_axis_angles(BOARD, _grid(H, INNER_X, INNER_Y))) - 90) < 1


def _folder(tmp_path, homographies):
    d = tmp_path / "imgs"
    d.mkdir()
    truth = []
    for i, H in enumerate(homographies):
        cv2.imwrite(str(d / f"{i:03d}.png"), _image(H, seed=i))
        truth.append(_grid(H, INNER_X, INNER_Y))
    return d, truth


def test_session_finds_all_names_the_turned_view(tmp_path):
    Hs = [_homography((5 * k - 10, 8 - 4 * k, 3 * k), (0.05 * (k - 2), 0.0, 1.0 + 0.06 * k)) for k in range(6)]
    Hs.append(_homography((10, 5, 90), (0.0, 0.0, 1.1)))  # a real board really turned: named, not used
    d, truth = _folder(tmp_path, Hs)
    det = detect_session(d, BOARD, out=tmp_path / "d.json", workers=1, progress=False)
    cam = det.camera_names[0]
    res = det.results(cam)
    for k in range(6):
        r = res[k]
        assert r["status"] == "found" and r["detector"] == "classic", r.get("reason")
        px = np.asarray(r["pixels"])
        err = min(np.abs(px - truth[k]).max(), np.abs(px - truth[k][::-1]).max())
        assert err < 0.5
    assert res[6]["status"] == "rejected" and res[6]["reason_code"] == "turned"
    # in the file, with the format's new fields; an old reader's fields are unchanged
    again = Detections.load(tmp_path / "d.json")
    assert again.results(cam)[6]["reason_code"] == "turned" and len(again.observations(cam)) == 6
    assert any("turned" in line and "006.png" in line for line in bd.problem_lines(again))


def test_detect_cli_names_every_rejected_image(tmp_path, capsys):
    import json

    from bubblebox_cal.cli import main

    Hs = [_homography((5 * k - 10, 8 - 4 * k, 3 * k), (0.05 * (k - 2), 0.0, 1.0 + 0.06 * k)) for k in range(5)]
    Hs.append(_homography((10, 5, 90), (0.0, 0.0, 1.1)))
    d, _ = _folder(tmp_path, Hs)
    rc = main(["detect", str(d), "--target", BOARD.spec, "--out", str(tmp_path / "d.json"), "--workers", "1",
               "--no-progress", "--detector", "classic", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["counts"]["cam0"]["found"] == 5 and doc["counts"]["cam0"]["rejected"] == 1
    (frame, status, reason), = doc["problems"]["cam0"]
    assert frame == 5 and status == "rejected" and "turned" in reason


def test_allow_turned_boards_keeps_a_really_turned_board(tmp_path, capsys):
    """The turned check off (--allow-turned-boards): the board really turned 90° is used, with its true
    corners; a file made without the option is resumed (only the session-level pass is redone)."""
    import json

    from bubblebox_cal.cli import main

    Hs = [_homography((5 * k - 10, 8 - 4 * k, 3 * k), (0.05 * (k - 2), 0.0, 1.0 + 0.06 * k)) for k in range(5)]
    Hs.append(_homography((10, 5, 90), (0.0, 0.0, 1.1)))
    d, truth = _folder(tmp_path, Hs)
    out = tmp_path / "d.json"
    det = detect_session(d, BOARD, out=out, workers=1, progress=False)
    assert det.results("cam0")[5]["reason_code"] == "turned"
    assert "--allow-turned-boards" in det.results("cam0")[5]["reason"]
    rc = main(["detect", str(d), "--target", BOARD.spec, "--out", str(out), "--workers", "1", "--no-progress",
               "--allow-turned-boards", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["counts"]["cam0"]["found"] == 6 and doc["problems"]["cam0"] == []
    again = Detections.load(out)
    assert again.settings.max_turn_deg == 180
    r = again.results("cam0")[5]
    px = np.asarray(r["pixels"])
    assert r["status"] == "found" and "reason_code" not in r
    assert min(np.abs(px - truth[5]).max(), np.abs(px - truth[5][::-1]).max()) < 0.5
    # and back: without the option the same file rejects it again, nothing re-detected
    assert detect_session(d, BOARD, out=out, workers=1, progress=False).results("cam0")[5]["reason_code"] == "turned"


def test_spec_counting_squares_is_refused(tmp_path):
    Hs = [_homography((5 * k, -5 * k, 2 * k), (0.0, 0.0, 1.0 + 0.1 * k)) for k in range(4)]
    d, _ = _folder(tmp_path, Hs)
    with pytest.raises(DetectionError) as e:
        detect_session(d, "checkerboard:9x7:0.03", out=tmp_path / "d.json", workers=1, progress=False)
    assert "checkerboard:8x6:0.03" in str(e.value) and "inner corners" in str(e.value)


def test_spec_counting_squares_cli_exit_2(tmp_path, capsys):
    from bubblebox_cal.cli import main

    Hs = [_homography((5 * k, -5 * k, 2 * k), (0.0, 0.0, 1.0 + 0.1 * k)) for k in range(3)]
    d, _ = _folder(tmp_path, Hs)
    rc = main(["detect", str(d), "--target", "checkerboard:9x7:0.03", "--out", str(tmp_path / "d.json"),
               "--workers", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--target checkerboard:8x6:0.03" in err and "Traceback" not in err


def test_detector_option_choices_and_wrong_kind():
    assert DETECTOR_CHOICES == bd.DETECTORS
    with pytest.raises(DetectionError, match="--detector charuco"):
        bd.check_detector(BOARD, "charuco")
    with pytest.raises(DetectionError, match="ChArUco"):
        bd.check_detector(parse_target("charuco:10x7:0.03:0.022:DICT_5X5_100"), "sb")


def test_old_detections_file_loads_and_unchecked_results_are_redone(tmp_path):
    d, _ = _folder(tmp_path, [_homography()])
    det = detect_session(d, BOARD, out=tmp_path / "d.json", workers=1, progress=False)
    doc = det.to_dict()
    doc["settings"] = {k: doc["settings"][k] for k in ("min_corners", "max_blur_px", "max_marker_error",
                                                        "min_gap_px")}  # a version-1 file of before
    for r in doc["cameras"][det.camera_names[0]]["images"].values():
        for k in ("detector", "checks", "reason_code"):
            r.pop(k, None)
    import json

    (tmp_path / "old.json").write_text(json.dumps(doc))
    old = Detections.load(tmp_path / "old.json")
    assert old.settings == DetectorSettings() and len(old.observations(old.camera_names[0])) == 1
    again = detect_session(d, BOARD, out=tmp_path / "old.json", workers=1, progress=False)
    assert again.results(again.camera_names[0])[0]["detector"] == "classic"  # redone with the checks


@pytest.mark.parametrize("mode", ["classic", "sb"])
def test_each_detector_finds_the_board(tmp_path, mode):
    H = _homography()
    d, truth = _folder(tmp_path, [H])
    det = bd._Detector(BOARD, dataclasses.replace(DetectorSettings(), detector=mode))
    r = det.detect(next(d.iterdir()))
    assert r["status"] == "found" and r["detector"].startswith(mode), r.get("reason")
    px = np.asarray(r["pixels"])
    assert min(np.abs(px - truth[0]).max(), np.abs(px - truth[0][::-1]).max()) < 0.5
