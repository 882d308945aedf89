"""`bubblebox-cal validate BUNDLE [--session SESSION --target SPEC]`: the validation gates and the verdict."""
from __future__ import annotations

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_core.arg_types import number_in

HELP = "validate a bundle against a session's board views (or re-check it); exit 0 PASS, 1 WARN/FAIL"
DESCRIPTION = """\
Without data: re-check the bundle's integrity (schema, SHA-256) and report its recorded verdict.
With --session SESSION --target SPEC (or --observations OBS.json): detect the board in the synchronized
frames, triangulate its corners with the bundle's rig and run the gates (reprojection RMS, epipolar ray
distance, metric scale, coverage, uncertainty at the corridor centre; thresholds from --profile), then write
the verdict into the bundle (re-sealed; --no-write to only report, --out to write a copy).
Exit codes: 0 PASS, 1 WARN, FAIL or NOT_VALIDATED, 2 bad input."""


def add_arguments(p):
    p.add_argument("bundle", help="bundle .json file or directory with bundle.json")
    p.add_argument("--session", help="capture session (or image folders) showing the board to both cameras")
    p.add_argument("--target", help="board spec or board file, e.g. checkerboard:9x6:0.025")
    add_detector_argument(p)
    p.add_argument("--detections", metavar="FILE",
                   help="detections file of --session, resumed if it exists (default: detections.json beside the "
                        "bundle written: --out's folder or the bundle's; with --no-write a temporary file that "
                        "is not kept; never into the session folder)")
    p.add_argument("--observations", help="JSON {observations: {camera: {frame: {ids, pixels}}}, target?}")
    p.add_argument("--profile", help="thresholds profile (.json or .toml); default: the built-in profile")
    p.add_argument("--cameras", nargs=2, metavar=("A", "B"), help="the stereo pair to check (default: first two)")
    p.add_argument("--kfold", type=number_in(int, 2, 100), default=None, metavar="K",
                   help="also run K-fold cross-validation (recalibrates the rig and housings K times)")
    p.add_argument("--no-write", action="store_true", help="report only; leave the bundle unchanged")
    p.add_argument("--out", help="write the validated bundle here instead of in place")
    p.add_argument("--report", metavar="HTML",
                   help="write the HTML report here (default: report.html beside the bundle written)")


_OBS_SHAPE = "{\"observations\": {\"cam0\": {\"0\": {\"ids\": [...], \"pixels\": [[u, v], ...]}}}}"


def _observations_file(path):
    """-> (observations {camera: {frame: (ids, pixels)}}, target spec or None, warnings). Corners with a
    non-finite pixel are dropped, each named in a warning; anything else malformed is an InputError naming
    the field."""
    import json

    import numpy as np

    from bubblebox_core.errors import InputError

    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    except OSError as e:
        raise InputError(f"{path}: cannot read observations ({e.strerror})") from None
    except (UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: not valid JSON ({e}); expected {_OBS_SHAPE}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply; expected {_OBS_SHAPE}") from None
    if not isinstance(d, dict) or not isinstance(d.get("observations"), dict):
        raise InputError(f"{path}: field 'observations' must be an object of cameras; expected {_OBS_SHAPE}")
    spec = d.get("target")
    if spec is not None and not isinstance(spec, str):
        raise InputError(f"{path}: field 'target' must be a board spec string (e.g. checkerboard:9x6:0.025), "
                         f"got {type(spec).__name__}")
    obs, warnings = {}, []
    for cam, frames in d["observations"].items():
        if not isinstance(frames, dict):
            raise InputError(f"{path}: observations.{cam} must be an object {{frame: {{ids, pixels}}}}, got "
                             f"{type(frames).__name__}")
        obs[cam] = {}
        for fr, v in frames.items():
            where = f"{path}: observations.{cam}.{fr}"
            try:
                frame = int(fr)
            except ValueError:
                raise InputError(f"{where}: the frame key must be an integer, got {fr!r}") from None
            if not isinstance(v, dict) or "ids" not in v or "pixels" not in v:
                raise InputError(f"{where}: must be an object with 'ids' and 'pixels'")
            try:
                ids = np.asarray(v["ids"], dtype=float).reshape(-1)
                px = np.asarray(v["pixels"], dtype=float)
            except (TypeError, ValueError, OverflowError):
                raise InputError(f"{where}: 'ids' must be a list of integers and 'pixels' [[u, v], ...]") from None
            if ids.size and (not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)) or ids.min() < 0):
                raise InputError(f"{where}: 'ids' must be non-negative integers (corner ids), got {v['ids']!r}")
            if px.size == 0:
                px = px.reshape(0, 2)
            if px.ndim != 2 or px.shape[1] != 2:
                raise InputError(f"{where}: 'pixels' must be [[u, v], ...], got shape {list(px.shape)}")
            if len(px) != ids.size:
                raise InputError(f"{where}: {ids.size} ids but {len(px)} pixels; give one [u, v] per id")
            ids = ids.astype(np.int64)
            if len(np.unique(ids)) != ids.size:
                raise InputError(f"{where}: 'ids' repeats a corner id; each corner appears once per frame")
            bad = ~np.all(np.isfinite(px), axis=1)
            if bad.any():
                warnings.append(f"{where}: dropped corner id(s) {ids[bad].tolist()} with non-finite pixels")
                ids, px = ids[~bad], px[~bad]
            obs[cam][frame] = (ids, px)
    return obs, spec, warnings


