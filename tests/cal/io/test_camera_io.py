"""Camera files: calibmar `calibration.yaml` (read/write) and our `*.camera.json`; `load_camera`/`save_camera`."""
import json

import numpy as np
import pytest

import bubblebox_cal
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.dome import DomePort
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.io.calibmar import CameraFileError, read_calibmar_with_pose, write_calibmar

# the example from calibmar's report documentation (shared/notes/calibmar-format.md), verbatim
CALIBMAR_EXAMPLE = """\
model: OPENCV
# fx, fy, cx, cy, k1, k2, p1, p2
parameters: [705.39, 705.21, 963.44, 604.97, -0.1055, 0.0660, 0.0011, -0.0001]
non_svp_model: FLATPORT
# Nx, Ny, Nz, int_dist, int_thick, na, ng, nw
non_svp_parameters: [0.0131, -0.0045, 0.9999, 0.0253, 0.01, 1, 1.49, 1.333]
width: 1920
height: 1200
"""

LENS = LensModel("FULL_OPENCV", [1400.5, 1399.25, 961.3, 601.7, -0.11, 0.07, 0.001, -0.0003, 0.01, 0.002,
                                 -0.001, 0.0005], 2048, 1536)


def test_calibmar_example_parses_to_the_right_geometry(tmp_path):
    f = tmp_path / "calibration.yaml"
    f.write_text(CALIBMAR_EXAMPLE)
    cam = bubblebox_cal.load_camera(f)
    assert cam.lens.name == "OPENCV" and (cam.width, cam.height) == (1920, 1200)
    assert np.array_equal(cam.lens.params, [705.39, 705.21, 963.44, 604.97, -0.1055, 0.0660, 0.0011, -0.0001])
    port = cam.housing
    assert isinstance(port, FlatPort)
    n = np.array([0.0131, -0.0045, 0.9999])
    assert np.allclose(port.normal, n / np.linalg.norm(n), atol=1e-15)
    assert port.distance == 0.0253 and port.layers == ((0.01, 1.49),)
    assert port.inner_index == 1.0 and port.outer_index == 1.333
    # calibmar's convention: inner surface n·x = int_dist, outer n·x = int_dist + int_thick; rays start on the
    # outer surface
    o, d = cam.backproject(np.array([[963.44, 604.97], [100.0, 1100.0]]))
    assert np.allclose(o @ port.normal, 0.0353, atol=1e-15)
    # the principal ray is refracted by the tilted port: n0 sin = nw sin around the normal
    v0 = np.array([0.0, 0.0, 1.0])
    s_air = np.linalg.norm(np.cross(v0, port.normal))
    s_water = np.linalg.norm(np.cross(d[0], port.normal))
    assert s_water * 1.333 == pytest.approx(s_air * 1.0, rel=1e-12)
    # and the projection agrees with the plain pinhole + distortion for points seen through the port
    px = cam.project(o + 0.5 * d)
    assert np.abs(px - [[963.44, 604.97], [100.0, 1100.0]]).max() < 1e-9


def test_calibmar_round_trip_flat_dome_plain(tmp_path):
    cams = [
        Camera(LENS, FlatPort([0.01, -0.02, np.sqrt(1 - 0.0005)], 0.031, [(0.0127, 1.4914)], 1.3387)),
        Camera(LENS, DomePort([0.0012, -0.0008, 0.0031], 0.0508, 0.0095, 1.473, 1.3401)),
        Camera(LensModel("SIMPLE_RADIAL", [800.0, 320.0, 240.0, -0.02], 640, 480)),
    ]
    for i, cam in enumerate(cams):
        f = tmp_path / f"cam{i}" / "calibration.yaml"
        bubblebox_cal.save_camera(cam, f)
        back = bubblebox_cal.load_camera(f)
        assert np.array_equal(back.lens.params, cam.lens.params)
        assert back.lens.name == cam.lens.name and back.width == cam.width
        assert back.housing == cam.housing
        assert [p.name for p in f.parent.iterdir()] == ["calibration.yaml"]  # atomic: no temp files left


def test_calibmar_refuses_multilayer_stack(tmp_path):
    cam = Camera(LENS, FlatPort([0, 0, 1], 0.03, [(0.012, 1.49), (0.05, 1.333), (0.008, 1.49)], 1.333))
    f = tmp_path / "calibration.yaml"
    with pytest.raises(CameraFileError, match=r"calibration.yaml: calibmar's FLATPORT holds a single glass layer.*"
                                              r"3 layers.*camera\.json"):
        bubblebox_cal.save_camera(cam, f)
    assert not f.exists()
    # our own file holds it
    g = tmp_path / "box.camera.json"
    bubblebox_cal.save_camera(cam, g)
    back = bubblebox_cal.load_camera(g)
    assert back.housing == cam.housing
    doc = json.loads(g.read_text())
    assert doc["format"] == "bubblebox-camera" and doc["version"] == 1 and doc["housing"]["kind"] == "flat"
    P = np.random.default_rng(0).uniform([-0.3, -0.2, 0.2], [0.3, 0.2, 1.0], (200, 3))
    assert np.array_equal(back.project(P), cam.project(P), equal_nan=True)


