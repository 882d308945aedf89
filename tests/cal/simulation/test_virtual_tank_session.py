"""Virtual sessions: rig descriptions and presets, pose generators, sessions readable by open_session with ground
truth that matches the images, the simulate CLI."""
import json

import cv2
import numpy as np
import pytest

from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.cli import main
from bubblebox_cal.simulation.board_sessions import load_ground_truth, simulate_session
from bubblebox_cal.simulation.pose_generators import BAD_KINDS, plan_session
from bubblebox_cal.simulation.rig_file import RigFileError, load_rig, preset_names
from bubblebox_core.session import open_session

SMALL_RIG = """
format = "bubblebox-rig"
version = 1
name = "small-test-rig"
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
lens = {model = "OPENCV", parameters = [230.0, 230.0, 159.5, 119.5, -0.04, 0.01, 0.0, 0.0], width = 320, height = 240}
housing = {kind = "flat", normal = [0.0, 0.0, 1.0], distance = 0.012, layers = [{thickness = 0.01, index = 1.4734}, {thickness = 0.078, index = "water"}, {thickness = 0.006, index = 1.4936}], outer_index = "water"}
pose = {position_m = [-0.206, 0.0, 0.0], look_at_m = [0.0, 0.0, 0.0]}
[[cameras]]
name = "cam1"
lens = {model = "PINHOLE", parameters = [230.0, 230.0, 159.5, 119.5], width = 320, height = 240}
housing = {kind = "dome", centre = [0.0, 0.0, 0.0], inner_radius = 0.043, thickness = 0.007, glass_index = 1.4734, outer_index = "water"}
pose = {position_m = [0.0, -0.200, 0.0], look_at_m = [0.0, 0.0, 0.0]}
"""
BOARD = parse_target("charuco:6x5:0.030:0.018:DICT_4X4_50")


@pytest.fixture
def small_rig(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text(SMALL_RIG)
    return load_rig(p)


def _axis_angle_deg(rig, a, b):
    za, zb = rig.rig_from_camera[a][:3, 2], rig.rig_from_camera[b][:3, 2]
    return np.degrees(np.arccos(np.clip(za @ zb, -1, 1)))


def test_presets_match_the_bubble_box_paper():
    assert set(preset_names()) >= {"bubblebox-deepsea", "bubblebox-flatport", "gopro-tank", "small-baseline"}
    expect = {"bubblebox-deepsea": (1024, 1024, 90, "dome"), "bubblebox-flatport": (1024, 1024, 90, "flat"),
              "gopro-tank": (1280, 720, 90, "flat"), "small-baseline": (1024, 1024, 20, "dome")}
    for name, (w, h, angle, housing) in expect.items():
        v = load_rig(name)
        rig = v.rig()
        assert rig.names == ["cam0", "cam1"]
        for c in rig.cameras.values():
            assert (c.width, c.height) == (w, h) and c.housing.kind == housing
            assert abs(c.housing.outer_index - 1.3343) < 1e-3  # fresh tank water, 20 °C
        assert abs(_axis_angle_deg(rig, "cam0", "cam1") - angle) < 0.5
        if v.corridor is not None:  # ~10 cm from the corridor (its inner face is 10 cm from the centre)
            for T in rig.rig_from_camera.values():
                assert 0.09 < np.linalg.norm(T[:2, 3]) - v.corridor.width / 2 < 0.115
        if name.startswith("bubblebox"):
            fx = rig.cameras["cam0"].lens.intrinsics()[0]
            assert abs(2 * np.degrees(np.arctan(w / 2 / fx)) - 70) < 1.0
    # flat-port preset: the corridor's 6 mm acrylic wall is the last layer of the stack, in water
    fp = load_rig("bubblebox-flatport").rig().cameras["cam0"].housing
    assert fp.layers[-1][0] == pytest.approx(0.006) and fp.layers[-1][1] == pytest.approx(1.4936)
    # in air, the flooded gap becomes air; the glass stays
    air = load_rig("bubblebox-flatport").rig("air").cameras["cam0"].housing
    assert air.outer_index == 1.0 and air.layers[1][1] == 1.0 and air.layers[0][1] == pytest.approx(1.4734)


def test_rig_file_errors_name_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL_RIG.replace('model = "PINHOLE"', 'model = "PINHOLEX"'))
    with pytest.raises(RigFileError, match=r"cameras\[1\].*PINHOLEX"):
        load_rig(bad)
    bad.write_text(SMALL_RIG.replace(", look_at_m = [0.0, 0.0, 0.0]}", "}", 1))
    with pytest.raises(RigFileError, match=r"cameras\[0\]\.pose: missing field 'look_at_m'"):
        load_rig(bad)
    bad.write_text("cameras = [")
    with pytest.raises(RigFileError, match="not valid TOML"):
        load_rig(bad)
    with pytest.raises(RigFileError, match="presets are"):
        load_rig("no-such-preset")