def _check_ids(path, obs, board):
    from bubblebox_core.errors import InputError

    n = len(board.corner_points())
    for cam, frames in obs.items():
        for fr, (ids, _) in frames.items():
            if ids.size and ids.max() >= n:
                raise InputError(f"{path}: observations.{cam}.{fr}: corner id {int(ids.max())} does not exist on "
                                 f"{board.spec} (ids 0..{n - 1}); is --target the board that was filmed?")


def _print(args, v, f, written):
    from bubblebox_core.cli import emit

    lines = [f"{f}: {v['verdict']}", f"  {v['reason']}"]
    for c in v.get("checks", []):
        lines.append(f"  {c['status']:8s} {c['reason']}")
    for w in (v.get("session") or {}).get("warnings", []):
        lines.append(f"  warning: {w}")
    if written:
        lines.append(f"verdict written to {written}")
    from bubblebox_core.residuals import RMS_DEFINITION

    emit(args, dict(v, bundle=str(f), written=str(written) if written else None, rms_definition=RMS_DEFINITION),
         "\n".join(lines))


def write_html_report(path, v, doc, f, written, args):
    """`report.html` of a validation: every gate with its value, thresholds and status, inputs, next steps."""
    import sys

    from bubblebox_core.html_report import file_input, write_report

    figures = [{"name": c.get("name"), "camera": c.get("camera", ""), "value": c.get("value"),
                "unit": c.get("unit", ""), "threshold": c.get("thresholds"), "status": c.get("status"),
                "reason": c.get("reason", "")} for c in v.get("checks", [])]
    steps = {"PASS": ["deploy it: `bubblebox-cal deploy BUNDLE --to user@box:/path`"],
             "WARN": ["read the WARN checks; deploy only if the reason is understood, or recalibrate"],
             "FAIL": ["do not deploy: recalibrate (the failing checks say what is wrong), then validate again"]}
    inputs = [file_input(f, "bundle")]
    if args.session:
        inputs.append(file_input(args.session, "session"))
    if args.observations:
        inputs.append(file_input(args.observations, "observations"))
    prov = {"bundle_id": doc["bundle_id"], "bundle sha256 (before)": doc["checksum"]["sha256"],
            "bundle written": str(written) if written else "no (--no-write)", "profile": (v.get("profile") or {}).get("name") if isinstance(v.get("profile"), dict) else None}
    return write_report(path, title=f"validation of {doc['bundle_id']}", command=" ".join(sys.argv),
                        verdict=v["verdict"], summary=v.get("reason", ""), figures=figures, inputs=inputs,
                        next_steps=steps.get(v["verdict"], ["validate against a session"]), provenance=prov)