def test_stereo_pose_is_read(tmp_path):
    f = tmp_path / "calibration.yaml"
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    cam = Camera(LENS, DomePort([0, 0, 0.001], 0.05, 0.008, 1.49, 1.333))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.25, 0.0, 0.25]
    write_calibmar(cam, f, camera1_from_camera=T)
    back, pose = read_calibmar_with_pose(f)
    assert np.array_equal(pose, T) and back.housing == cam.housing


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("width: 1920\n", ""), r"missing field 'width'"),
    (lambda t: t.replace("model: OPENCV", "model: THIN_PRISM_FISHEYE"), r"field 'model' is 'THIN_PRISM_FISHEYE'"),
    (lambda t: t.replace("0.0253, 0.01, 1, 1.49, 1.333]", "0.0253, 0.01, 1, 1.49]"),
     r"'non_svp_parameters' must have 8 numbers"),
    (lambda t: t.replace("[0.0131, -0.0045, 0.9999,", "[0.5, -0.0045, 0.9999,"), r"unit vector"),
    (lambda t: t.replace("0.0253, 0.01,", "-0.0253, 0.01,"), r"non_svp_parameters.*camera side"),
    (lambda t: t.replace("FLATPORT", "CYLINDERPORT"), r"'non_svp_model' is 'CYLINDERPORT'"),
    (lambda t: t.replace("height: 1200", "height: -5"), r"'height' must be a positive integer"),
    (lambda t: t.replace("parameters: [705.39", "parameters: [oops"), r"'parameters' must be a list of numbers"),
    (lambda t: t + "  bad: [indent\n", r"not valid YAML"),
])
def test_calibmar_errors_name_file_and_field(tmp_path, edit, match):
    f = tmp_path / "calibration.yaml"
    f.write_text(edit(CALIBMAR_EXAMPLE))
    with pytest.raises(CameraFileError, match=match) as e:
        bubblebox_cal.load_camera(f)
    assert str(f) in str(e.value)


def test_json_camera_file_errors(tmp_path):
    cam = Camera(LENS, DomePort([0, 0, 0.002], 0.05, 0.008, 1.49, 1.333))
    f = tmp_path / "a.camera.json"
    bubblebox_cal.save_camera(cam, f)
    doc = json.loads(f.read_text())
    cases = [
        ({**doc, "format": "something"}, "field 'format'"),
        ({**doc, "version": 99}, "field 'version' is 99"),
        ({**doc, "housing": {**doc["housing"], "inner_radius": -1}}, "housing: dome port inner_radius"),
        ({**doc, "housing": {**doc["housing"], "kind": "cylinder"}}, "housing.kind is 'cylinder'"),
        ({k: v for k, v in doc.items() if k != "lens"}, "missing field 'lens'"),
        ({**doc, "housing": {**doc["housing"], "centre": "middle"}}, "housing: dome port centre must be 3"),
        ({**doc, "housing": {"kind": "flat", "normal": [0, 0, 1], "distance": 0.02, "layers": 0.01,
                             "outer_index": 1.33}}, "housing: flat port field 'layers' must be a list"),
        ({**doc, "housing": {"kind": "flat", "normal": "up", "distance": 0.02, "layers": [],
                             "outer_index": 1.33}}, "housing: flat port normal must be 3 finite numbers"),
    ]
    for bad, match in cases:
        f.write_text(json.dumps(bad))
        with pytest.raises(CameraFileError, match=match) as e:
            bubblebox_cal.load_camera(f)
        assert str(f) in str(e.value)
    f.write_text("{ not json")
    with pytest.raises(CameraFileError, match="not valid JSON"):
        bubblebox_cal.load_camera(f)
    with pytest.raises(CameraFileError, match="cannot read"):
        bubblebox_cal.load_camera(tmp_path / "missing.camera.json")


def test_package_import_stays_light():
    import subprocess
    import sys

    code = ("import sys, bubblebox_cal; heavy = [m for m in ('yaml', 'scipy', 'cv2', 'bubblebox_cal.geometry.camera') "
            "if m in sys.modules]; print(heavy); assert callable(bubblebox_cal.load_camera)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_mrcal_cameramodel_loads_as_plain_camera(tmp_path):
    from bubblebox_cal.io.mrcal import write_cameramodel

    lens = LensModel("OPENCV", [1400.0, 1390.0, 960.0, 600.0, -0.1, 0.05, 0.001, -0.0005], 1920, 1200)
    f = tmp_path / "cam0.cameramodel"
    write_cameramodel(f, lens)
    cam = bubblebox_cal.load_camera(f)
    assert cam.housing is None
    P = np.random.default_rng(1).uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 2.0], (100, 3))
    assert np.allclose(cam.project(P), lens.project(P)[0], atol=1e-9)
    with pytest.raises(CameraFileError, match="missing.cameramodel"):
        bubblebox_cal.load_camera(tmp_path / "missing.cameramodel")


def test_calibmar_refuses_mrcal_only_lens(tmp_path):
    from bubblebox_cal.io.mrcal import MrcalLens

    lens = MrcalLens("LENSMODEL_STEREOGRAPHIC", [800.0, 800.0, 320.0, 240.0], 640, 480)
    f = tmp_path / "calibration.yaml"
    with pytest.raises(CameraFileError, match="no lens model 'LENSMODEL_STEREOGRAPHIC'"):
        bubblebox_cal.save_camera(Camera(lens), f)
    assert not f.exists()
