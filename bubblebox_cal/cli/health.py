"""`bubblebox-cal health BUNDLE SEQUENCE`: is the bundle still right? Checked on bubble footage alone."""
from __future__ import annotations

from bubblebox_core.arg_types import positive_float

HELP = "field health check of a bundle from bubble footage (epipolar consistency, matching, vertical, scale)"
DESCRIPTION = """SEQUENCE is a session folder or LEFT_DIR RIGHT_DIR (give --fps when frames carry no timestamps),
as for `reconstruct`. The bubbles' matched centres are checked through the bundle's refractive model: distance
of the second view's centres from the first view's epipolar curves (px) and between the two centre rays (mm),
the fraction of detections matched, the bubbles' mean rise direction against the bundle's vertical, and rise
speeds and sizes within physical bounds. Needs at least 100 matched stereo observations.
Exit 0 PASS, 1 WARN or FAIL, 2 bad input. Thresholds: docs/reconstruction.md ("Field health check")."""


def add_arguments(p):
    p.add_argument("bundle", help="calibration bundle (.json or a folder holding bundle.json)")
    p.add_argument("sequence", nargs="+", help="session folder, or LEFT_DIR RIGHT_DIR")
    p.add_argument("--fps", type=positive_float, default=None, help="frame rate (Hz) where frames carry no timestamps")
    p.add_argument("--cameras", default=None, metavar="A,B", help="the pair to check (default the first two)")
    p.add_argument("--out", default=None, metavar="DIR", help="write health.json and report.html into DIR")


def run(args) -> int:
    from bubblebox_cal.bundle.loader import load_bundle
    from bubblebox_cal.reconstruction import health
    from bubblebox_cal.reconstruction.options import ReconstructionOptions
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError
    from bubblebox_core.session import open_session

    if args.fps is not None and not args.fps > 0:
        raise InputError(f"--fps {args.fps}: give a positive frame rate in Hz")
    rig = load_bundle(args.bundle, allow_unvalidated=True, allow_failed=True)
    cams = tuple(c.strip() for c in args.cameras.split(",")) if args.cameras else tuple(rig.names[:2])
    if len(cams) != 2 or len(set(cams)) != 2 or any(c not in rig.names for c in cams):
        raise InputError(f"--cameras {args.cameras!r}: give two different cameras of the bundle "
                         f"({', '.join(rig.names)})")
    session = open_session(args.sequence)
    rep = health.check(rig, session, ReconstructionOptions(cams=cams, fps=args.fps))
    d = rep.to_dict()
    lines = [f"health of {rig.info.path} on {session.root}: {rep.verdict}"]
    for c in rep.checks:
        v = c["value"]
        lines.append(f"  {c['status']:<8} {c['name']} = {'n/a' if v is None else f'{v:.4g}'}")
    lines.append(f"  {d['n_bubbles']} bubbles, {d['matched_observations']} matched observations; vertical: "
                 f"{d['up_source']}")
    if args.out:
        d["report"] = str(write_html_report(rep, rig, session, args.out))
        lines.append(f"  report: {d['report']}")
    emit(args, d, "\n".join(lines))
    return 0 if rep.verdict == "PASS" else 1


def write_html_report(rep, rig, session, out):
    """health.json and `report.html` in `out`: each check with its thresholds and status, the bundle, next steps."""
    import sys
    from pathlib import Path

    from bubblebox_cal.reconstruction.health import THRESHOLDS
    from bubblebox_cal.reconstruction.outputs import to_jsonable
    from bubblebox_core.atomic import atomic_write_json
    from bubblebox_core.errors import InputError
    from bubblebox_core.html_report import write_report

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out {out}: cannot create the output folder ({e.strerror})") from None
    d = rep.to_dict()
    atomic_write_json(out / "health.json", to_jsonable(d))
    figures = [{"name": c["name"], "value": c["value"], "threshold": THRESHOLDS.get(c["name"]),
                "status": c["status"]} for c in rep.checks]
    figures += [{"name": "bubbles", "value": d.get("n_bubbles")},
                {"name": "matched observations", "value": d.get("matched_observations")},
                {"name": "vertical", "value": d.get("up_source")}]
    nxt = (["the bundle still fits the footage: keep using it"] if rep.verdict == "PASS" else
           ["recalibrate the rig (the port or the cameras moved), or look at the failing check's footage"])
    return write_report(out / "report.html", title=f"health of {rig.info.bundle_id}", command=" ".join(sys.argv),
                        verdict=rep.verdict, summary=f"{d.get('matched_observations')} matched observations on "
                        f"{session.root}", figures=figures, next_steps=nxt,
                        inputs=[{"kind": "bundle", "path": str(rig.info.path), "sha256": rig.info.sha256},
                                {"kind": "sequence", "path": str(session.root)}])
