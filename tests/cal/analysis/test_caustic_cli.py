"""`bubblebox-cal caustic-check` and `bubblebox-cal demo`: JSON fields, exit codes, bad input, the heat map."""
import json
import subprocess
import sys

import pytest

from bubblebox_cal.cli import main

FIELDS = ("verdict", "threshold_px", "max_reprojection_error_px", "rms_reprojection_error_px", "max_3d_error_m",
          "caustic_axial_extent_m", "caustic_radial_extent_m")
FAST = ["--grid", "11", "--depths", "3"]

# a calibmar calibration.yaml written by hand from the format notes: OPENCV lens, FLATPORT 25 mm, 10 mm glass
CALIBMAR_FLAT = """\
model: OPENCV
parameters: [705.39, 705.21, 963.44, 604.97, -0.1055, 0.0660, 0.0011, -0.0001]
non_svp_model: FLATPORT
non_svp_parameters: [0.0131, -0.0045, 0.99990406, 0.0253, 0.01, 1, 1.49, 1.333]
width: 1920
height: 1200
"""


def test_json_fields_and_exit_zero():
    p = subprocess.run([sys.executable, "-m", "bubblebox_cal", "caustic-check", "default:dome",
                        "--range", "0.11:0.306", "--json", "--deploy-water", "deep-sea", *FAST],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    for k in FIELDS:
        assert k in doc
    assert doc["verdict"] == "perspective-ok"
    assert doc["threshold_px"] == 0.2
    assert 0 < doc["rms_reprojection_error_px"] <= doc["max_reprojection_error_px"] < 0.2
    assert doc["water"]["n_deployment"] > doc["water"]["n_calibration"]


def test_refractive_required_is_information_not_failure(capsys, tmp_path):
    png = tmp_path / "flat.png"
    rc = main(["caustic-check", "default:flatport", "--range", "0.11:0.306", "--threshold-px", "0.5",
               "--plot", str(png), *FAST])
    out = capsys.readouterr().out
    assert rc == 0
    assert "verdict: REFRACTIVE-REQUIRED" in out and "threshold 0.5 px" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"heat map: {png}" in out


def test_calibmar_yaml_camera(tmp_path, capsys):
    f = tmp_path / "calibration.yaml"
    f.write_text(CALIBMAR_FLAT)
    rc = main(["caustic-check", str(f), "--range", "0.05:0.30", "--json", "--deploy-water", "none", *FAST])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert doc["verdict"] == "refractive-required"
    assert "water" not in doc
    assert doc["caustic_axial_extent_m"] > 1e-3


def test_bubblebox_camera_file_round_trip(tmp_path, capsys):
    """The default flat-port camera saved as our camera file and loaded back gives the built-in's result."""
    from bubblebox_cal import save_camera
    from bubblebox_cal.simulation.default_cameras import bubblebox_flatport_camera

    f = tmp_path / "flat.camera.json"
    save_camera(bubblebox_flatport_camera(), f)
    docs = []
    for cam in (str(f), "default:flatport"):
        assert main(["caustic-check", cam, "--range", "0.11:0.306", "--json", *FAST]) == 0
        docs.append(json.loads(capsys.readouterr().out))
    assert docs[0]["verdict"] == docs[1]["verdict"] == "refractive-required"
    assert docs[0]["max_reprojection_error_px"] == pytest.approx(docs[1]["max_reprojection_error_px"], rel=1e-9)


@pytest.mark.parametrize("rng, message", [("0.3:0.05", "NEAR must be smaller than FAR"),
                                          ("abc", "expected NEAR:FAR"),
                                          ("0.1:x", "must be numbers"),
                                          ("=-0.1:0.2", "positive")])
def test_bad_range_exit_two(rng, message, capsys):
    rc = main(["caustic-check", "default:flatport", "--range" + rng if rng.startswith("=") else "--range",
               *([] if rng.startswith("=") else [rng])])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--range" in err and message in err


def test_unreadable_camera_exit_two(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    assert main(["caustic-check", str(missing), "--range", "0.05:0.3"]) == 2
    assert str(missing) in capsys.readouterr().err
    bad = tmp_path / "calibration.yaml"
    bad.write_text("model: OPENCV\nparameters: [1, 2]\nwidth: 10\nheight: 10\n")
    assert main(["caustic-check", str(bad), "--range", "0.05:0.3"]) == 2
    assert str(bad) in capsys.readouterr().err
    assert main(["caustic-check", "default:nope", "--range", "0.05:0.3"]) == 2
    assert "default:flatport" in capsys.readouterr().err


def test_other_bad_input_exit_two(capsys):
    assert main(["caustic-check", "default:flatport", "--range", "0.01:0.02"]) == 2
    assert "outside the housing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # refused while parsing the arguments
        main(["caustic-check", "default:flatport", "--range", "0.1:0.3", "--threshold-px", "-1"])
    assert e.value.code == 2 and "--threshold-px" in capsys.readouterr().err
    assert main(["caustic-check", "default:flatport", "--range", "0.1:0.3", "--deploy-water", "3:35"]) == 2
    assert "--deploy-water" in capsys.readouterr().err
    assert main(["caustic-check", "default:flatport", "--range", "0.1:0.3", "--roi", "0:0:2000:100"]) == 2
    assert "--roi" in capsys.readouterr().err


def test_demo_prints_verdicts_and_writes_heat_maps(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "REFRACTIVE-REQUIRED" in text and "PERSPECTIVE-OK" in text
    for name in ("flatport", "dome"):
        assert (out / f"caustic-{name}.png").read_bytes()[:4] == b"\x89PNG"
        doc = json.loads((out / f"caustic-{name}.json").read_text())
        assert doc["verdict"] == {"flatport": "refractive-required", "dome": "perspective-ok"}[name]


def test_water_defaults_to_the_cameras_own_not_the_deep_sea(tmp_path, capsys):
    """A tank camera (its housing's outer index) is checked in its own water unless another is asked for."""
    f = tmp_path / "calibration.yaml"
    f.write_text(CALIBMAR_FLAT)
    assert main(["caustic-check", str(f), "--range", "0.05:0.30", "--json", *FAST]) == 0
    assert "water" not in json.loads(capsys.readouterr().out)
    assert main(["caustic-check", str(f), "--range", "0.05:0.30", *FAST]) == 0
    out = capsys.readouterr().out
    assert "water: the camera's own" in out and "1500" not in out
    assert main(["caustic-check", str(f), "--range", "0.05:0.30", "--json", "--deploy-water", "3:35:1500", *FAST]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["water"]["deployment_conditions"]["depth_m"] == 1500


def test_no_housing_is_never_refractive_required_and_an_absurd_lens_is_named(tmp_path, capsys):
    """An absurd in-air FULL_OPENCV fit (OpenCV's, on 8 near-fronto views of the issue's board: |k| up to 4e4)
    without a housing: one viewpoint, so perspective by construction (the check used to say refractive-required,
    1.7 px); the note names the absurd coefficients instead of blaming refraction."""
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.lenses.models import LensModel
    from bubblebox_cal.io.camera_files import save_camera

    lens = LensModel("FULL_OPENCV", [2416, 2416, 720, 540, -31.93, -1188, 0, 0, 37780, -31.79, -1197,
                                      37934], 1440, 1080)
    save_camera(Camera(lens), tmp_path / "air.camera.json")
    rc = main(["caustic-check", str(tmp_path / "air.camera.json"), "--range", "0.9:1.3", "--json", *FAST])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["verdict"] == "perspective-ok"
    notes = " ".join(doc["notes"])
    assert "no housing" in notes and "k2 -1188" in notes and "recalibrate" in notes
