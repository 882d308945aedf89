"""The one error root and the one place the CLI maps errors to exit codes; atomic writes and the umask."""
from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap

import pytest

from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.calibration.targets import TargetSpecError
from bubblebox_cal.geometry.housings import HousingError
from bubblebox_cal.geometry.lenses import LensModelError
from bubblebox_cal.io.calibmar import CameraFileError
from bubblebox_core.atomic import atomic_write_json, atomic_write_text
from bubblebox_core.errors import BubbleboxError, HardwareError, InputError
from bubblebox_core.session import SessionError
from bubblebox_ctrl.cameras.aravis import CameraError
from bubblebox_ctrl.trigger.box import TriggerBoxError


@pytest.mark.parametrize("cls,code", [(HousingError, 2), (LensModelError, 2), (CameraFileError, 2),
                                      (BundleError, 2), (SessionError, 2), (TargetSpecError, 2),
                                      (CameraError, 2), (TriggerBoxError, 2)])
def test_project_errors_share_one_root(cls, code):
    assert issubclass(cls, BubbleboxError) and cls.exit_code == code
    assert issubclass(cls, (InputError, HardwareError))


def _write_command(tmp_path, body: str) -> None:
    (tmp_path / "probe_cmd.py").write_text("HELP = 'probe'\n\n\ndef add_arguments(p):\n    pass\n\n\n"
                                           "def run(args):\n" + textwrap.indent(textwrap.dedent(body), "    ") + "\n")


def _cli_code(tmp_path) -> str:
    return (f"import sys; sys.path.insert(0, {str(tmp_path)!r}); from bubblebox_core.cli import run_cli; "
            "sys.exit(run_cli('probe', 'probe', [('go', 'probe_cmd')], '0', ['go']))")


def _run(tmp_path, body: str):
    """A one-command CLI through `run_cli`, whose `run` does `body`."""
    _write_command(tmp_path, body)
    env = dict(os.environ, TMPDIR=str(tmp_path))
    return subprocess.run([sys.executable, "-c", _cli_code(tmp_path)], capture_output=True, text=True, env=env,
                          timeout=60)


@pytest.mark.parametrize("body,code,word", [
    ("from bubblebox_core.errors import InputError\nraise InputError('f.json: field x: fix it')", 2, "error"),
    ("from bubblebox_core.errors import CheckFailed\nraise CheckFailed('verdict FAIL')", 1, "check failed"),
    ("from bubblebox_core.errors import HardwareError\nraise HardwareError('box silent')", 2, "error"),
    ("open('/nonexistent/dir/x.json')", 2, "/nonexistent/dir/x.json"),
    ("return 0", 0, ""),
])
def test_errors_map_to_exit_codes_once(tmp_path, body, code, word):
    r = _run(tmp_path, body)
    assert r.returncode == code, r.stderr
    assert word in r.stderr and "Traceback" not in r.stderr


def test_a_bug_is_exit_70_with_the_traceback_in_a_named_file(tmp_path):
    r = _run(tmp_path, "x = {}\nreturn x['missing']")
    assert r.returncode == 70 and "Traceback" not in r.stderr
    assert "internal error (KeyError: 'missing')" in r.stderr
    where = r.stderr.split("the traceback is in ")[1].split(". Please")[0]
    text = open(where).read()
    assert "Traceback" in text and "x['missing']" in text


def test_a_closed_pipe_is_a_quiet_exit(tmp_path):
    _write_command(tmp_path, "for i in range(200000):\n    print('line', i)\nreturn 0")
    p = subprocess.run(["bash", "-o", "pipefail", "-c", f'{sys.executable} -c "{_cli_code(tmp_path)}" | head -1'],
                       capture_output=True, text=True, timeout=60)
    assert p.stdout == "line 0\n" and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert p.returncode == 141  # what a tool killed by SIGPIPE reports: pipefail sees the output was cut


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_atomic_writes_respect_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        a = atomic_write_text(tmp_path / "a.txt", "x")
        b = atomic_write_json(tmp_path / "sub" / "b.json", {"x": 1})
    finally:
        os.umask(old)
    for p in (a, b):
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
        # the same mode a plain open() gives under that umask
    old = os.umask(mask)
    try:
        with open(tmp_path / "plain.txt", "w") as f:
            f.write("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode) == stat.S_IMODE(a.stat().st_mode)
