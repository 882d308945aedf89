"""`bubblebox-cal validate BUNDLE [--session SESSION --target SPEC]`: the validation gates and the verdict."""
from __future__ import annotations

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
    p.add_argument("--observations", help="JSON {observations: {camera: {frame: {ids, pixels}}}, target?}")
    p.add_argument("--profile", help="thresholds profile (.json or .toml); default: the built-in profile")
    p.add_argument("--cameras", nargs=2, metavar=("A", "B"), help="the stereo pair to check (default: first two)")
    p.add_argument("--kfold", type=int, default=None, metavar="K",
                   help="also run K-fold cross-validation (recalibrates the rig and housings K times)")
    p.add_argument("--no-write", action="store_true", help="report only; leave the bundle unchanged")
    p.add_argument("--out", help="write the validated bundle here instead of in place")
    p.add_argument("--report", metavar="HTML",
                   help="write the HTML report here (default: report.html beside the bundle written)")


def _observations_file(path):
    import json

    import numpy as np

    from bubblebox_core.errors import InputError

    try:
        d = json.loads(open(path, encoding="utf-8").read())
        obs = {cam: {int(fr): (np.asarray(v["ids"], int), np.asarray(v["pixels"], float).reshape(-1, 2))
                     for fr, v in frames.items()} for cam, frames in d["observations"].items()}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{path}: cannot read observations ({e}); expected "
                         "{\"observations\": {\"cam0\": {\"0\": {\"ids\": [...], \"pixels\": [[u, v], ...]}}}}")
    return obs, d.get("target")


def _print(args, v, f, written):
    from bubblebox_core.cli import emit

    lines = [f"{f}: {v['verdict']}", f"  {v['reason']}"]
    for c in v.get("checks", []):
        lines.append(f"  {c['status']:8s} {c['reason']}")
    if written:
        lines.append(f"verdict written to {written}")
    emit(args, dict(v, bundle=str(f), written=str(written) if written else None), "\n".join(lines))


def _html_report(path, v, doc, f, written, args):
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
    session_info = {}
    if args.observations:
        obs, spec = _observations_file(args.observations)
        spec = args.target or spec
        session_info = {"observations": args.observations,
                        "sha256": hashlib.sha256(open(args.observations, "rb").read()).hexdigest()}
    else:
        spec = args.target
    if not spec:
        raise InputError("give --target SPEC (the board in the session, e.g. checkerboard:9x6:0.025)")
    board = load_target(spec)
    if args.session:
        from bubblebox_cal.calibration.board_detection import detect_session

        det = detect_session(args.session, board, progress=True)
        obs = {c: det.observations(c) for c in det.camera_names}
        session_info = {"session": str(args.session), "detections": str(det.path) if det.path else None,
                        "counts": det.counts()}
    rig = rig_of(doc, str(f))
    try:
        v = validate_observations(rig, obs, board, profile, tuple(args.cameras) if args.cameras else None)
    except InputError as e:
        raise InputError(f"{f}: {e}") from None
    v["session"] = session_info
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
        v["report"] = str(_html_report(report, v, doc, f, written, args))
    _print(args, v, f, written)
    return 0 if v["verdict"] == "PASS" else 1

