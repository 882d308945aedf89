"""The per-run HTML reports (bubblebox_core.html_report), opened in a real browser: headless Chromium through
selenium (Debian chromium + chromium-driver, tools/apt-packages.txt; selenium in the test extra). Each report of a
housing, an intrinsics and a validate run loads without console errors, every image decodes, the verdict shows."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_core.html_report import render

CHROMEDRIVER = shutil.which("chromedriver")


def test_render_escapes_and_embeds(tmp_path):
    import base64

    png = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg==")
    (tmp_path / "a.png").write_bytes(png)
    text = render(title="t <x>", command="cmd", verdict="PASS", figures=[{"name": "<b>", "value": 1.5}],
                  images=[tmp_path / "a.png", tmp_path / "missing.png"])
    assert "&lt;x&gt;" in text and "&lt;b&gt;" in text and "<b>" not in text
    assert "data:image/png;base64," in text and "missing.png is missing" in text
    assert "http" not in text and "<script" not in text  # self-contained, no network


def _reports(tmp_path):
    """Three real reports: housing (write_outputs), intrinsics (write_outputs of intrinsics), validate (CLI)."""
    import calib_scenes as S
    from bubblebox_cal.bundle.format import make_bundle, write_bundle
    from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
    from bubblebox_cal.calibration.intrinsics import write_outputs as write_intrinsics
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.calibration.workflows import calibrate_housing
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.lenses.models import LensModel
    from bundle_helpers import board_poses, stereo_rig, synthetic_observations

    rng = np.random.default_rng(3)
    truth = {"cam0": Camera(S.LENS, S.dome([0.0012, -0.0008, 0.0015]))}
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, S.board_poses(25, rng, bisector_deg=0.0, tilt_sigma=0.35,
                                                                   spread=0.05), rng)
    rep = calibrate_housing(Camera(S.LENS, S.dome([0, 0, 0])), views, compare_perspective=False)
    out = [write_outputs(rep, tmp_path / "housing")["report"]]

    board = parse_target("checkerboard:9x6:0.03")
    lens = LensModel("OPENCV", [620, 623, 515.2, 508.7, -0.12, 0.05, 0.0005, -0.0003], 1024, 1024)
    obs = {}
    for f in range(12):
        a = np.radians(rng.uniform(-30, 30, 2))
        T = np.eye(4)
        T[:3, :3] = (np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
                     @ np.array([[np.cos(a[1]), 0, np.sin(a[1])], [0, 1, 0], [-np.sin(a[1]), 0, np.cos(a[1])]]))
        T[:3, 3] = [rng.uniform(-0.15, 0.0), rng.uniform(-0.12, 0.0), rng.uniform(0.45, 0.6)]
        P = board.corner_points() @ T[:3, :3].T + T[:3, 3]
        px, ok = lens.project(P)
        obs[f] = (np.flatnonzero(ok), px[ok] + rng.normal(0, 0.2, px[ok].shape))
    res = calibrate_intrinsics(obs, board, (1024, 1024), backend="opencv", model="OPENCV", uncertainty_distance_m=None)
    out.append(write_intrinsics(res, tmp_path / "intrinsics" / "cam0", name="cam0", source="synthetic")["html"])

    b2 = parse_target("checkerboard:9x6:0.02")
    rig = stereo_rig("OPENCV")
    o2 = synthetic_observations(rig, b2, board_poses(b2, n=12), sigma_px=0.25)
    (tmp_path / "obs.json").write_text(json.dumps({"target": b2.spec, "observations": {
        c: {str(f): {"ids": i.tolist(), "pixels": p.tolist()} for f, (i, p) in d.items()} for c, d in o2.items()}}))
    write_bundle(make_bundle(rig, water=1.0, method="test"), tmp_path / "bundle")
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "validate", str(tmp_path / "bundle"), "--observations",
                        str(tmp_path / "obs.json"), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out.append(json.loads(r.stdout)["report"])
    return out


@pytest.mark.skipif(CHROMEDRIVER is None, reason="needs Debian chromium + chromium-driver (tools/apt-packages.txt)")
def test_reports_open_in_headless_chromium(tmp_path):
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By

    reports = _reports(tmp_path)
    assert len(reports) == 3
    opts = webdriver.ChromeOptions()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    chromium = shutil.which("chromium")
    if chromium:
        opts.binary_location = chromium
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        for rep in reports:
            drv.get(f"file://{rep}")
            v = drv.find_element(By.ID, "verdict")
            assert v.is_displayed() and v.text in ("OK", "WARN", "PASS"), (rep, v.text)
            imgs = drv.find_elements(By.TAG_NAME, "img")
            if "housing" in rep or "intrinsics" in rep:
                assert imgs, rep
            for im in imgs:
                assert drv.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", im), rep
            errors = [e for e in drv.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
            assert not errors, (rep, errors)
            assert drv.find_element(By.ID, "figures").is_displayed()
    finally:
        drv.quit()


def test_progress_in_a_log_is_plain_lines():
    """No terminal (a log file, CI): periodic plain lines, no carriage returns; tqdm only on a terminal."""
    import io

    from bubblebox_core.progress import PlainProgress, progress_bar

    buf = io.StringIO()
    bar = progress_bar(5, "detect", "img", stream=buf, every_s=0.0)
    assert isinstance(bar, PlainProgress)
    for _ in range(5):
        bar.update(1)
    bar.close()
    text = buf.getvalue()
    assert "\r" not in text and text.splitlines()[-1].startswith("detect: 5/5 img (100 %)")
    assert len(text.splitlines()) == 6  # one per update (every_s=0) and the closing line


def test_command_progress_in_a_pipe_is_plain_lines(tmp_path):
    """simulate-bubbles with stderr to a pipe (a log): its progress is plain lines, no carriage returns."""
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "simulate-bubbles", "--rig", "bubblebox-flatport",
                        "--bubbles", "2", "--frames", "4", "--out", str(tmp_path / "seq")],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=600)  # bytes: keep any \r
    err = r.stderr.decode()
    assert r.returncode == 0, err
    assert "\r" not in err
    assert [ln for ln in err.split("\n") if ln.startswith("rendering: 4/4 frame (100 %)")], err
