"""Session layout: crash safety, torn lines, folder sessions, clear errors."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from bubblebox_core.session import CameraInfo, SessionError, SessionWriter, open_session


def _img(v, shape=(8, 10)):
    return np.full(shape, v, np.uint8)


def test_write_and_read_back(tmp_path):
    cams = [CameraInfo("cam0", 10, 8), CameraInfo("cam1", 10, 8)]
    with SessionWriter(tmp_path / "s", cams, source="test") as w:
        for i in range(3):
            w.write_frame("cam0", i, _img(i), timestamp_s=i / 120)
            if i != 1:
                w.write_frame("cam1", i, _img(10 + i), timestamp_s=i / 120)
    s = open_session(tmp_path / "s")
    assert s.state == "complete"
    assert s.manifest["frames_written"] == {"cam0": 3, "cam1": 2}
    assert s.synchronized_frames() == [0, 2]
    assert int(s.read_image("cam1", 2)[0, 0]) == 12
    assert s.frame("cam0", 1).meta["timestamp_s"] == pytest.approx(1 / 120)


def test_exception_marks_aborted(tmp_path):
    with pytest.raises(RuntimeError):
        with SessionWriter(tmp_path / "s", [CameraInfo("cam0", 10, 8)], source="test") as w:
            w.write_frame("cam0", 0, _img(1))
            raise RuntimeError("camera vanished")
    s = open_session(tmp_path / "s")
    assert s.state == "aborted" and "camera vanished" in s.manifest["error"]
    assert len(s.frames("cam0")) == 1


def test_killed_writer_leaves_written_frames_readable(tmp_path):
    code = (
        "import numpy as np, os, sys\n"
        "from bubblebox_core.session import CameraInfo, SessionWriter\n"
        f"w = SessionWriter({str(tmp_path / 's')!r}, [CameraInfo('cam0', 10, 8)], source='test')\n"
        "for i in range(5):\n"
        "    w.write_frame('cam0', i, np.full((8, 10), i, np.uint8))\n"
        "    print(i, flush=True)\n"
        "w._files['cam0'].write('{\"frame\": 5, \"fi')\n"  # a torn line, as if killed mid-write
        "w._files['cam0'].flush()\n"
        "os._exit(9)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=False, capture_output=True)
    s = open_session(tmp_path / "s")
    assert s.state == "recording"
    assert [r.frame for r in s.frames("cam0")] == [0, 1, 2, 3, 4]
    assert all(int(s.read_image("cam0", i)[0, 0]) == i for i in range(5))


def test_folder_sessions(tmp_path):
    for d in ("L", "R"):
        (tmp_path / d).mkdir()
        for n in ("a.png", "b.png"):
            cv2.imwrite(str(tmp_path / d / n), _img(3))
    (tmp_path / "R" / "c.png").write_bytes(b"")
    s = open_session([tmp_path / "L", tmp_path / "R"])
    assert s.cameras == ["cam0", "cam1"] and s.synchronized_frames() == [0, 1]
    assert s.camera_info("cam0").width == 10
    mono = open_session(tmp_path / "L")
    assert mono.cameras == ["cam0"]


def test_errors_name_the_file(tmp_path):
    with pytest.raises(SessionError, match="no such session"):
        open_session(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionError, match="no images"):
        open_session(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "session.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(SessionError, match="session.json: field 'format'"):
        open_session(tmp_path / "bad")


def test_refuses_to_overwrite(tmp_path):
    SessionWriter(tmp_path / "s", [CameraInfo("cam0", 10, 8)], source="test").close()
    with pytest.raises(SessionError, match="already exists"):
        SessionWriter(tmp_path / "s", [CameraInfo("cam0", 10, 8)], source="test")


def test_cli_session_info_exit_codes(tmp_path):
    SessionWriter(tmp_path / "s", [CameraInfo("cam0", 10, 8)], source="test").close()
    r = subprocess.run([sys.executable, "-m", "bubblebox_ctrl", "session-info", str(tmp_path / "s"), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["cameras"] == {"cam0": 0}
    r = subprocess.run([sys.executable, "-m", "bubblebox_ctrl", "session-info", str(tmp_path / "nope")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no such session" in r.stderr
