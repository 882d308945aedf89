"""Option definitions shared by several `bubblebox-cal` subcommands (one definition, one help text)."""
from __future__ import annotations

# = bubblebox_cal.calibration.board_detection.DETECTORS (kept here so that --help does not import numpy/OpenCV;
# tests/cal/calibration/test_board_checks.py checks they agree)
DETECTOR_CHOICES = ("auto", "classic", "sb", "charuco")


def add_detector_argument(p) -> None:
    """`--detector`: which board detector(s) every command that detects boards uses."""
    p.add_argument("--detector", choices=DETECTOR_CHOICES, default="auto",
                   help="board detector: auto (default; checkerboards: OpenCV's classic findChessboardCorners on "
                        "an illumination-flattened image, then findChessboardCornersSB on a half-size image, then "
                        "the classic detector on the raw image, then SB at full size, each found grid checked "
                        "before use; ChArUco targets: the ChArUco detector), classic, sb (SB, then its "
                        "exhaustive search), charuco")
    p.add_argument("--allow-turned-boards", action="store_true",
                   help="keep checkerboard views whose board is turned > 45 degrees in the image from the other "
                        "views' (by default such a view is rejected as a grid made of the board's border rows "
                        "when >= 80 %% of the camera's views agree on one orientation); give it when the board "
                        "really was turned")


def detection_kwargs(args) -> dict:
    """The detection options every detecting command passes on (`detect_session` / `views_from_session`)."""
    return {"detector": args.detector, "allow_turned": bool(getattr(args, "allow_turned_boards", False))}


def print_problem(line: str) -> None:
    """Report one unused image (board_detection.problem_lines) on stderr: stdout stays for the result/--json."""
    import sys

    print(f"skipped {line}", file=sys.stderr)
