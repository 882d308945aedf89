"""Bundle format: canonical checksum (RFC 8785 vectors), schema on every load, corruption, versions,
migration from a made-up v0 layout, validation-state refusals, and the light `load_bundle` import."""
import hashlib
import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from bubblebox_cal.bundle import (
    BundleCorruptError,
    BundleError,
    BundleNotValidatedError,
    BundleVersionError,
    load_bundle,
)
from bubblebox_cal.bundle.canonical import canonical_bytes, content_sha256
from bubblebox_cal.bundle.format import make_bundle, read_bundle, with_validation, write_bundle
from bundle_helpers import stereo_rig

# RFC 8785 appendix B: IEEE-754 bit patterns and their canonical (ECMAScript) serialization
RFC8785_NUMBERS = [
    ("0000000000000000", "0"), ("8000000000000000", "0"), ("0000000000000001", "5e-324"),
    ("8000000000000001", "-5e-324"), ("7fefffffffffffff", "1.7976931348623157e+308"),
    ("4340000000000000", "9007199254740992"), ("c340000000000000", "-9007199254740992"),
    ("4430000000000000", "295147905179352830000"), ("44b52d02c7e14af5", "9.999999999999997e+22"),
    ("44b52d02c7e14af6", "1e+23"), ("44b52d02c7e14af7", "1.0000000000000001e+23"),
    ("444b1ae4d6e2ef4e", "999999999999999700000"), ("444b1ae4d6e2ef4f", "999999999999999900000"),
    ("444b1ae4d6e2ef50", "1e+21"), ("3eb0c6f7a0b5ed8c", "9.999999999999997e-7"),
    ("3eb0c6f7a0b5ed8d", "0.000001"), ("41b3de4355555553", "333333333.3333332"),
    ("41b3de4355555554", "333333333.33333325"), ("41b3de4355555555", "333333333.3333333"),
    ("41b3de4355555556", "333333333.3333334"), ("41b3de4355555557", "333333333.33333343"),
    ("becbf647612f3696", "-0.0000033333333333333333"), ("43143ff3c1cb0959", "1424953923781206.2"),
]


@pytest.mark.parametrize("bits,expected", RFC8785_NUMBERS)
def test_canonical_numbers_follow_rfc8785(bits, expected):
    v = struct.unpack(">d", bytes.fromhex(bits))[0]
    assert canonical_bytes(v).decode() == expected


def test_canonical_document_matches_the_jcs_reference_sample():
    # cyberphone/json-canonicalization README sample (the JCS reference implementation)
    doc = json.loads('{"numbers": [1E30,4.50,6,2e-3,0.000000000000000000000000001], '
                     '"escaping": "\\u20ac$\\u000F\\u000aA\'\\u0042\\u0022\\u005c\\\\\\"\\/", '
                     '"other": [null, true, false]}')
    expected = bytes.fromhex(
        "7b226573636170696e67223a22e282ac245c75303030665c6e4127425c225c5c5c5c5c222f222c226e756d62657273223a5b"
        "31652b33302c342e352c362c302e3030322c31652d32375d2c226f74686572223a5b6e756c6c2c747275652c66616c73655d7d")
    assert canonical_bytes(doc) == expected


def _bundle(tmp_path, rig=None, name="b.json", **kw):
    doc = make_bundle(rig or stereo_rig(), water=1.34, method="test", operator="tester", **kw)
    return doc, write_bundle(doc, tmp_path / name)


