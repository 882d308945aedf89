"""Bubble simulator: the paper's Table 1 scene, diameter distributions, ground truth of visibility and
overlaps, three cameras, blur, the ray cache. Truth is checked against independent derivations: projections of
the true ellipsoids' surface points with Rig.project, thin-lens formulas, rig poses."""
import json

import cv2
import numpy as np
import pytest

from bubblebox_cal.cli import main
from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation.rig_file import load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig("bubblebox-flatport").rig("water")


@pytest.fixture(scope="module")
def rig3():
    return load_rig("bubblebox-flatport-3cam").rig("water")


def _surface(st, n=24):
    """Surface points (n*2n, 3) of the true ellipsoid of a bubble state (rig frame)."""
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False))
    u = np.c_[(np.sin(th) * np.cos(ph)).ravel(), (np.sin(th) * np.sin(ph)).ravel(), np.cos(th).ravel()]
    return st["centre_m"] + (u * st["semi_axes_m"]) @ st["rig_from_bubble"].T


def _project_all(rig, cam, P):
    """Projections of rig-frame points, off-imager ones kept (independent of the renderer's boxes)."""
    from bubblebox_cal.geometry import poses
    return rig.cameras[cam].project_valid(poses.transform(rig.camera_from_rig(cam), P), check_image=False)[0]


def _bubble(i=0, x=0.0, y=0.0, z=0.0, d=0.005, rise=0.36, aspect=1.2, birth=-np.inf):
    return S.BubbleSpec(i, 0, d, np.array([x, y, z]), rise, 0.0, 4.0, 0.0, 0.0, aspect, 0.0, birth)


# ------------------------------------------------------------------------------------------------ diameters
def test_diameter_specs_and_their_distributions():
    rng = np.random.default_rng(0)
    d = S.sample_diameters("uniform:0.002:0.004", 20000, rng)
    assert d.min() >= 0.002 and d.max() <= 0.004 and abs(d.mean() - 0.003) < 2e-5
    d = S.sample_diameters((0.002, 0.004), 100, rng)
    assert d.min() >= 0.002 and d.max() <= 0.004
    d = S.sample_diameters("normal:0.004:0.0005", 20000, rng)
    assert abs(d.mean() - 0.004) < 2e-5 and abs(d.std() - 0.0005) < 2e-5
    d = S.sample_diameters("lognormal:0.004:0.2", 20000, rng)
    assert abs(np.median(d) - 0.004) < 4e-5 and abs(np.log(d).std() - 0.2) < 0.005
    assert S.parse_diameter_spec("2:6", scale=1e-3) == ("uniform", 0.002, 0.006)
    for bad in ("4", "normal:4", "gauss:4:1", "lognormal:4:3", "6:2", "a:b", "uniform:0:5", "normal:4:-1"):
        with pytest.raises(S.DiameterSpecError, match="--diameter-mm"):
            S.parse_diameter_spec(bad, scale=1e-3, what="--diameter-mm")
    # the random scene takes a spec too; (min, max) keeps the old draws
    b = S.random_bubbles(50, seed=2, diameter_m="normal:0.003:0.0003")
    assert abs(np.mean([x.diameter_m for x in b]) - 0.003) < 2e-4


# ------------------------------------------------------------------------------------------------ Table 1 scene
def test_paper_table1_scene_matches_the_paper_and_is_born_below_the_view(rig):
    bs = S.paper_table1_bubbles(0)
    assert len(bs) == 300 and {b.plume for b in bs} == {0, 1, 2}
    V = np.pi / 6 * np.array([b.diameter_m for b in bs]) ** 3
    assert V.mean() == pytest.approx(42.62e-9, rel=1e-12)
    assert np.mean([b.rise_m_s for b in bs]) == pytest.approx(0.3594, rel=1e-12)
    assert np.std([b.rise_m_s for b in bs]) > 0.01                      # a spread of speeds
    # plume sources at distinct x and y
    src = np.array([np.mean([b.start_m[:2] for b in bs if b.plume == p], 0) for p in range(3)])
    assert np.min(np.abs(np.subtract.outer(src[:, 0], src[:, 0])) + 9 * np.eye(3)) > 0.02
    assert np.min(np.abs(np.subtract.outer(src[:, 1], src[:, 1])) + 9 * np.eye(3)) > 0.02
    # born over time below every view: at its birth each bubble's projection is below the image in both cameras
    births = np.array([b.birth_s for b in bs])
    assert births.min() >= 0 and births.max() < 100 / 20 and np.ptp(births) > 4.0
    for cam in ("cam0", "cam1"):
        top = np.array([_project_all(rig, cam, _surface(S.bubble_state(b, b.birth_s)))[:, 1].min() for b in bs])
        assert np.all(top > rig.cameras[cam].height - 0.5)
    # a distribution of one's own is used as drawn (not scaled to the paper's mean)
    own = S.paper_table1_bubbles(0, diameter_m=(0.002, 0.003), rise_m_s=(0.25, 0.01))
    d = np.array([b.diameter_m for b in own])
    assert d.min() >= 0.002 and d.max() <= 0.003
    assert abs(np.mean([b.rise_m_s for b in own]) - 0.25) < 0.003
    # volume is kept over time; the vertical speed is exactly the truth's rise speed
    b = bs[17]
    sts = [S.bubble_state(b, t) for t in np.linspace(b.birth_s, b.birth_s + 1, 9)]
    np.testing.assert_allclose([4 / 3 * np.pi * s["semi_axes_m"].prod() for s in sts], np.pi / 6 * b.diameter_m ** 3,
                               rtol=1e-12)
    z = np.array([s["centre_m"][2] for s in sts])
    np.testing.assert_allclose(np.diff(z) / (1 / 8), b.rise_m_s, rtol=1e-9)