def test_good_plan_covers_both_images_with_stereo_frames(small_rig):
    rig = small_rig.rig()
    plans = plan_session(rig, BOARD, 14, corridor=small_rig.corridor, rng=np.random.default_rng(0))
    from bubblebox_cal.simulation.pose_generators import coverage_fraction
    from bubblebox_cal.simulation.render import corner_ground_truth
    stereo = 0
    cover = {n: [] for n in rig.names}
    tilts = []
    for p in plans:
        seen = 0
        for n in rig.names:
            px, vis = corner_ground_truth(rig.cameras[n], rig.camera_from_rig(n) @ p.rig_from_board, BOARD)
            cover[n].append(px[vis])
            seen += vis.sum() >= 6
            z = (rig.camera_from_rig(n) @ p.rig_from_board)[:3, 2]
            tilts.append(np.degrees(np.arccos(abs(z[2]))))
        stereo += seen == 2
    assert stereo >= 0.4 * len(plans)
    for n in rig.names:
        pts = np.concatenate(cover[n])
        assert coverage_fraction(rig, n, pts, np.ones(len(pts), bool)) > 0.75
    assert np.ptp(tilts) > 25


def image_coverage(rig, plans):
    from bubblebox_cal.simulation.pose_generators import coverage_fraction
    from bubblebox_cal.simulation.render import corner_ground_truth
    out = []
    for n in rig.names:
        pts = [corner_ground_truth(rig.cameras[n], rig.camera_from_rig(n) @ p.rig_from_board, BOARD)
               for p in plans]
        px = np.concatenate([a[v] for a, v in pts])
        out.append(coverage_fraction(rig, n, px, np.ones(len(px), bool)))
    return float(np.mean(out))


def test_bad_plans_are_bad(small_rig):
    rig = small_rig.rig()
    rng = np.random.default_rng(1)
    poor = plan_session(rig, BOARD, 6, kind="poor-coverage", corridor=small_rig.corridor, rng=rng)
    good = plan_session(rig, BOARD, 6, corridor=small_rig.corridor, rng=rng)
    assert image_coverage(rig, poor) < 0.6 * image_coverage(rig, good)
    missing = plan_session(rig, BOARD, 10, kind="missing-frames", corridor=small_rig.corridor, rng=rng)
    assert 0 < sum("cam1" not in p.cameras for p in missing) < 10 and all("cam0" in p.cameras for p in missing)
    blurred = plan_session(rig, BOARD, 8, kind="blurred", corridor=small_rig.corridor, rng=rng)
    assert sum(p.blur_sigma_px >= 2.5 and p.motion_blur_px >= 8 for p in blurred) >= 3
    half = plan_session(rig, BOARD, 5, kind="half-out", corridor=small_rig.corridor, rng=rng)
    from bubblebox_cal.simulation.render import corner_ground_truth
    for p in half:
        fr = [corner_ground_truth(rig.cameras[n], rig.camera_from_rig(n) @ p.rig_from_board, BOARD)[1].mean()
              for n in rig.names]
        assert any(0.1 < f < 0.85 for f in fr) and all(f < 0.85 for f in fr)
    assert set(BAD_KINDS) >= {"poor-coverage", "blurred", "half-out", "missing-frames"}
    # same seed, same plan
    a = plan_session(rig, BOARD, 4, corridor=small_rig.corridor, rng=np.random.default_rng(9))
    b = plan_session(rig, BOARD, 4, corridor=small_rig.corridor, rng=np.random.default_rng(9))
    assert all(np.array_equal(x.rig_from_board, y.rig_from_board) for x, y in zip(a, b))


