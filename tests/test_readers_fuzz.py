"""Property-based tests over every file reader a user can hand a file to.

Each reader gets a valid file written by the project's own writer, then hypothesis mutates it: a field's value
replaced (NaN, inf, huge, negative, zero, wrong type, deeply nested), a field deleted, the text truncated or a
byte flipped, a number token replaced by a bad one. The reader must return a usable value or raise its input
error class (the one the CLI maps to exit 2) with a message naming the file; any other exception fails.
Figures for docs/reliability.md: BUBBLEBOX_FUZZ_STATS=FILE writes the per-reader counts of one run.
"""
import atexit
import collections
import copy
import functools
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bundle_helpers import stereo_rig

EXAMPLES = int(os.environ.get("BUBBLEBOX_FUZZ_EXAMPLES", "40"))
# CI replays the same examples every run (derandomize): a red CI is then a reproducible finding, not a draw
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, print_blob=True,
                derandomize=bool(os.environ.get("CI")),
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
DEEP = "__bubblebox_deep__"  # replaced in the text by a nesting far deeper than any parser's recursion limit
DEPTH = 3000
SLOW_DEPTH = 1100  # pure-Python parsers (PyYAML, mrcal) take ~1 s per deep file: just over the recursion limit
SLOW = settings(FUZZ, max_examples=max(10, EXAMPLES // 2))

STATS = collections.defaultdict(lambda: collections.Counter())


def _write_stats():
    out = os.environ.get("BUBBLEBOX_FUZZ_STATS")
    if out and STATS:
        Path(out).write_text(json.dumps({k: dict(v) for k, v in sorted(STATS.items())}, indent=1) + "\n")


atexit.register(_write_stats)

# ------------------------------------------------------------------------------------------- mutations
SCALARS = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0, -1, 0.5, 1e308, -1e308, 1e-320, 10 ** 30, -(10 ** 30),
                     True, False, None, "", "x", "NaN", "1e999", [], {}, [[]], [None], {"": None}, DEEP]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70),
    st.text(max_size=6),
)
VALUES = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=5),
    st.recursive(SCALARS, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=3), c, max_size=3),
                 max_leaves=6),
)
BAD_TOKENS = [".nan", ".inf", "-.inf", "nan", "inf", "NaN", "Infinity", "1e999", "-1", "0", "x", "[", "{", "\"",
              "[]", "{}", "null", "true", "99999999999999999999999", "-0", "1.5", "'", "\t", ""]


