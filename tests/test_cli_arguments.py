"""Every numeric option of both CLIs refuses NaN, infinities, overflow, text and out-of-range values while the
arguments are parsed (exit 2, the option named), and accepts the values it documents; a few cheap commands run
end to end on generated values without an internal error."""
import argparse
import contextlib
import io
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bubblebox_cal.cli import COMMANDS as CAL_COMMANDS
from bubblebox_core.cli import build_parser
from bubblebox_core.errors import EXIT_INTERNAL
from bubblebox_ctrl.cli import COMMANDS as CTRL_COMMANDS

PARSERS = {"bubblebox-cal": build_parser("bubblebox-cal", "", CAL_COMMANDS, "test"),
           "bubblebox-ctrl": build_parser("bubblebox-ctrl", "", CTRL_COMMANDS, "test")}
BAD = ["nan", "NaN", "inf", "-inf", "1e999", "-1e999", "x", "", "1,5", "0x10", "--", "1.5.2"]


def _subparsers(parser, prefix=()):
    """(command words, subparser) of every (nested) subcommand."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield prefix + (name,), sp
                yield from _subparsers(sp, prefix + (name,))


def _numeric_options():
    out = []
    for prog, parser in PARSERS.items():
        for words, sp in _subparsers(parser):
            for a in sp._actions:
                if a.option_strings and a.type in (float, int) or getattr(a.type, "bubblebox_range", None):
                    out.append((prog, words, a))
    return out


OPTIONS = _numeric_options()
IDS = [f"{p.split('-')[1]}:{' '.join(w)}:{a.option_strings[-1]}" for p, w, a in OPTIONS]


def test_no_numeric_option_takes_bare_float_or_int():
    """A bare float/int type accepts nan/inf/negative counts; every option uses a bubblebox_core.arg_types
    converter (an int with a fixed `choices` list is fine)."""
    bare = [i for i, (_, _, a) in zip(IDS, OPTIONS) if a.type in (float, int) and not a.choices]
    assert len(OPTIONS) >= 60 and not bare, bare


def _parse(option, value):
    """(2, message) if the option's converter refuses `value`, else (0, "")."""
    try:
        option.type(value)
        return 0, ""
    except argparse.ArgumentTypeError as e:
        return 2, str(e)


RANGED = [i for i, (_, _, a) in enumerate(OPTIONS) if not a.choices]  # fixed-choice options: argparse's own check


@pytest.mark.parametrize("i", RANGED, ids=[IDS[i] for i in RANGED])
def test_bad_numbers_are_refused_while_parsing(i):
    prog, words, a = OPTIONS[i]
    kind, low, high, low_open = a.type.bubblebox_range
    for text in BAD + ([str(low - 1)] if low is not None else []) + ([str(high * 2 + 1)] if high else []):
        rc, msg = _parse(a, text)
        assert rc == 2 and msg, (a.option_strings, text)
    # the real parser: exit 2 and the option named, nothing run
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
        PARSERS[prog].parse_args([*words, f"{a.option_strings[-1]}=nan"])
    assert e.value.code == 2 and a.option_strings[-1] in err.getvalue(), err.getvalue()
    # its default and a value inside the range are accepted
    if a.default is not None:
        assert a.type(str(a.default)) == a.default
    inside = low if low is not None and not low_open else (low or 0) + 1
    if high is not None:
        inside = min(inside, high)
    assert a.type(str(kind(inside))) == kind(inside)


ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                st.text(max_size=8), st.sampled_from(BAD))


@settings(max_examples=300, deadline=None)
@given(i=st.integers(0, len(OPTIONS) - 1), text=ANY)
def test_any_text_is_a_value_in_range_or_refused(i, text):
    _, _, a = OPTIONS[i]
    if a.choices:
        return
    kind, low, high, low_open = a.type.bubblebox_range
    try:
        v = a.type(text)
    except argparse.ArgumentTypeError:
        return
    assert isinstance(v, kind) and math.isfinite(v)
    assert low is None or (v > low if low_open else v >= low)
    assert high is None or v <= high


def _run(argv):
    from bubblebox_cal.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(t=ANY, s=ANY, d=ANY, w=ANY)
