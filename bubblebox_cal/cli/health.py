"""`bubblebox-cal health BUNDLE SEQUENCE`: is the bundle still right? Checked on bubble footage alone."""
from __future__ import annotations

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
    p.add_argument("--fps", type=float, default=None, help="frame rate (Hz) where frames carry no timestamps")
    p.add_argument("--cameras", default=None, metavar="A,B", help="the pair to check (default the first two)")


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
    emit(args, d, "\n".join(lines))
    return 0 if rep.verdict == "PASS" else 1