def test_session_is_readable_and_ground_truth_matches_the_images(small_rig, tmp_path):
    out = tmp_path / "s"
    summary = simulate_session(out, small_rig, BOARD, 5, seed=4, kind="missing-frames", supersample=2,
                               noise_sigma=0.5, realistic=False, progress=False, durable=False)
    s = open_session(out)
    assert s.state == "complete" and s.manifest["source"] == "virtual-tank" and s.medium == "water"
    assert s.cameras == ["cam0", "cam1"] and len(s.frames("cam0")) == 5 and len(s.frames("cam1")) < 5
    assert summary["images"] == len(s.frames("cam0")) + len(s.frames("cam1"))
    assert s.frame("cam0", 2).meta["exposure_s"] > 0 and s.ground_truth_dir is not None
    gt = load_ground_truth(out)
    assert len(gt["frames"]) == 5 and gt["rig"].names == ["cam0", "cam1"]
    det = cv2.aruco.CharucoDetector(BOARD.cv2_board())
    checked = 0
    for fr in gt["frames"]:
        for name, c in fr["cameras"].items():
            vis = c["visible"]
            assert np.all((c["corners_px"][vis] >= -0.5) & (c["corners_px"][vis] <= [319.5, 239.5]))
            if not c["captured"]:
                assert s.frame(name, fr["frame"]) is None
                continue
            img = s.read_image(name, fr["frame"])
            assert img.shape == (240, 320) and img.dtype == np.uint8
            cc, ids, _, _ = det.detectBoard(img)
            if ids is None:
                continue
            ids = ids.ravel()
            assert vis[ids].all()
            err = np.linalg.norm(cc.reshape(-1, 2) - c["corners_px"][ids], axis=1)
            assert np.median(err) < 0.25
            checked += len(ids)
    assert checked > 20


def test_cli_simulates_an_in_air_session(small_rig, tmp_path, capsys):
    rig_file = tmp_path / "small.toml"
    out = tmp_path / "air"
    rc = main(["simulate", "--rig", str(rig_file), "--target", BOARD.spec, "--poses", "3", "--out", str(out),
               "--medium", "air", "--housing", "none", "--supersample", "1", "--json", "--seed", "2"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["images"] == 6 and doc["medium"] == "air"
    s = open_session(out)
    assert s.medium == "air" and s.manifest["meta"]["target"] == BOARD.spec
    truth = json.loads((out / "ground_truth" / "rig.json").read_text())
    assert all("housing" not in c for c in truth["cameras"])
    # an existing session is not overwritten; a missing rig file is an input error
    assert main(["simulate", "--rig", str(rig_file), "--poses", "3", "--out", str(out), "--no-progress"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["simulate", "--rig", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "x")]) == 2
    assert "no such rig file" in capsys.readouterr().err


def test_video_compression_changes_the_images_but_not_the_corners(small_rig, tmp_path):
    clean = simulate_session(tmp_path / "a", small_rig, BOARD, 2, seed=5, supersample=1, noise_sigma=0.0,
                             realistic=False, progress=False, durable=False)
    video = simulate_session(tmp_path / "b", small_rig, BOARD, 2, seed=5, supersample=1, noise_sigma=0.0,
                             realistic=False, video_codec="mp4v", progress=False, durable=False)
    assert clean["images"] == video["images"] == 4
    a, b = open_session(tmp_path / "a"), open_session(tmp_path / "b")
    ia, ib = a.read_image("cam0", 1).astype(int), b.read_image("cam0", 1).astype(int)
    assert 0.2 < np.abs(ia - ib).mean() < 8  # compression artefacts, same scene
    ga, gb = load_ground_truth(tmp_path / "a"), load_ground_truth(tmp_path / "b")
    ca, cb = (g["frames"][1]["cameras"]["cam0"]["corners_px"] for g in (ga, gb))
    assert np.array_equal(ca, cb, equal_nan=True)


def test_back_lit_plates_hide_a_board_behind_them(small_rig):
    from bubblebox_cal.simulation.pose_generators import board_pose
    from bubblebox_cal.simulation.render import PlateBackdrop, corner_ground_truth, render_radiance
    rig = small_rig.rig()
    cam = rig.cameras["cam0"]
    bd = PlateBackdrop(small_rig.plates, rig.camera_from_rig("cam0"), small_rig.surround_level)
    small = parse_target("checkerboard:4x3:0.02")
    for x, hidden in ((0.05, False), (0.16, True)):  # the +x plate's face is at x = +0.10 m
        T = rig.camera_from_rig("cam0") @ board_pose(small, [x, 0.0, 0.0], [-1.0, 0.0, 0.0])
        _, vis_free = corner_ground_truth(cam, T, small)
        _, vis = corner_ground_truth(cam, T, small, bd)
        assert vis_free.all() and vis.all() != hidden and (not hidden or not vis.any())
        rad, cov = render_radiance(cam, T, small, supersample=1, backdrop=bd)
        assert (cov.sum() == 0) == hidden