def _paths(doc, prefix=()):
    """Every (path to a node) of a JSON-like document, the root included."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


def _set(doc, path, value):
    if not path:
        return value
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


def _delete(doc, path):
    if not path:
        return doc
    node = doc
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]
    return doc


def mutate_doc(data, doc):
    """1-3 structural mutations of a copy of `doc`; returns (doc, description)."""
    doc = json.loads(json.dumps(doc))
    what = []
    for _ in range(data.draw(st.integers(1, 3), label="n_mutations")):
        paths = _paths(doc)
        path = data.draw(st.sampled_from(paths), label="path")
        if path and data.draw(st.booleans(), label="delete"):
            doc = _delete(doc, path)
            what.append(f"del {path}")
        else:
            v = data.draw(VALUES, label="value")
            doc = _set(doc, path, v)
            what.append(f"set {path}")
        if not isinstance(doc, (dict, list)):
            break
    return doc, what


def mutate_text(data, text: str, depth: int = DEPTH) -> str:
    """One text-level mutation: truncate, flip a byte, replace a number token, drop or duplicate a line."""
    kind = data.draw(st.sampled_from(["truncate", "flip", "token", "line", "deep"]), label="text_mutation")
    if kind == "truncate":
        return text[:data.draw(st.integers(0, max(0, len(text) - 1)), label="cut")]
    if kind == "flip":
        b = bytearray(text.encode("utf-8"))
        if b:
            i = data.draw(st.integers(0, len(b) - 1), label="at")
            b[i] = data.draw(st.integers(0, 255), label="byte")
        return b.decode("utf-8", "surrogateescape")
    if kind == "token":
        nums = list(re.finditer(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", text))
        if not nums:
            return text
        m = data.draw(st.sampled_from(nums), label="number")
        return text[:m.start()] + data.draw(st.sampled_from(BAD_TOKENS), label="token") + text[m.end():]
    if kind == "deep":
        nums = list(re.finditer(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", text)) or [re.match("", text)]
        m = data.draw(st.sampled_from(nums), label="number")
        return text[:m.start()] + "[" * depth + "]" * depth + text[m.end():]
    lines = text.split("\n")
    i = data.draw(st.integers(0, max(0, len(lines) - 1)), label="line")
    if data.draw(st.booleans(), label="drop"):
        del lines[i:i + 1]
    else:
        lines.insert(i, lines[i] if lines else "")
    return "\n".join(lines)


def render_json(doc) -> str:
    return json.dumps(doc, allow_nan=True).replace(f'"{DEEP}"', "[" * DEPTH + "]" * DEPTH)


def render_yaml(doc) -> str:
    return yaml.safe_dump(doc, default_flow_style=None).replace(DEEP, "[" * SLOW_DEPTH + "]" * SLOW_DEPTH)


def fuzz_text(data, doc, render, depth=DEPTH):
    """The file text: a structurally mutated document, or the valid one mutated as text."""
    if data.draw(st.booleans(), label="structural"):
        mutated, _ = mutate_doc(data, doc)
        try:
            return render(mutated)
        except (ValueError, TypeError, OverflowError, yaml.YAMLError, RecursionError):
            return render(doc)
    return mutate_text(data, render(doc), depth)


def check(name, path: Path, call, errors, after=None):
    """call() must return (then `after(value)` must work too) or raise one of `errors` naming the file."""
    try:
        value = call()
    except errors as e:
        msg = str(e)
        assert path.name in msg or str(path) in msg, f"{name}: error does not name the file: {msg!r}"
        STATS[name]["input error"] += 1
        return None
    if after is not None:
        after(value)
    STATS[name]["value"] += 1
    return value


def write(path: Path, text: str):
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    return path


# ------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def work():
    d = Path(tempfile.mkdtemp(prefix="bubblebox-fuzz-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _flat_camera():
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.flat import FlatPort
    lens = stereo_rig("OPENCV").cameras["cam0"].lens
    n = np.array([0.01, -0.005, 1.0])
    return Camera(lens, FlatPort(n / np.linalg.norm(n), 0.012, [(0.01, 1.49)], 1.334))


def _dome_camera():
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.dome import DomePort
    lens = stereo_rig("OPENCV").cameras["cam0"].lens
    return Camera(lens, DomePort([0.0, 0.0, 0.001], 0.05, 0.01, 1.49, 1.334))


PTS = np.array([[0.01, 0.02, 0.3], [-0.03, 0.01, 0.28]])


def _use_camera(cam):
    cam = cam[0] if isinstance(cam, tuple) else cam
    cam.project(PTS) if hasattr(cam, "project") else None


# ------------------------------------------------------------------------------------------- camera files
@SLOW
@given(data=st.data())
def test_calibmar_yaml(work, data):
    from bubblebox_cal.io.calibmar import CameraFileError, calibmar_text, read_calibmar_with_pose
    from bubblebox_cal.io.camera_files import load_camera
    T = stereo_rig().rig_from_camera["cam1"]
    seed = yaml.safe_load(calibmar_text(_flat_camera(), camera1_from_camera=T))
    f = write(work / "calibration.yaml", fuzz_text(data, seed, render_yaml, SLOW_DEPTH))
    check("camera yaml (calibmar)", f, lambda: read_calibmar_with_pose(f), CameraFileError, _use_camera)
    check("camera yaml (calibmar)", f, lambda: load_camera(f), CameraFileError, _use_camera)


@FUZZ
@given(data=st.data())
def test_camera_json(work, data):
    from bubblebox_cal.io.calibmar import CameraFileError
    from bubblebox_cal.io.camera_files import camera_file_dict, load_camera
    cam = _flat_camera() if data.draw(st.booleans(), label="flat") else _dome_camera()
    f = write(work / "c.camera.json", fuzz_text(data, camera_file_dict(cam), render_json))
    check("camera .camera.json", f, lambda: load_camera(f), CameraFileError, _use_camera)


@SLOW
@given(data=st.data())
def test_mrcal_cameramodel(work, data):
    from bubblebox_cal.io.calibmar import CameraFileError
    from bubblebox_cal.io.camera_files import load_camera
    from bubblebox_cal.io.mrcal import format_cameramodel
    text = format_cameramodel(stereo_rig("OPENCV").cameras["cam0"].lens)
    f = write(work / "c.cameramodel", mutate_text(data, text, SLOW_DEPTH))
    check("mrcal .cameramodel", f, lambda: load_camera(f), CameraFileError, _use_camera)


@FUZZ
@given(data=st.data())
def test_opencv_yaml(work, data):
    from bubblebox_cal.io.opencv import (
        OpenCVIOError,
        read_opencv_camera,
        read_opencv_stereo,
        write_opencv_camera,
        write_opencv_stereo,
    )
    rig = stereo_rig("OPENCV")
    lens = rig.cameras["cam0"].lens
    if data.draw(st.booleans(), label="stereo"):
        seed = write_opencv_stereo(work / "seed_stereo.yaml", lens, lens, np.linalg.inv(rig.rig_from_camera["cam1"]))
        f = write(work / "stereo.yaml", mutate_text(data, seed.read_text()))
        check("OpenCV yaml", f, lambda: read_opencv_stereo(f), OpenCVIOError)
    else:
        seed = write_opencv_camera(work / "seed_cam.yaml", lens)
        f = write(work / "cam.yaml", mutate_text(data, seed.read_text()))
        check("OpenCV yaml", f, lambda: read_opencv_camera(f), OpenCVIOError)


# ------------------------------------------------------------------------------------------- rig, bundle
@FUZZ
@given(data=st.data())
def test_rig_json(work, data):
    from bubblebox_cal.bundle.errors import BundleError
    from bubblebox_cal.bundle.imports import read_rig_json
    rig = stereo_rig()
    seed = {"rig_from_camera": {n: rig.rig_from_camera[n].tolist() for n in rig.names}, "rms_px": 0.2}
    if data.draw(st.booleans(), label="as_list"):
        seed["rig_from_camera"] = list(seed["rig_from_camera"].values())
    f = write(work / "RIG.json", fuzz_text(data, seed, render_json))

    def usable(T):
        assert set(T) == {"cam0", "cam1"} and all(np.all(np.isfinite(m)) for m in T.values())
    check("RIG.json", f, lambda: read_rig_json(f, ["cam0", "cam1"]), BundleError, usable)


@functools.cache
def _bundle_seed():
    from bubblebox_cal.bundle.format import make_bundle, with_validation
    doc = make_bundle(stereo_rig("OPENCV"), water=1.34, method="test", bundle_id="F")
    return with_validation(doc, {"verdict": "PASS", "reason": "test", "checks": [],
                                 "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})


@FUZZ
@given(data=st.data())
def test_bundle(work, data):
    from bubblebox_cal.bundle import load_bundle
    from bubblebox_cal.bundle.errors import BundleError
    from bubblebox_cal.bundle.format import seal
    seed = copy.deepcopy(_bundle_seed())
    if data.draw(st.booleans(), label="reseal"):
        # re-sealed after the edit, so the checks behind the checksum (schema, cameras, poses) are reached
        doc, _ = mutate_doc(data, seed)
        try:
            text = json.dumps(seal(doc), allow_nan=True)
        except Exception:  # noqa: BLE001 - a document even seal() cannot hash; the raw edit is still a test
            text = render_json(doc)
    else:
        text = fuzz_text(data, seed, render_json)
    f = write(work / "bundle.json", text)

    def usable(b):
        for n in b.names:
            b.project(n, PTS)
    check("bundle", f, lambda: load_bundle(f, allow_unvalidated=True, allow_failed=True), BundleError, usable)


@FUZZ
@given(data=st.data())
def test_rig_toml(work, data):
    import tomllib

    from bubblebox_cal.simulation.rig_file import RigFileError, load_rig, parse_rig, preset_path
    text = preset_path("bubblebox-flatport").read_text()
    if data.draw(st.booleans(), label="structural"):
        doc, _ = mutate_doc(data, tomllib.loads(text))
        f = work / "rig.toml"
        try:
            check("rig TOML", f, lambda: parse_rig(doc, source=str(f)), RigFileError)
        except RecursionError:
            raise AssertionError("RecursionError from parse_rig")
    else:
        f = write(work / "rig.toml", mutate_text(data, text))
        check("rig TOML", f, lambda: load_rig(f), RigFileError)


# ------------------------------------------------------------------------------------------- calibration data
@FUZZ
@given(data=st.data())
def test_correspondences(work, data):
    from bubblebox_cal.calibration.adjustment import View
    from bubblebox_cal.calibration.correspondences import (
        CorrespondenceError,
        correspondences_document,
        load_correspondences,
    )
    rig = stereo_rig()
    X = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0.0]])
    views = [View(n, 0, X, rig.cameras[n].project(X + [0, 0, 0.3])) for n in rig.names]
    seed = correspondences_document(rig.cameras, views)
    f = write(work / "corr.json", fuzz_text(data, seed, render_json))
    check("correspondences", f, lambda: load_correspondences(f), CorrespondenceError)


@FUZZ
@given(data=st.data())
def test_observations(work, data):
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.cli.validate import _check_ids, _observations_file
    from bubblebox_core.errors import InputError
    board = parse_target("checkerboard:9x6:0.02")
    seed = {"target": board.spec, "observations": {
        c: {"0": {"ids": [0, 1, 2], "pixels": [[10.0, 20.0], [30.0, 20.0], [10.0, 40.0]]},
            "3": {"ids": [5], "pixels": [[1.5, 2.5]]}} for c in ("cam0", "cam1")}}
    f = write(work / "obs.json", fuzz_text(data, seed, render_json))

    def usable(res):
        obs, spec, warnings = res
        _check_ids(f, obs, board)
        for frames in obs.values():
            for ids, px in frames.values():
                assert ids.dtype.kind == "i" and px.shape == (ids.size, 2) and np.all(np.isfinite(px))
    try:
        check("observations", f, lambda: _observations_file(f), InputError, usable)
    except InputError as e:  # from _check_ids: a corner id the board does not have
        assert "does not exist" in str(e) and f.name in str(e)
        STATS["observations"]["input error"] += 1


@FUZZ
@given(data=st.data())
def test_detections(work, data):
    from bubblebox_cal.calibration.board_detection import DetectionError, Detections, DetectorSettings
    from bubblebox_cal.calibration.targets import parse_target
    board = parse_target("checkerboard:9x6:0.02")
    found = {"file": "000000.png", "status": "found", "width": 64, "height": 48, "ids": [0, 1, 2],
             "pixels": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], "quality": {"sharpness": 1.0}}
    cams = {c: {"width": 64, "height": 48, "images": {0: dict(found), 1: {"file": "000001.png",
                                                                          "status": "unreadable", "reason": "x"}}}
            for c in ("cam0", "cam1")}
    seed = Detections(board, "s", cams, DetectorSettings()).to_dict()
    seed["updated_utc"] = "2026-01-01T00:00:00Z"  # the same seed every example
    f = write(work / "detections.json", fuzz_text(data, seed, render_json))

    def usable(det):
        for c in det.camera_names:
            det.image_size(c)
            for ids, px in det.observations(c).values():
                assert px.shape == (len(ids), 2)
            det.counts(c)
            det.problems(c)
            det.unusable_images(c)
    check("detections", f, lambda: Detections.load(f), DetectionError, usable)


# ------------------------------------------------------------------------------------------- sessions
@FUZZ
@given(data=st.data())
def test_session_manifest_and_frames(work, data):
    from bubblebox_core.session import SessionError, open_session
    root = work / "session"
    shutil.rmtree(root, ignore_errors=True)
    manifest = {"format": "bubblebox-session", "version": 1, "source": "test", "medium": "water",
                "created_utc": "2026-01-01T00:00:00Z", "state": "complete", "meta": {"target": "x"},
                "cameras": [{"name": c, "width": 8, "height": 6, "pixel_format": "Mono8"} for c in ("cam0", "cam1")],
                "frames_written": {"cam0": 2, "cam1": 2}, "last_frame": {"cam0": 1, "cam1": 1}}
    lines = [{"frame": i, "file": f"{i:06d}.png", "timestamp_s": 0.1 * i} for i in range(2)]
    for c in ("cam0", "cam1"):
        (root / c).mkdir(parents=True)
        for i in range(2):
            (root / c / f"{i:06d}.png").write_bytes(b"\x89PNG")
    target = data.draw(st.sampled_from(["manifest", "frames"]), label="file")
    if target == "manifest":
        f = write(root / "session.json", fuzz_text(data, manifest, render_json))
        write(root / "cam0" / "frames.jsonl", "\n".join(json.dumps(x) for x in lines) + "\n")
    else:
        write(root / "session.json", json.dumps(manifest))
        line = data.draw(st.integers(0, 1), label="line")
        text = [json.dumps(x) for x in lines]
        text[line] = fuzz_text(data, lines[line], render_json).replace("\n", " ")
        f = write(root / "cam0" / "frames.jsonl", "\n".join(text) + "\n" + json.dumps({"frame": 9, "file": "000000.png"}) + "\n")
    write(root / "cam1" / "frames.jsonl", "\n".join(json.dumps(x) for x in lines) + "\n")

    def usable(s):
        for c in s.cameras:
            info = s.camera_info(c)
            assert info.width > 0 and info.height > 0
            for r in s.frames(c):
                assert r.path.parent == root / c
        s.synchronized_frames()
        assert isinstance(s.missing, list)
    check("session manifest / frames.jsonl", f, lambda: open_session(root), SessionError, usable)


# ------------------------------------------------------------------------------------------- small config files
@FUZZ
@given(data=st.data())
def test_validation_profile(work, data):
    from bubblebox_cal.bundle.validation import DEFAULT_PROFILE, ProfileError, load_profile
    f = write(work / "profile.json", fuzz_text(data, DEFAULT_PROFILE, render_json))
    check("validation profile", f, lambda: load_profile(f), ProfileError)


@FUZZ
@given(data=st.data())
def test_board_file(work, data):
    from bubblebox_cal.calibration.targets import TargetSpecError, load_target, parse_target
    board = parse_target("charuco:10x7:0.03:0.022:DICT_5X5_100")
    if data.draw(st.booleans(), label="yaml"):
        f = write(work / "board.yaml", fuzz_text(data, board.to_dict(), render_yaml, SLOW_DEPTH))
    else:
        f = write(work / "board.json", fuzz_text(data, board.to_dict(), render_json))
    check("board file", f, lambda: load_target(f), TargetSpecError, lambda b: b.corner_points())