def _passed(doc, verdict="PASS"):
    return with_validation(doc, {"verdict": verdict, "reason": "test verdict", "checks": [],
                                 "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})


def test_loaded_rig_projects_in_the_rig_frame(tmp_path):
    doc, f = _bundle(tmp_path)
    write_bundle(_passed(doc), f)
    rig = load_bundle(f)
    # independent truth: the rig frame point (0.05, -0.02, 0.31) seen by cam1 at (0.3, 0, 0.3) looking -x:
    # camera x = rig -z ... computed by hand from R = rot_y(-90): camera_from_rig = R^T (p - t)
    p = np.array([[0.05, -0.02, 0.31]])
    # camera axes in the rig: x = (0, 0, 1), y = (0, 1, 0), z = (-1, 0, 0)
    xc, yc, zc = p[0, 2] - 0.3, p[0, 1], -(p[0, 0] - 0.3)
    expected = [1200 * xc / zc + 640, 1200 * yc / zc + 512]
    np.testing.assert_allclose(rig.project("cam1", p)[0], expected, atol=1e-9)
    np.testing.assert_allclose(rig.project("cam0", p)[0], [1200 * 0.05 / 0.31 + 640, 1200 * -0.02 / 0.31 + 512])
    o, d = rig.backproject("cam1", rig.project("cam1", p))
    np.testing.assert_allclose(o[0], [0.3, 0, 0.3], atol=1e-12)
    # the ray from cam1's centre passes through p
    np.testing.assert_allclose(np.cross(d[0], p[0] - o[0]), 0, atol=1e-12)
    assert rig.verdict == "PASS" and rig.info.bundle_id == doc["bundle_id"]
    assert rig.water_index == 1.34
    assert rig.with_water(1.35).water_index == 1.35


def test_directory_bundle_and_checksum_is_content_sha(tmp_path):
    doc = make_bundle(stereo_rig("OPENCV"), water={"refractive_index": 1.3395, "temperature_c": 10.0},
                      method="test", acquisition={"trigger": {"source": "Line0", "rate_hz": 10.0},
                                                  "exposure_s": {"cam0": 0.002, "cam1": 0.0025}},
                      inputs=[{"kind": "session", "path": "s1", "sha256": "0" * 64}], notes="tank run 3")
    f = write_bundle(doc, tmp_path / "bundle")
    assert f == tmp_path / "bundle" / "bundle.json"
    on_disk = json.loads(f.read_text())
    body = {k: v for k, v in on_disk.items() if k != "checksum"}
    import hashlib
    assert on_disk["checksum"]["sha256"] == hashlib.sha256(canonical_bytes(body)).hexdigest()
    got, _ = read_bundle(tmp_path / "bundle")
    assert got["acquisition"]["exposure_s"]["cam1"] == 0.0025 and got["provenance"]["notes"] == "tank run 3"


def test_hand_edits_and_corruption_are_detected(tmp_path):
    doc, f = _bundle(tmp_path)
    text = f.read_text()
    # promoting the verdict by hand is an edit the checksum catches
    f.write_text(text.replace('"verdict": "NOT_VALIDATED"', '"verdict": "PASS"', 1))
    with pytest.raises(BundleCorruptError, match="corrupted or edited"):
        load_bundle(f)
    # one digit of a focal length
    f.write_text(text.replace("1200.0", "1201.0", 1))
    with pytest.raises(BundleCorruptError, match="SHA-256"):
        load_bundle(f, allow_unvalidated=True)
    # a truncated upload
    f.write_text(text[: len(text) // 2])
    with pytest.raises(BundleCorruptError, match="not valid JSON"):
        load_bundle(f, allow_unvalidated=True)
    f.write_bytes(b"\xff\xfe" + text.encode())
    with pytest.raises(BundleCorruptError, match="UTF-8"):
        load_bundle(f, allow_unvalidated=True)


def test_every_load_validates_the_schema(tmp_path):
    doc, f = _bundle(tmp_path)
    bad = json.loads(f.read_text())
    bad["rig"]["cameras"][1]["lens"]["model"] = "KANNALA"
    bad["rig"]["cameras"][0]["rig_from_camera"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    bad["checksum"]["sha256"] = content_sha256(bad)  # a correct checksum does not excuse a bad schema
    f.write_text(json.dumps(bad))
    with pytest.raises(BundleError) as e:
        load_bundle(f, allow_unvalidated=True)
    assert "rig.cameras.1.lens.model" in str(e.value) and "rig.cameras.0.rig_from_camera" in str(e.value)


def test_unknown_versions_are_refused(tmp_path):
    doc, f = _bundle(tmp_path)
    newer = dict(doc, version=3)
    newer["checksum"] = dict(doc["checksum"], sha256=content_sha256(newer))
    f.write_text(json.dumps(newer))
    with pytest.raises(BundleVersionError, match="newer than this software"):
        load_bundle(f, allow_unvalidated=True)
    f.write_text(json.dumps({"hello": 1}))
    with pytest.raises(BundleError, match="not a bubblebox calibration bundle"):
        load_bundle(f)


def test_unvalidated_and_failed_bundles_are_refused(tmp_path):
    doc, f = _bundle(tmp_path)
    with pytest.raises(BundleNotValidatedError, match="NOT_VALIDATED"):
        load_bundle(f)
    assert load_bundle(f, allow_unvalidated=True).verdict == "NOT_VALIDATED"
    write_bundle(_passed(doc, "FAIL"), f)
    with pytest.raises(BundleNotValidatedError, match="FAILED"):
        load_bundle(f)
    write_bundle(_passed(doc, "WARN"), f)
    assert load_bundle(f).verdict == "WARN"


def _v0_document(rig):
    """The made-up pre-release layout: camera_from_rig as 16 row-major numbers, size [w, h]."""
    import hashlib
    cams = {}
    for name, cam in rig.cameras.items():
        cams[name] = {"model": cam.lens.name, "params": cam.lens.params.tolist(),
                      "size": [cam.width, cam.height],
                      "pose": np.linalg.inv(rig.rig_from_camera[name]).reshape(-1).tolist()}
    body = {"bubblebox_bundle": 0, "created": "2025-06-01T12:00:00Z", "water_index": 1.337, "validated": True,
            "cameras": cams}
    body["sha256"] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return body


def test_v0_bundles_are_migrated_on_read(tmp_path):
    rig = stereo_rig("OPENCV")
    f = tmp_path / "old.json"
    f.write_text(json.dumps(_v0_document(rig)))
    doc, _ = read_bundle(f)
    assert doc["version"] == 2 and doc["water"]["refractive_index"] == 1.337
    assert doc["world"]["source"] == "unknown" and doc["world"]["world_from_rig"] is None
    assert doc["validation"]["verdict"] == "NOT_VALIDATED"  # v0 kept no thresholds: re-validate
    loaded = load_bundle(f, allow_unvalidated=True)
    pts = np.array([[0.01, 0.02, 0.3], [-0.03, 0.01, 0.28]])
    for cam in ("cam0", "cam1"):
        np.testing.assert_allclose(loaded.project(cam, pts), rig.project(cam, pts), atol=1e-9)
    # a tampered v0 file is refused before migration
    v0 = _v0_document(rig)
    v0["water_index"] = 1.0
    f.write_text(json.dumps(v0))
    with pytest.raises(BundleCorruptError, match="v0 sha256"):
        read_bundle(f)


def test_load_bundle_stays_light(tmp_path):
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.geometry.rig import Rig
    base = stereo_rig()
    rig = Rig({n: Camera(c.lens, FlatPort([0, 0, 1.0], 0.01, [(0.008, 1.49)], 1.34)) for n, c in base.cameras.items()},
              base.rig_from_camera)  # refractive cameras: the housing code must be light too
    doc, f = _bundle(tmp_path, rig)
    write_bundle(_passed(doc), f)
    code = (
        "import sys, bubblebox_cal\n"
        f"rig = bubblebox_cal.load_bundle({str(f)!r})\n"
        "import numpy as np\n"
        "px = rig.project('cam1', np.array([[0.0, 0.0, 0.3]]))\n"
        "o, d = rig.backproject('cam0', px)\n"
        "assert np.isfinite(px).all() and np.isfinite(o).all()\n"
        "rig = rig.with_water(1.35)\n"
        "heavy = [m for m in ('cv2', 'scipy', 'mrcal', 'matplotlib', 'shapely', 'yaml', 'bubblebox_cal.calibration',"
        " 'bubblebox_cal.bundle.validation', 'bubblebox_cal.bundle.deploy', 'bubblebox_cal.calibration.intrinsics')"
        " if m in sys.modules]\n"
        "print(heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_schema_is_package_data():
    from importlib import resources
    s = json.loads(resources.files("bubblebox_cal.bundle.schema").joinpath("bundle-v1.schema.json").read_text())
    assert s["properties"]["version"] == {"const": 1}


def test_deploy_target_parsing_and_ssh_argv():
    from bubblebox_cal.bundle.deploy import DeployError, SshOptions, Target, parse_target
    assert parse_target("root@box:/opt/cal") == Target("/opt/cal", "box", "root")
    assert parse_target("box:cal") == Target("cal", "box", None)
    assert parse_target("ssh://pi@10.0.0.7:2222/opt/cal dir") == Target("/opt/cal dir", "10.0.0.7", "pi", 2222)
    assert parse_target("/mnt/usb/cal").host is None and parse_target("./a:b").host is None
    argv = SshOptions(identity="k", options=("UserKnownHostsFile=kh",)).command(parse_target("ssh://u@h:22/x"))
    # StrictHostKeyChecking=yes first: ssh keeps the first value, so nothing after it can relax it
    assert argv == ["ssh", "-i", "k", "-o", "StrictHostKeyChecking=yes", "-o", "BatchMode=yes", "-o",
                    "UserKnownHostsFile=kh", "-p", "22", "-l", "u", "--", "h", "python3 -"]  # no path on it
    with pytest.raises(DeployError, match="unverified host keys"):
        SshOptions(options=("StrictHostKeyChecking accept-new",)).command(parse_target("h:/x"))


def test_housing_fields_are_in_the_schema(tmp_path):
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.dome import DomePort
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.geometry.rig import Rig
    base = stereo_rig()
    rig = Rig({"cam0": Camera(base.cameras["cam0"].lens, FlatPort([0, 0, 1.0], 0.01, [(0.008, 1.49)], 1.34)),
               "cam1": Camera(base.cameras["cam1"].lens, DomePort([0, 0, 0.001], 0.05, 0.006, 1.49, 1.34))},
              base.rig_from_camera)
    doc, f = _bundle(tmp_path, rig)
    assert load_bundle(f, allow_unvalidated=True).cameras["cam1"].housing.kind == "dome"
    bad = json.loads(f.read_text())
    del bad["rig"]["cameras"][0]["housing"]["distance"]
    bad["checksum"]["sha256"] = content_sha256(bad)
    f.write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="rig.cameras.0.housing"):
        load_bundle(f, allow_unvalidated=True)


def test_canonical_agrees_with_the_rfc8785_package(tmp_path):
    """canonical.py stays (it runs alone on the box: standard library, Python 3.7); the `rfc8785` package is the
    independent implementation it must match byte for byte: random IEEE-754 doubles, strings, a sealed bundle."""
    import random
    import struct

    import rfc8785  # the test extra
    rng = random.Random(7)
    for _ in range(20000):
        v = struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
        if v == v and abs(v) != float("inf"):
            assert canonical_bytes(v) == rfc8785.dumps(v), repr(v)
    strings = ["", "\u20ac$\u000f\nA'B\"\\\\\"/", "\U0001f600 \u00e9\u0000\u001f\u007f", "\ud7ff\ue000"]
    doc = {"b": strings, "a": {"\u00e9": 1, "e": [1e21, 1e-7, -0.0, 5e-324, 1.7976931348623157e308, 10, True,
                                                None, False]}, "\U0001f600": "x", "\u0080": 2}
    assert canonical_bytes(doc) == rfc8785.dumps(doc)
    write_bundle(make_bundle(stereo_rig("OPENCV"), water=1.334, method="test"), tmp_path / "b.json")
    on_disk = json.loads((tmp_path / "b.json").read_text())
    body = {k: v for k, v in on_disk.items() if k != "checksum"}
    assert hashlib.sha256(rfc8785.dumps(body)).hexdigest() == on_disk["checksum"]["sha256"]
