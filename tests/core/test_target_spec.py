"""One target-spec parser for live capture feedback and calibration: both sides accept and refuse the same specs."""
from __future__ import annotations

import cv2
import pytest

from bubblebox_cal.calibration.targets import Board, parse_target
from bubblebox_core.target_spec import ARUCO_DICTIONARIES, TargetSpecError, parse_target_spec
from bubblebox_ctrl.board_feedback import BoardFinder


def test_aruco_names_are_exactly_opencvs():
    assert set(ARUCO_DICTIONARIES) == {n for n in dir(cv2.aruco) if n.startswith("DICT_")}


@pytest.mark.parametrize("spec", ["checkerboard:2x2:0.01", "checkerboard:9x6:0.025", "charuco:3x3:0.02:0.015:DICT_4X4_50",
                                  "charuco:10x7:0.030:0.022:DICT_5X5_100", "charuco:20x14:0.01:0.0075:DICT_APRILTAG_36h11"])
def test_accepted_everywhere(spec):
    t = parse_target_spec(spec)
    b = parse_target(spec)
    assert (b.kind, b.squares_x, b.squares_y, b.square_size) == (t.kind, t.squares_x, t.squares_y, t.square_size)
    assert parse_target(b.spec) == b  # the canonical spec parses back to the same board
    BoardFinder(spec)  # the capture side builds its detector from the same spec


@pytest.mark.parametrize("spec", ["checkerboard:1x6:0.025", "charuco:2x2:0.02:0.01:DICT_4X4_50",
                                  "charuco:10x7:0.03:0.03:DICT_5X5_100", "checkerboard:9x6:nan",
                                  "checkerboard:9x6:-0.02", "charuco:10x7:0.03:0.02:DICT_9X9_1",
                                  "checkerboard:9x6:0.025:extra", "circles:4x4:0.01"])
def test_refused_everywhere(spec):
    with pytest.raises(TargetSpecError):
        parse_target_spec(spec)
    with pytest.raises(TargetSpecError):
        parse_target(spec)


def test_board_fields_are_checked_like_specs():
    with pytest.raises(TargetSpecError, match="at least 3 x 3 squares"):
        Board("charuco", 2, 2, 0.02, 0.01, "DICT_4X4_50")
