"""Views for the adjustment from a capture session: detect the board (resumable), one View per found image."""
from __future__ import annotations

from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.board_detection import Detections, detect_session
from bubblebox_cal.calibration.targets import Board
from bubblebox_core.session import open_session


def detection_labels(path) -> dict:
    """{(camera, frame): "camera/frame (image file)"} of a detections file: how findings name the images."""

    det = Detections.load(path)
    return {(c, int(f)): f"{c}/{f} ({r.get('file')})" for c in det.camera_names for f, r in det.results(c).items()
            if r.get("file")}


def views_from_session(session, board: Board, *, progress: bool = True, min_corners: int = 6,
                       out=None, detector: str | None = None, report=None,
                       allow_turned: bool = False) -> tuple[list, list]:
    """(session camera names, views) — detection results are cached in the detections file `out` (default the
    session's detections.json; the CLIs pass one in their output folder, never the user's image folder).
    `detector`, `report`, `allow_turned`: as `detect_session` (`report` gets one line per image that is not
    used)."""

    sess = open_session(session) if not hasattr(session, "cameras") else session
    det = detect_session(sess, board, progress=progress, out=out, detector=detector, report=report,
                         allow_turned=allow_turned)
    X = board.corner_points()
    views = []
    for c in sess.cameras:
        for f, (ids, px) in det.observations(c).items():
            if len(ids) >= min_corners:
                views.append(View(c, int(f), X[ids], px, ids))
    return sess.cameras, views
