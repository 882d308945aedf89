"""Live board feedback: the quick finder on boards drawn by OpenCV itself, coverage counting, spec errors."""
import cv2
import numpy as np
import pytest

from bubblebox_core.target_spec import TargetSpecError, parse_target_spec
from bubblebox_ctrl.board_feedback import BoardFinder, Coverage


def _canvas_with(board_img, at, size=(700, 1000)):
    canvas = np.full(size, 255, np.uint8)
    y, x = at
    canvas[y:y + board_img.shape[0], x:x + board_img.shape[1]] = board_img
    return canvas


def test_charuco_found_and_coverage_counts_its_cells():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    board = cv2.aruco.CharucoBoard((10, 7), 0.030, 0.022, d)
    img = _canvas_with(board.generateImage((400, 280), marginSize=10), (30, 40))  # top-left third
    finder = BoardFinder("charuco:10x7:0.030:0.022:DICT_5X5_100")
    ok, pts = finder.find(img)
    assert ok and len(pts) >= 4 * 20
    assert pts[:, 0].min() >= 40 and pts[:, 0].max() <= 440 and pts[:, 1].max() <= 310
    cov = Coverage(1000, 700, cells=3)
    cov.add(pts)
    cov.add(pts)
    expected = np.zeros((3, 3), int)
    expected[0, 0] = expected[0, 1] = expected[1, 0] = expected[1, 1] = 2  # x 40..440 of 1000, y 30..310 of 700
    assert np.array_equal(cov.counts, expected) and cov.empty_cells() == 5
    assert not finder.find(np.full((700, 1000), 128, np.uint8))[0]


def test_checkerboard_found_in_the_right_place():
    sq = 30
    pattern = ((np.add.outer(np.arange(7 * sq) // sq, np.arange(10 * sq) // sq) % 2) * 255).astype(np.uint8)
    img = _canvas_with(np.pad(pattern, 20, constant_values=255), (400, 600))  # bottom-right
    ok, pts = BoardFinder(parse_target_spec("checkerboard:9x6:0.025")).find(img)
    assert ok and len(pts) == 54
    # OpenCV's inner corners sit on the square grid: x = 620 + k*30, y = 420 + j*30 for k in 1..9, j in 1..6
    assert np.allclose(np.sort(np.unique(np.round(pts[:, 0]))), 620 + 30 * np.arange(1, 10), atol=1.5)
    assert np.allclose(np.sort(np.unique(np.round(pts[:, 1]))), 420 + 30 * np.arange(1, 7), atol=1.5)
    assert not BoardFinder("checkerboard:8x6:0.025").find(img)[0]  # wrong size: not found


@pytest.mark.parametrize("spec,msg", [("circles:4x4:0.01", "unknown board kind"),
                                      ("checkerboard:9x6", "3 ':'-separated fields"),
                                      ("checkerboard:9by6:0.025", "COLSxROWS"),
                                      ("charuco:10x7:0.03:0.04:DICT_5X5_100", "marker size must be smaller"),
                                      ("charuco:10x7:0.03:0.02:DICT_9X9_1", "unknown ArUco dictionary")])
def test_target_spec_errors(spec, msg):
    with pytest.raises(TargetSpecError, match=msg):
        parse_target_spec(spec)


def test_duration_parsing():
    from bubblebox_ctrl.units import parse_duration_s
    assert parse_duration_s("2ms") == pytest.approx(0.002)
    assert parse_duration_s("500us") == pytest.approx(5e-4)
    assert parse_duration_s("0.25") == 0.25
    with pytest.raises(ValueError, match="--exposure 'fast'"):
        parse_duration_s("fast", "--exposure")


def test_ctrl_works_without_aravis_and_never_imports_bubblebox_cal():
    import subprocess
    import sys
    code = (
        "import sys; sys.modules['gi'] = None\n"  # as if PyGObject/Aravis were not installed
        "import bubblebox_ctrl.cli, bubblebox_ctrl.capture, bubblebox_ctrl.cameras.aravis, bubblebox_ctrl.video_sync\n"
        "import bubblebox_ctrl.board_feedback, bubblebox_ctrl.commands.capture, bubblebox_ctrl.commands.cameras\n"
        "import bubblebox_ctrl.commands.sync_videos\n"
        "assert not [m for m in sys.modules if m.startswith('bubblebox_cal')], 'bubblebox_ctrl imported bubblebox_cal'\n"
        "from bubblebox_ctrl.cameras.aravis import CameraError, discover\n"
        "try:\n    discover()\nexcept CameraError as e:\n    print(e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "Aravis 0.8 is not available" in r.stdout and "gir1.2-aravis-0.8" in r.stdout