def test_every_table1_bubble_is_fully_inside_all_three_images_for_3_frames(rig3):
    """Independent of the renderer: project each bubble's true surface points at every frame (cam0, cam1 and
    the 20° cam2 of the 3-camera rig; cam0/cam1 are those of bubblebox-flatport)."""
    rig = rig3
    bs = S.paper_table1_bubbles(0)
    W, H = 1024, 1024
    counts = np.zeros(len(bs), int)
    for f in range(100):
        t = f / 20.0
        sts = [S.bubble_state(b, t) for b in bs]
        cand = [s for s in sts if s["born"] and -0.14 < s["centre_m"][2] < 0.14]
        if not cand:
            continue
        P = np.concatenate([_surface(s, 10) for s in cand])
        ok = np.ones(len(cand), bool)
        for cam in ("cam0", "cam1", "cam2"):
            px = _project_all(rig, cam, P).reshape(len(cand), -1, 2)
            inside = np.all((px > 0.5) & (px < np.array([W, H]) - 1.5), axis=(1, 2))
            ok &= inside
        for s, k in zip(cand, ok):
            counts[s["id"]] += k
    assert counts.min() >= 3, np.argsort(counts)[:5]


@pytest.fixture(scope="module")
def small_table1(tmp_path_factory):
    """A reduced Table 1 scene (12 bubbles over 30 frames), rendered: its truth to check independently."""
    out = tmp_path_factory.mktemp("t1") / "seq"
    rig = load_rig("bubblebox-flatport").rig("water")
    bs = S.paper_table1_bubbles(3, n=12, frames=30)
    truth = S.simulate_sequence(rig, out, bs, frames=30, fps=20.0, noise=0.0, rig_name="bubblebox-flatport")
    return {"out": out, "truth": truth, "bubbles": bs, "rig": rig}


@pytest.mark.xdist_group("sim-small-table1")
def test_truth_visibility_against_projections(small_table1):
    T, bs, rig = small_table1["truth"], small_table1["bubbles"], small_table1["rig"]
    saved = json.loads((small_table1["out"] / "ground_truth" / "bubbles.json").read_text())
    assert saved["bubbles"] == json.loads(json.dumps(T["bubbles"]))
    W = H = 1024
    checked = 0
    for f in range(30):
        for b, row in zip(bs, T["per_frame"][f]["bubbles"]):
            st = S.bubble_state(b, f / 20.0)
            assert row["born"] == st["born"]
            for cam in ("cam0", "cam1"):
                px = _project_all(rig, cam, _surface(st, 40))
                lo, hi = px.min(0), px.max(0)
                if not st["born"]:
                    assert not row["in_view"][cam]
                    continue
                inside = np.all(lo > 0.5) and np.all(hi < np.array([W, H]) - 1.5)
                near_edge = np.any(np.abs(np.r_[lo - 0.5, np.array([W, H]) - 1.5 - hi]) < 0.5)
                if not near_edge:
                    assert row["fully_visible"][cam] == inside, (f, b.id, cam)
                    checked += 1
                visible = np.all(hi > -0.5) and np.all(lo < np.array([W, H]) - 0.5)
                if np.all(hi > 0.5) and np.all(lo < np.array([W, H]) - 1.5):
                    assert row["in_view"][cam]
                elif not visible:
                    assert not row["in_view"][cam]
    assert checked > 200
    for b in T["bubbles"]:
        fv = b["frames_fully_visible"]
        assert b["frames_visible_all"] == sorted(set(fv["cam0"]) & set(fv["cam1"]))
        assert len(b["frames_visible_all"]) >= 3
        assert b["birth_frame"] == int(np.ceil(b["birth_s"] * 20 - 1e-9))
        assert all(f >= b["birth_frame"] for f in b["frames_in_view"]["cam0"])


