"""The per-run HTML reports (bubblebox_core.html_report), opened in a real browser: headless Chromium through
selenium (Debian chromium + chromium-driver, tools/apt-packages.txt; selenium in the test extra). Each report of a
housing, an intrinsics and a validate run, and every report of the demo (its own, intrinsics, stereo, validation,
reconstruction, health) loads without console errors, every image decodes, the verdict shows."""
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


def _chromium():
    assert CHROMEDRIVER, "chromedriver not found: make installs Debian chromium + chromium-driver (tools/apt-packages.txt)"
    from selenium import webdriver  # the test extra: a missing install step must fail, not skip
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    chromium = shutil.which("chromium")
    if chromium:
        opts.binary_location = chromium
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _open(drv, rep, verdicts=("OK", "WARN", "PASS")):
    """Open one report: the verdict shows, every image decodes, no console errors; returns the images."""
    from selenium.webdriver.common.by import By

    drv.get(f"file://{rep}")
    v = drv.find_element(By.ID, "verdict")
    assert v.is_displayed() and v.text in verdicts, (rep, v.text)
    imgs = drv.find_elements(By.TAG_NAME, "img")
    for im in imgs:
        assert drv.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", im), rep
    errors = [e for e in drv.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    assert not errors, (rep, errors)
    return imgs


def test_reports_open_in_headless_chromium(tmp_path):
    from selenium.webdriver.common.by import By

    reports = _reports(tmp_path)
    assert len(reports) == 3
    drv = _chromium()
    try:
        for rep in reports:
            imgs = _open(drv, rep)
            if "housing" in rep or "intrinsics" in rep:
                assert imgs, rep
            assert drv.find_element(By.ID, "figures").is_displayed()
    finally:
        drv.quit()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One run of the demo (~90 s CPU): its --json document and output folder."""
    out = tmp_path_factory.mktemp("demo") / "demo-output"
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "demo", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout), out


def test_demo_gives_one_recommendation_for_the_flat_port(demo):
    """The caustic check decides the flat port's model; the stereo step's perspective-only fit is a figure in
    the same recommendation, not a second verdict."""
    doc, out = demo
    caustic = json.loads((out / "caustic-flatport.json").read_text())
    rec = doc["recommendation"]
    assert caustic["verdict"] == "refractive-required" and rec["model"] == "refractive"
    assert rec["caustic_worst_px"] == caustic["max_reprojection_error_px"] > rec["caustic_threshold_px"]
    stereo = json.loads((out / "stereo" / "result.json").read_text())
    assert stereo["trust"] == rec["text"]
    assert stereo["perspective_comparison"]["rms_px"] == rec["perspective_rms_px"]
    steps = " ".join(s["result"] for s in doc["steps"])
    assert "trust" not in steps and "either" not in steps
    page = (out / "report.html").read_text()
    assert f"{caustic['max_reprojection_error_px']:.4g}" in page and "flat port: model to use" in page


def test_recommendation_follows_the_caustic_check_not_the_rms():
    """The same stereo RMS pair gives 'refractive' or 'either' as the caustic check's worst pixel says."""
    from bubblebox_cal.cli.demo import flatport_recommendation

    persp = {"rms_px": 0.18}
    bad = flatport_recommendation({"verdict": "refractive-required", "max_reprojection_error_px": 6.3,
                                   "threshold_px": 0.2}, persp, 0.17)
    good = flatport_recommendation({"verdict": "perspective-ok", "max_reprojection_error_px": 0.05,
                                    "threshold_px": 0.2}, persp, 0.17)
    assert bad["model"] == "refractive" and bad["text"].startswith("refractive") and "6.3 px" in bad["text"]
    assert good["model"] == "either" and "within the 0.2 px" in good["text"]
    assert "0.180 px vs 0.170" in bad["text"] and bad["perspective_rms_px"] == 0.18


def test_demo_reports_open_in_headless_chromium(demo):
    """The demo's report (verdict, caustic heat maps, links) and every report it links (intrinsics, stereo,
    validation, reconstruction, health) and plot, in Chromium; also `reconstruct` and `health` as commands."""
    from selenium.webdriver.common.by import By

    doc, out = demo
    hrefs = [a.split('"')[0] for a in (out / "report.html").read_text().split('href="')[1:]]
    for part in ("intrinsics/cam0/", "intrinsics/cam1/", "stereo/", "validation/", "reconstruction/", "health/"):
        assert f"{part}report.html" in hrefs, (part, hrefs)
    for part in ("intrinsics/cam0/residuals.png", "stereo/residuals_cam0.png", "reconstruction/tracks_3d.png"):
        assert part in hrefs, (part, hrefs)
    assert all((out / h).is_file() for h in hrefs), hrefs
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "reconstruct", str(out / "bundle"),
                        str(out / "bubbles"), "--out", str(out / "recon-cli"), "--no-progress"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr   # 1: the result is flagged (single-view bubbles): verdict WARN
    recon_verdict = ("PASS",) if r.returncode == 0 else ("WARN",)
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "health", str(out / "bundle"), str(out / "bubbles"),
                        "--out", str(out / "health-cli"), "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["report"] == str(out / "health-cli" / "report.html")
    drv = _chromium()
    try:
        imgs = _open(drv, out / "report.html", ("PASS",))
        assert len(imgs) == 3 and drv.find_element(By.ID, "figures").is_displayed()
        assert "refractive" in drv.find_element(By.ID, "summary").text
        for link in drv.find_elements(By.CSS_SELECTOR, "#links a"):
            assert link.is_displayed()
        for h in [h for h in hrefs if h.endswith(".html")] + ["recon-cli/report.html", "health-cli/report.html"]:
            imgs = _open(drv, out / h, recon_verdict if h.startswith("recon-cli") else ("OK", "WARN", "PASS"))
            if not h.startswith(("validation", "health")):
                assert imgs, h
            assert drv.find_element(By.ID, "figures").is_displayed()
        for h in [h for h in hrefs if h.endswith(".png")]:
            drv.get(f"file://{out / h}")
            im = drv.find_element(By.TAG_NAME, "img")
            assert drv.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", im), h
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
