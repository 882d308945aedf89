"""Board detection on real-looking renders (simulation/paper_board.py): a 9 x 7-square, 30 mm board printed on
paper with a white margin, held against a dark backing at 0.9-1.3 m from a 1440 x 1080 camera, in air and
behind a glass dome in water, with printing texture, glare, uneven light and defocus. Truth: the renderer's
forward-projected corners. Targets (issue 21): >= 99 % of the boards found, no wrong detection (a corner more
than 1 px from the truth). The bigger matrix and the timing: benchmarks/bench_board_detection.py --paper."""
import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.board_detection import detect_session
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.paper_board import PaperLook, held_board_poses, render_paper_view, tank_camera

BOARD = parse_target("checkerboard:8x6:0.03")
LOOKS = {
    "plain": PaperLook(margin_m=0.015),
    "glare": PaperLook(margin_m=0.012, glare=0.5, glare_at=(0.6, 0.4), uneven=0.2),
    "uneven+defocus": PaperLook(margin_m=0.010, uneven=0.5, uneven_angle_rad=2.0, defocus_px=2.0, noise=3.0),
    "narrow margin+texture": PaperLook(margin_m=0.004, texture=0.08, defocus_px=1.0),
}
PER_CELL = 2


@pytest.fixture(scope="module", params=["air", "water"])
def session(request, tmp_path_factory):
    medium = request.param
    cam = tank_camera(medium)
    surround = 0.30 if medium == "air" else 0.55
    poses = held_board_poses(cam, BOARD, PER_CELL * len(LOOKS), seed=3 if medium == "air" else 4)
    d = tmp_path_factory.mktemp(f"paper_{medium}")
    truth, cell = {}, {}
    for i, T in enumerate(poses):
        name = list(LOOKS)[i // PER_CELL]
        look = LOOKS[name].__class__(**{**LOOKS[name].__dict__, "surround": surround})
        img, corners, visible = render_paper_view(cam, T, BOARD, look, supersample=1, seed=i)
        assert visible.all()
        cv2.imwrite(str(d / f"{i:03d}.png"), img)
        truth[i], cell[i] = corners, name
    return medium, d, truth, cell


def test_every_board_found_none_wrong(session, tmp_path):
    medium, d, truth, cell = session
    det = detect_session(d, BOARD, out=tmp_path / "d.json", workers=1, progress=False)
    cam = det.camera_names[0]
    res = det.results(cam)
    found = wrong = 0
    for k, r in res.items():
        if r["status"] != "found":
            continue
        found += 1
        px = np.asarray(r["pixels"])
        ids = np.asarray(r["ids"])
        g = truth[k]
        # 9 x 7 squares: the board looks the same after a half turn; either order is the right board
        err = min(np.linalg.norm(px - g[ids], axis=1).max(), np.linalg.norm(px - g[::-1][ids], axis=1).max())
        wrong += err > 1.0
    problems = [(k, cell[k], r["status"], r.get("reason")) for k, r in res.items() if r["status"] != "found"]
    assert found >= 0.99 * len(truth), (medium, problems)
    assert wrong == 0, medium


def test_squares_counted_spec_is_refused(session, tmp_path):
    from bubblebox_cal.calibration.board_detection import DetectionError

    medium, d, _, _ = session
    with pytest.raises(DetectionError, match=r"--target checkerboard:8x6:0\.03"):
        detect_session(d, "checkerboard:9x7:0.03", out=tmp_path / "d.json", workers=1, progress=False)