def run(args) -> int:
    import hashlib
    from pathlib import Path

    from bubblebox_cal.bundle.format import read_bundle, rig_of, with_validation, write_bundle
    from bubblebox_core.errors import InputError

    doc, f = read_bundle(args.bundle)
    if not (args.session or args.observations):
        v = doc["validation"]
        _print(args, v, f, None)
        return 0 if v["verdict"] == "PASS" else 1
    if not args.no_write and not args.out and (f.parent / "deployed.json").exists():
        raise InputError(f"{f} is a deployed copy on a box (next to deployed.json); it is never rewritten in "
                         "place — use --no-write to check it, or --out NEW_BUNDLE and deploy that")
    from bubblebox_cal.bundle.validation import load_profile, validate_observations
    from bubblebox_cal.calibration.targets import load_target

    profile = load_profile(args.profile)
    if args.kfold is not None:
        if args.kfold < 2:
            raise InputError(f"--kfold {args.kfold}: give at least 2 folds")
        profile["kfold_folds"] = args.kfold
    session_info, warnings = {}, []
    if args.observations:
        obs, spec, warnings = _observations_file(args.observations)
        spec = args.target or spec
        session_info = {"observations": args.observations,
                        "sha256": hashlib.sha256(open(args.observations, "rb").read()).hexdigest()}
    else:
        spec = args.target
    if not spec:
        raise InputError("give --target SPEC (the board in the session, e.g. checkerboard:9x6:0.025)")
    board = load_target(spec)
    if args.observations:
        _check_ids(args.observations, obs, board)
    if args.session:
        import tempfile

        from bubblebox_cal.calibration.board_detection import detect_session, problem_lines
        from bubblebox_cal.cli.options import detection_kwargs

        with tempfile.TemporaryDirectory(prefix="bubblebox-validate-") as tmp:
            if args.detections:
                det_path = Path(args.detections)
            elif args.out:
                det_path = (Path(args.out).parent if Path(args.out).suffix.lower() == ".json" else
                            Path(args.out)) / "detections.json"
            elif args.no_write:
                det_path = Path(tmp) / "detections.json"  # a check that writes nothing: not kept
            else:
                det_path = f.parent / "detections.json"
            det = detect_session(args.session, board, progress=True, out=det_path, **detection_kwargs(args))
        if not args.detections and not args.out and args.no_write:
            det.path = None
        obs = {c: det.observations(c) for c in det.camera_names}
        session_info = {"session": str(args.session), "detections": str(det.path) if det.path else None,
                        "counts": det.counts(), "unusable_images": det.unusable_images(),
                        "missing_files": det.missing}
        warnings += [f"skipped {b['camera']} frame {b['frame']} ({b['file']}): {b['reason']}"
                     for b in det.unusable_images()]
        warnings += [f"skipped {p}" for p in problem_lines(det, skip_unusable=True)]
        warnings += [f"missing: {m}" for m in det.missing]
    rig = rig_of(doc, str(f))
    try:
        v = validate_observations(rig, obs, board, profile, tuple(args.cameras) if args.cameras else None)
    except InputError as e:
        raise InputError(f"{f}: {e}") from None
    v["session"] = session_info
    if warnings:
        v["session"]["warnings"] = warnings
    written = None
    if not args.no_write:
        new = with_validation(doc, v)
        if args.session:
            from bubblebox_cal.bundle.format import seal
            from bubblebox_cal.bundle.provenance import session_fingerprint

            new["provenance"]["inputs"].append(dict(session_fingerprint(args.session), kind="validation-session"))
            new = seal(new)
        written = write_bundle(new, args.out or f)
    report = args.report or (Path(written).parent / "report.html" if written else None)
    if report:
        v["report"] = str(write_html_report(report, v, doc, f, written, args))
    _print(args, v, f, written)
    return 0 if v["verdict"] == "PASS" else 1