@pytest.mark.xdist_group("sim-small-table1")
def test_silhouette_area_and_centroid_against_projected_ellipsoid(small_table1):
    T, bs, rig = small_table1["truth"], small_table1["bubbles"], small_table1["rig"]
    img = None
    n = 0
    for f in (12, 20):
        for b, row in zip(bs, T["per_frame"][f]["bubbles"]):
            if not row["fully_visible"]["cam1"]:
                continue
            st = S.bubble_state(b, f / 20.0)
            px = _project_all(rig, "cam1", _surface(st, 60)).astype(np.float32)
            hull = cv2.convexHull(px)
            area = cv2.contourArea(hull)
            m = cv2.moments(hull)
            c = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
            sil = row["silhouette"]["cam1"]
            assert sil["area_px"] == pytest.approx(area, rel=0.02)
            np.testing.assert_allclose(sil["centroid_px"], c, atol=0.15)
            # and the image really is dark there
            img = cv2.imread(str(small_table1["out"] / "cam1" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            u, v = np.rint(c).astype(int)
            assert img[v, u] < 0.85 * 255
            n += 1
    assert n >= 4


def test_overlaps_are_recorded_per_camera(tmp_path, rig):
    # two bubbles one behind the other along cam0's view (+x), side by side for cam1 (looking along +y)
    bs = [_bubble(0, x=-0.02, y=0.0, z=0.0), _bubble(1, x=0.02, y=0.0, z=0.001), _bubble(2, x=0.0, y=0.0, z=0.05)]
    T = S.simulate_sequence(rig, tmp_path / "s", bs, frames=1, fps=20.0, noise=0.0)
    ov = T["per_frame"][0]["overlaps"]
    assert ov["cam0"] == [[0, 1]] and ov["cam1"] == []
    sil = T["per_frame"][0]["bubbles"][1]["silhouette"]["cam0"]
    assert sil["area_px"] > 100  # the hidden bubble's silhouette is still recorded (occluded or not)
    front = T["per_frame"][0]["bubbles"][0]["silhouette"]["cam0"]      # bubble 0 is nearer to cam0 (x = -0.02)
    assert front["visible_area_px"] == front["area_px"]
    assert sil["visible_area_px"] < 0.5 * sil["area_px"]             # bubble 1 is mostly hidden behind it
    side = T["per_frame"][0]["bubbles"][1]["silhouette"]["cam1"]
    assert side["visible_area_px"] == side["area_px"]
    assert T["summary"]["overlaps"]["cam0"]["overlapping"] == 2
    iso = [b["frames_isolated_all"] for b in T["bubbles"]]
    assert iso == [[], [], [0]] and T["summary"]["bubbles_never_isolated"] == 2


# ------------------------------------------------------------------------------------------------ three cameras
def test_three_camera_rig_geometry_and_bundle(tmp_path, rig, rig3):
    from bubblebox_cal.bundle.format import make_bundle, write_bundle
    from bubblebox_cal.bundle.loader import load_bundle

    z = {c: rig3.rig_from_camera[c][:3, 2] for c in rig3.names}
    assert rig3.names == ["cam0", "cam1", "cam2"]
    assert np.degrees(np.arccos(z["cam0"] @ z["cam2"])) == pytest.approx(20.0, abs=1e-6)
    assert np.degrees(np.arccos(z["cam0"] @ z["cam1"])) == pytest.approx(90.0, abs=1e-9)
    assert abs(z["cam2"][2]) < 1e-12                                    # horizontal, rotated about +z
    np.testing.assert_allclose(rig3.rig_from_camera["cam0"], rig.rig_from_camera["cam0"], atol=1e-15)
    # cam2 is cam0 rotated 20° about the corridor axis, housing included: a point rotated with it projects the same
    a = np.radians(20.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    P = np.random.default_rng(1).uniform(-0.06, 0.06, size=(200, 3))
    np.testing.assert_allclose(rig3.project("cam2", P @ Rz.T), rig3.project("cam0", P), atol=2e-4)
    vr = load_rig("bubblebox-flatport-3cam")
    path = write_bundle(make_bundle(rig3, water=vr.water_index, method="test", operator="t"), tmp_path / "b.json")
    loaded = load_bundle(path, allow_unvalidated=True)
    assert loaded.names == ["cam0", "cam1", "cam2"]
    for c in loaded.names:
        np.testing.assert_allclose(loaded.project(c, P), rig3.project(c, P), atol=1e-9)


def test_cli_three_cameras_and_camera_choice(tmp_path, capsys):
    out = tmp_path / "s3"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport-3cam", "--bubbles", "2", "--frames", "2",
                 "--out", str(out), "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["cameras"] == ["cam0", "cam1", "cam2"]
    assert all(len(list((out / c).glob("*.png"))) == 2 for c in doc["cameras"])
    T = json.loads((out / "ground_truth" / "bubbles.json").read_text())
    assert set(T["per_frame"][0]["bubbles"][0]["in_view"]) == {"cam0", "cam1", "cam2"}
    out2 = tmp_path / "s2"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport-3cam", "--cameras", "cam0,cam2", "--bubbles", "1",
                 "--frames", "1", "--out", str(out2), "--no-progress"]) == 0
    assert (out2 / "cam2").is_dir() and not (out2 / "cam1").exists()
    out3 = tmp_path / "s2-uncached"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport-3cam", "--cameras", "cam0,cam2", "--bubbles", "1",
                 "--frames", "1", "--out", str(out3), "--no-progress", "--no-ray-cache"]) == 0
    for c in ("cam0", "cam2"):
        a = cv2.imread(str(out2 / c / "000000.png"), cv2.IMREAD_UNCHANGED)
        assert a.min() < 100 and np.array_equal(a, cv2.imread(str(out3 / c / "000000.png"), cv2.IMREAD_UNCHANGED))
    capsys.readouterr()
    assert main(["simulate-bubbles", "--cameras", "cam0,cam7", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "--cameras" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ blur
def _darkness_moments(img, centre_px, half=40):
    """Second moments (var_u, var_v) of the darkness (background - image) in a window around `centre_px`:
    a blur kernel adds its own variance (exact for a convolution that keeps the darkness inside the window)."""
    u, v = np.rint(centre_px).astype(int)
    w = S.BACKGROUND - img[v - half:v + half + 1, u - half:u + half + 1]      # float images
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    m = w.sum()
    cu, cv = (w * xx).sum() / m, (w * yy).sum() / m
    return (w * (xx - cu) ** 2).sum() / m, (w * (yy - cv) ** 2).sum() / m, m


def test_motion_blur_widens_the_vertical_profile_by_the_travel(rig):
    b = _bubble(0, z=0.0, rise=0.36, d=0.004, aspect=1.0)
    E = 0.007
    sharp, _ = S.render_frame(rig, "cam0", [b], 0.0, quantize=False)
    blurred, info = S.render_frame(rig, "cam0", [b], 0.0, quantize=False, blur=S.Blur(exposure_s=E))
    n = info["motion_samples"]
    assert n >= 10
    c = _project_all(rig, "cam0", np.array([[0, 0, -0.36 * E / 2], [0, 0, 0.36 * E / 2]]))
    travel = abs(c[1, 1] - c[0, 1])                   # px moved during the exposure (independent projection)
    assert travel > 8
    su, sv, sm = _darkness_moments(sharp, c.mean(0))
    bu, bv, bm = _darkness_moments(blurred, c.mean(0))
    # a box of length L (n evenly spread sub-exposures) adds L^2 (1 - 1/n^2) / 12 to the vertical variance
    L = np.sqrt(12 * (bv - sv) / (1 - 1 / n ** 2))
    assert L == pytest.approx(travel, rel=0.05)
    assert abs(bu - su) < 0.02 * su                    # the bubble only rises: no horizontal widening
    assert bm == pytest.approx(sm, rel=0.01)


def test_defocus_blurs_bubbles_away_from_the_focus_distance_more(rig):
    near = _bubble(0, x=-0.05, y=0.0, z=0.02, d=0.004, aspect=1.0)     # 0.157 m from cam0
    focus = _bubble(1, x=0.0, y=0.0, z=-0.02, d=0.004, aspect=1.0)     # 0.207 m: in focus
    blur = S.Blur(focus_m=0.206, aperture_m=0.006)
    sharp, _ = S.render_frame(rig, "cam0", [near, focus], 0.0, quantize=False)
    img, _ = S.render_frame(rig, "cam0", [near, focus], 0.0, quantize=False, blur=blur)
    # independent thin-lens circle of confusion: f_px from the lens parameters, distance from the camera centre
    fpx = float(np.mean(rig.cameras["cam0"].lens.params[:2]))
    S_near = np.linalg.norm(near.start_m - rig.rig_from_camera["cam0"][:3, 3])
    coc = fpx * 0.006 * abs(S_near - 0.206) / (S_near * 0.206)
    assert coc > 5
    widen = []
    for b in (near, focus):
        c = _project_all(rig, "cam0", b.start_m[None])[0]
        su, sv, sm = _darkness_moments(sharp, c)
        bu, bv, bm = _darkness_moments(img, c)
        assert bm == pytest.approx(sm, rel=0.02)     # a normalized kernel keeps the bubble's darkness
        widen.append(((bu - su) + (bv - sv)) / 2)
    # a pillbox of diameter c adds (c/2)^2 / 4 per axis
    assert 4 * np.sqrt(widen[0]) == pytest.approx(coc, rel=0.1)
    assert abs(widen[1]) < 0.05


# ------------------------------------------------------------------------------------------------ ray cache
def test_ray_cache_gives_bit_identical_images(rig):
    bs = S.paper_table1_bubbles(1, n=30, frames=40)
    cache = S.RayCache(rig, "cam1", 2, max_bytes=8 << 20)
    n_bubbles = 0
    for f in (18, 19, 25):
        sts = [S.bubble_state(b, f / 20.0) for b in bs]
        a, _, _ = S._render_float(rig, "cam1", sts, supersample=2)
        b, _, _ = S._render_float(rig, "cam1", sts, supersample=2, cache=cache)
        assert np.array_equal(a, b)
        n_bubbles += int((a < S.BACKGROUND - 0.05).sum() > 0)
        assert np.array_equal(S.render(rig, "cam1", sts, noise=2.0, rng=np.random.default_rng(f)),
                              S.render(rig, "cam1", sts, noise=2.0, rng=np.random.default_rng(f), cache=cache))
    assert n_bubbles == 3 and cache.hits > 0 and cache.misses > 0
    assert cache.bytes <= 8 << 20                                      # memory bound honoured (LRU)


# ------------------------------------------------------------------------------------------------ CLI
def test_cli_paper_table1_reduced(tmp_path, capsys):
    out = tmp_path / "t1"
    assert main(["simulate-bubbles", "--scene", "paper-table1", "--bubbles", "6", "--frames", "16", "--out", str(out),
                 "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["fps"] == 20.0 and doc["scene"] == "paper-table1" and doc["cameras"] == ["cam0", "cam1"]
    T = json.loads((out / "ground_truth" / "bubbles.json").read_text())
    assert len(T["bubbles"]) == 6 and len(T["per_frame"]) == 16 and T["scene"] == "paper-table1"
    assert np.mean([b["volume_m3"] for b in T["bubbles"]]) == pytest.approx(42.62e-9, rel=1e-9)
    assert min(len(b["frames_visible_all"]) for b in T["bubbles"]) >= 3
    assert T["per_frame"][0]["bubbles"][0]["born"] in (True, False)
    assert len(list((out / "cam0").glob("*.png"))) == 16


@pytest.mark.parametrize("spec", ["7", "normal:4", "gauss:4:1", "lognormal:4:5", "9:3", "x:y", "uniform:0:30"])
def test_cli_bad_diameter_spec_is_an_input_error(tmp_path, capsys, spec):
    assert main(["simulate-bubbles", "--diameter-mm", spec, "--bubbles", "1", "--frames", "1",
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "--diameter-mm" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_blur_options_are_checked_and_recorded(tmp_path, capsys):
    assert main(["simulate-bubbles", "--focus-m", "0.2", "--bubbles", "1", "--frames", "1", "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 2
    assert "--aperture-mm" in capsys.readouterr().err
    out = tmp_path / "b"
    assert main(["simulate-bubbles", "--bubbles", "2", "--frames", "1", "--exposure-s", "0.002", "--focus-m", "0.2",
                 "--f-number", "2.8", "--out", str(out), "--no-progress"]) == 0
    T = json.loads((out / "ground_truth" / "bubbles.json").read_text())
    man = json.loads((out / "session.json").read_text())
    assert T["blur"]["exposure_s"] == 0.002 and T["blur"]["focus_m"] == 0.2
    # pupil = focal length / N, focal length = f_px * pixel pitch (5.5 um default)
    fpx = float(np.mean(load_rig("bubblebox-flatport").rig("water").cameras["cam0"].lens.params[:2]))
    assert T["blur"]["aperture_m"] == pytest.approx(fpx * 5.5e-6 / 2.8, rel=1e-3)
    assert man["meta"]["blur"]["exposure_s"] == 0.002 and man["meta"]["blur"]["aperture_m"] == T["blur"]["aperture_m"]
