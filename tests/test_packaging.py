"""The package without mrcal (what `pip install bubblebox` gives): everything that does not need mrcal works, what
needs it says so in one line with the install command (exit 2, no traceback, nothing written); the packaging
metadata."""
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from bubblebox_cal.bundle.format import make_bundle, write_bundle
from bubblebox_cal.calibration.targets import parse_target
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.io.opencv import write_opencv_camera
from bubblebox_core.errors import MRCAL_INSTALL
from bubblebox_core.session import CameraInfo, SessionWriter
from conftest import REPO
from ti_synth import random_poses, render_view

# a fresh interpreter in which `import mrcal` fails as it does when mrcal is not installed
HIDE_MRCAL = ("import sys; sys.modules['mrcal'] = None; from bubblebox_cal.cli import main; "
              "sys.exit(main(sys.argv[1:]))")


def cli_without_mrcal(*args, cwd=None):
    return subprocess.run([sys.executable, "-c", HIDE_MRCAL, *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


def assert_needs_mrcal(p):
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs mrcal" in lines[0] and MRCAL_INSTALL in lines[0], p.stderr
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr


def rig2():
    lens = LensModel("OPENCV", [900.0, 905.0, 640.5, 511.0, -0.08, 0.02, 0.0003, -0.0002], 1280, 1024)
    T1 = np.eye(4)
    T1[:3, 3] = [0.12, 0.0, 0.0]
    return Rig({"cam0": Camera(lens), "cam1": Camera(lens)}, {"cam0": np.eye(4), "cam1": T1})


def test_hiding_mrcal_works():
    p = subprocess.run([sys.executable, "-c", "import sys; sys.modules['mrcal'] = None\ntry:\n import mrcal\n"
                        "except ImportError: print('hidden')"], capture_output=True, text=True)
    assert p.stdout.strip() == "hidden"


def test_intrinsics_opencv_backend_without_mrcal(tmp_path):
    spec = "charuco:10x7:0.03:0.022:DICT_5X5_100"
    b = parse_target(spec)
    K = np.array([[560.0, 0, 319.5], [0, 560.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(11)
    with SessionWriter(tmp_path / "s", [CameraInfo("cam0", 640, 480)], source="virtual-tank", medium="air",
                       durable=False) as w:
        for i, T in enumerate(random_poses(b, 8, rng, distance=(0.4, 0.6), tilt_deg=(20, 50), spread=0.2)):
            w.write_frame("cam0", i, render_view(b, K, T, (640, 480), noise=2.0, rng=rng)[0])
    # the default backend is mrcal: one line, before any detection work, nothing written
    p = cli_without_mrcal("intrinsics", tmp_path / "s", "--target", spec, "--out", tmp_path / "m", "--no-progress")
    assert_needs_mrcal(p)
    assert not (tmp_path / "m").exists()
    p = cli_without_mrcal("intrinsics", tmp_path / "s", "--target", spec, "--backend", "opencv", "--model", "PINHOLE",
                          "--out", tmp_path / "o", "--json", "--no-progress", "--workers", "1", "--no-plots")
    assert p.returncode == 0, p.stderr
    cam = json.loads(p.stdout)["cameras"]["cam0"]
    assert cam["lens"]["parameters"][0] == pytest.approx(560, rel=1e-3)
    assert (tmp_path / "o" / "cam0" / "cam0.camera.json").exists()
    assert not (tmp_path / "o" / "cam0" / "cam0.cameramodel").exists()
    assert any("needs mrcal" in n for n in cam["notes"])


def test_lens_convert_and_exports_without_mrcal(tmp_path):
    write_opencv_camera(tmp_path / "cam.yaml", rig2().cameras["cam0"].lens)
    p = cli_without_mrcal("lens-convert", tmp_path / "cam.yaml", tmp_path / "calibration.yaml", "--to", "calibmar")
    assert p.returncode == 0, p.stderr
    assert "non_svp_model: NONE" in (tmp_path / "calibration.yaml").read_text()
    assert_needs_mrcal(cli_without_mrcal("lens-convert", tmp_path / "cam.yaml", tmp_path / "cam.cameramodel"))
    assert not (tmp_path / "cam.cameramodel").exists()

    write_bundle(make_bundle(rig2(), water=1.0, method="test"), tmp_path / "b.json")
    for fmt in ("opencv", "calibmar"):
        p = cli_without_mrcal("bundle", "export", tmp_path / "b.json", "--format", fmt, "--out", tmp_path / fmt)
        assert p.returncode == 0, p.stderr
        assert "NOT_VALIDATED" in p.stderr  # the warning
    assert_needs_mrcal(cli_without_mrcal("bundle", "export", tmp_path / "b.json", "--format", "mrcal",
                                         "--out", tmp_path / "mrcal"))
    assert not (tmp_path / "mrcal").exists()
    # a refractive camera exported to OpenCV: the perspective approximation needs no mrcal either
    flat = FlatPort([0.0, 0.0, 1.0], 0.010, [(0.008, 1.49)], 1.334)
    r = rig2()
    write_bundle(make_bundle(Rig({k: Camera(c.lens, flat) for k, c in r.cameras.items()}, r.rig_from_camera),
                             water=1.334, method="test"), tmp_path / "f.json")
    p = cli_without_mrcal("bundle", "export", tmp_path / "f.json", "--format", "opencv", "--out", tmp_path / "fo",
                          "--approximate")
    assert p.returncode == 0, p.stderr
    assert "perspective approximation" in p.stdout


def test_caustic_check_without_mrcal(tmp_path):
    p = cli_without_mrcal("caustic-check", "default:dome", "--range", "0.11:0.306", "--grid", "11", "--depths", "3",
                          "--export-perspective", tmp_path / "dome.cameramodel")
    assert_needs_mrcal(p)
    assert not (tmp_path / "dome.cameramodel").exists()


def test_project_metadata():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert meta["license"] == "MIT"
    lic = (REPO / "LICENSE").read_text()
    assert lic.startswith("MIT License") and "Permission is hereby granted, free of charge" in lic
    assert meta["authors"] and meta["urls"]
    assert not any(c.startswith("License ::") for c in meta["classifiers"])  # PEP 639: the license expression
    assert "Programming Language :: Python :: 3.12" in meta["classifiers"]
    assert "mrcal" not in " ".join(meta["dependencies"])  # optional: its metadata pulls a GUI toolkit
    # one version string: the package's
    assert meta["dynamic"] == ["version"]
    import bubblebox_cal
    import bubblebox_core

    assert bubblebox_cal.__version__ == bubblebox_core.__version__