def test_water_index_on_any_values(t, s, d, w):
    """End to end, in process: a refraction index or an input error, never an internal error."""
    rc, out, err = _run(["water-index", "--temperature", t, "--salinity", s, "--depth", d, "--wavelength", w,
                         "--json"])
    assert rc in (0, 2) and rc != EXIT_INTERNAL and "Traceback" not in err, err
    if rc == 0:
        n = json.loads(out)["refractive_index"]
        assert 1.0 < n < 1.5


RANGES = st.one_of(st.tuples(ANY, ANY).map(":".join), ANY, st.sampled_from(["0.3:0.1", "0:0.1", "nan:1", "1e-9:1e9"]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(r=RANGES, diam=ANY)
def test_caustic_check_range_and_size(r, diam):
    """--range NEAR:FAR is text parsed by the command itself: any text gives a verdict or an input error."""
    rc, out, err = _run(["caustic-check", "default:flatport", "--range", r, "--grid", "5", "--depths", "2",
                         "--bubble-diameter", diam, "--json"])
    assert rc in (0, 2) and "Traceback" not in err, err


# ------------------------------------------------------------------------------------------- paths
def _paths(tmp):
    (tmp / "dir").mkdir(exist_ok=True)
    (tmp / "empty.json").write_bytes(b"")
    (tmp / "binary.json").write_bytes(bytes(range(256)) * 4)
    (tmp / "text.json").write_text("hello\n")
    return {"missing": tmp / "nope.json", "directory": tmp / "dir", "empty": tmp / "empty.json",
            "binary": tmp / "binary.json", "not json": tmp / "text.json", "/dev/null": "/dev/null"}


def _good_bundle(tmp):
    from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
    from bundle_helpers import stereo_rig
    doc = with_validation(make_bundle(stereo_rig(), water=1.0, method="test", bundle_id="P"),
                          {"verdict": "PASS", "reason": "t", "checks": [], "validated_utc": "2026-01-01T00:00:00Z",
                           "profile": {"name": "t"}})
    return write_bundle(doc, tmp / "good.json")


PATH_COMMANDS = {
    "bundle show": lambda p, g: ["bundle", "show", p],
    "bundle export": lambda p, g: ["bundle", "export", p, "--format", "opencv", "--out", g.parent / "exp"],
    "bundle import --camera": lambda p, g: ["bundle", "import", "--camera", p, "--out", g.parent / "imp.json",
                                            "--water-index", "1.0"],
    "validate": lambda p, g: ["validate", p],
    "validate --observations": lambda p, g: ["validate", g, "--observations", p, "--no-write"],
    "validate --profile": lambda p, g: ["validate", g, "--observations", p, "--profile", p, "--no-write"],
    "deployed --on": lambda p, g: ["deployed", "--on", p],
    "deploy BUNDLE": lambda p, g: ["deploy", p, "--to", g.parent / "box", "--init"],
    "caustic-check CAMERA": lambda p, g: ["caustic-check", p, "--range", "0.1:0.3"],
    "detect SESSION": lambda p, g: ["detect", p, "--target", "checkerboard:9x6:0.02", "--no-progress"],
    "detect --target FILE": lambda p, g: ["detect", g.parent / "dir", "--target", p, "--no-progress"],
    "reconstruct SESSION": lambda p, g: ["reconstruct", g, p, "--out", g.parent / "rec", "--no-progress"],
}


@pytest.mark.parametrize("command", list(PATH_COMMANDS))
def test_bad_paths_are_input_errors(tmp_path, command):
    """A missing file, a folder, an empty, binary or non-JSON file, /dev/null: exit 1 or 2 with a message,
    never an internal error; nothing written next to the inputs."""
    good = _good_bundle(tmp_path)
    for kind, p in _paths(tmp_path).items():
        before = sorted(x.name for x in tmp_path.iterdir())
        rc, out, err = _run([str(a) for a in PATH_COMMANDS[command](p, good)])
        assert rc in (1, 2) and (err.strip() or out.strip()) and "Traceback" not in err, (kind, rc, err)
        assert "internal error" not in err, (kind, err)
        assert sorted(x.name for x in tmp_path.iterdir()) == before, (kind, "wrote files")
