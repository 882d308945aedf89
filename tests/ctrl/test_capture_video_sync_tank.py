"""Video flash-sync on the virtual tank's renders: two videos of the same rendered board poses, the RIGHT one
started 4.6 frames later, both with the sync flash on a rolling shutter. The extracted pairs must show the same
pose in both cameras (ground truth: the render schedule), and the offset must be the one built in."""
import math

import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.simulation.board_sessions import simulate_session
from bubblebox_cal.simulation.rig_file import load_rig
from bubblebox_core.session import open_session
from bubblebox_ctrl.video_sync import extract_pairs, read_brightness, synchronize

RIG = """
format = "bubblebox-rig"
version = 1
name = "sync-test-rig"
[water]
temperature_c = 20.0
salinity_psu = 0.0
[corridor]
width_m = 0.20
[[plates]]
side = "+x"
[[plates]]
side = "+y"
[[cameras]]
name = "cam0"
lens = {model = "PINHOLE", parameters = [230.0, 230.0, 159.5, 119.5], width = 320, height = 240}
pose = {position_m = [-0.206, 0.0, 0.0], look_at_m = [0.0, 0.0, 0.0]}
[[cameras]]
name = "cam1"
lens = {model = "PINHOLE", parameters = [230.0, 230.0, 159.5, 119.5], width = 320, height = 240}
pose = {position_m = [0.0, -0.200, 0.0], look_at_m = [0.0, 0.0, 0.0]}
"""
HOLD = 8            # video frames per rendered pose
POSES_START = 30.0  # true time (LEFT frames) of the first pose
FLASH_AT = 12.3     # true time of the flash onset
LAG = 4.6           # RIGHT frame j shows true time j + LAG
CODE = [1, 1, 0, 1, 0, 0, 1, 1, 1]


def _video(path, renders, time_of_frame, n, exposure=0.2):
    h, w = renders[0].shape
    on = [(FLASH_AT + j, FLASH_AT + j + 1) for j, b in enumerate(CODE) if b]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    rows = np.arange(h) / h
    for i in range(n):
        t = time_of_frame(i)
        p = int(np.clip((t + 0.5 - POSES_START) // HOLD, -1, len(renders) - 1))
        img = renders[p].astype(float) * 0.6 if p >= 0 else np.full((h, w), 70.0)
        a = t + rows
        lit = sum(np.clip(np.minimum(a + exposure, e) - np.maximum(a, s), 0, None) for s, e in on) / exposure
        vw.write(cv2.cvtColor(np.clip(img + 100 * lit[:, None], 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    vw.release()


def test_sync_on_virtual_tank_renders(tmp_path):
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(RIG)
    board = parse_target("charuco:6x5:0.030:0.018:DICT_4X4_50")
    simulate_session(tmp_path / "tank", load_rig(rig_file), board, 4, seed=3, supersample=1, progress=False,
                     durable=False)
    tank = open_session(tmp_path / "tank")
    idx = tank.synchronized_frames()
    assert len(idx) == 4
    renders = {c: [tank.read_image(c, k, cv2.IMREAD_GRAYSCALE) for k in idx] for c in ("cam0", "cam1")}
    n = int(POSES_START + HOLD * 4 + 4)
    _video(tmp_path / "L.mp4", renders["cam0"], lambda i: float(i), n)
    _video(tmp_path / "R.mp4", renders["cam1"], lambda j: j + LAG, n)

    res = synchronize(read_brightness(tmp_path / "L.mp4"), read_brightness(tmp_path / "R.mp4"))
    assert res.subframe_offset == pytest.approx(-LAG, abs=0.05)
    assert res.frame_offset == math.floor(FLASH_AT - LAG - 0.1) - math.floor(FLASH_AT - 0.1)
    assert res.confidence > 0.8

    extract_pairs(tmp_path / "L.mp4", tmp_path / "R.mp4", res, tmp_path / "pairs")
    s = open_session(tmp_path / "pairs")
    checked = 0
    for i in s.synchronized_frames():
        t = float(i)
        if not (POSES_START + 1 <= t < POSES_START + HOLD * 4 - 1) or (t - POSES_START) % HOLD in (0, HOLD - 1):
            continue  # the pose changes within +-1 frame: not an unambiguous check
        truth = int((t - POSES_START) // HOLD)
        for cam in ("cam0", "cam1"):
            img = s.read_image(cam, i, cv2.IMREAD_GRAYSCALE).astype(float)
            err = [np.mean(np.abs(img - 0.6 * r.astype(float))) for r in renders[cam]]
            assert int(np.argmin(err)) == truth, (i, cam, err)
        checked += 1
    assert checked >= 12
