"""`bubblebox-cal bundle import|export|show`: build a bundle from camera files, export it, show it."""
from __future__ import annotations

import argparse

from bubblebox_cal.cli.options import add_detector_argument
from bubblebox_core.arg_types import nonneg_int, number_in, positive_float

HELP = "calibration bundles: import from calibmar/bubblebox camera files, export to mrcal/OpenCV/calibmar, show"
DESCRIPTION = """\
  bubblebox-cal bundle import --camera cam0.yaml --camera cam1.yaml --rig RIG.json --out BUNDLE
  bubblebox-cal bundle export BUNDLE --format mrcal|opencv|calibmar --out DIR
  bubblebox-cal bundle show BUNDLE

RIG.json: {"rig_from_camera": {"cam0": 4x4, "cam1": 4x4}} (or a list in --camera order); the result.json of
`bubblebox-cal stereo` is one. Poses are matched to cameras by name (--camera NAME=FILE, default cam0, cam1,
...): a name in RIG.json that is not a camera, or a camera without a pose, is refused.
Imported bundles are NOT_VALIDATED until `bubblebox-cal validate` passes them.
BUNDLE is a .json file, or a directory that holds bundle.json."""


EXPORT_DESCRIPTION = """\
Each camera is written exactly where the format holds it (calibmar: no housing, a one-layer flat port or a
dome; OpenCV, mrcal: no housing). Otherwise the best perspective approximation over --range (the fit of
`bubblebox-cal caustic-check`) is written, with its error figures in the file header and in this output; it is
refused when it fails --threshold-px unless --approximate is given. Every file carries the bundle id, content
SHA-256, verdict and software version. calibmar: calibration.yaml (one camera) or NAME/calibration_stereo.yaml;
OpenCV: NAME.yaml and stereo.yaml (stereo_A_B.yaml per pair for more than two cameras); mrcal: NAME.cameramodel."""


def add_arguments(p):
    sub = p.add_subparsers(dest="bundle_command", metavar="ACTION", required=True)
    i = sub.add_parser("import", help="build a NOT_VALIDATED bundle from camera files and a RIG.json")
    i.add_argument("--camera", action="append", required=True, metavar="[NAME=]FILE",
                   help="calibmar calibration.yaml or *.camera.json, in rig order (repeat)")
    i.add_argument("--rig", help="RIG.json with rig_from_camera (default: calibmar stereo poses)")
    i.add_argument("--out", required=True, help="bundle to write (.json file, or a directory)")
    i.add_argument("--water-index", type=number_in(float, 1, 2), help="refractive index of the calibration water "
                   "(default: the housings' outer index)")
    i.add_argument("--operator", help="who made it (default: the login name)")
    i.add_argument("--notes", help="free text kept in the provenance")
    i.add_argument("--session", help="the calibration session: its trigger/exposure settings and fingerprint "
                   "go into the bundle")
    i.add_argument("--up", metavar="X,Y,Z", help="world frame: the up direction (against gravity) in the rig frame; "
                   "the origin is the point nearest the cameras' in-water optical axes")
    i.add_argument("--world-from-rig", metavar="FILE", help="world frame: JSON with a 4x4 world_from_rig (rigid)")
    i.add_argument("--world-board", type=nonneg_int, metavar="VIEW", help="world frame: the frame index of a reference "
                   "board view in --session (board hung plumb or laid level at the world origin)")
    i.add_argument("--world-board-mount", choices=("plumb", "level"), default="plumb",
                   help="how the reference board was mounted (default plumb: vertical, rows horizontal, top up)")
    i.add_argument("--target", help="board spec of the reference view (with --world-board)")
    i.add_argument("--detections", metavar="FILE", help="detections file of --session for --world-board, resumed if "
                   "it exists (default: detections.json beside the bundle written; never into the session folder)")
    add_detector_argument(i)
    i.add_argument("--force", action="store_true", help="overwrite an existing bundle")
    e = sub.add_parser("export", help="write mrcal .cameramodel, OpenCV FileStorage YAML or calibmar yaml",
                       description=EXPORT_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("bundle")
    e.add_argument("--format", required=True, choices=("mrcal", "opencv", "calibmar"))
    e.add_argument("--out", required=True, help="output directory")
    e.add_argument("--range", default="0.110:0.306", metavar="NEAR:FAR",
                   help="working range of a perspective approximation: camera-frame depths, m (default the "
                        "Bubble Box corridor, 0.110:0.306)")
    e.add_argument("--threshold-px", type=positive_float, default=None,
                   help="caustic-check threshold an approximation must pass, px (default 0.2)")
    e.add_argument("--approximate", action="store_true",
                   help="export perspective approximations even where they fail the threshold")
    e.add_argument("--model", default="OPENCV", choices=["PINHOLE", "RADIAL", "OPENCV", "FULL_OPENCV"],
                   help="lens model of a perspective approximation (default OPENCV)")
    e.add_argument("--target", metavar="SPEC",
                   help="calibration board (target spec) for calibmar's '# target:' line")
    s = sub.add_parser("show", help="check a bundle (schema, checksum) and print what it holds")
    s.add_argument("bundle")
    for q in (i, e, s):
        q.add_argument("--json", action="store_true", help="print a JSON document for scripts")


def run(args) -> int:
    from bubblebox_cal.bundle.format import read_bundle, rig_of, short_id, write_bundle
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError

    if args.bundle_command == "import":
        from bubblebox_cal.bundle.imports import import_bundle

        cams = []
        for c in args.camera:
            name, sep, f = c.partition("=")
            cams.append((name, f) if sep else (None, c))
        from pathlib import Path

        dest = Path(args.out) if args.out.endswith(".json") else Path(args.out) / "bundle.json"
        if dest.exists() and not args.force:
            raise InputError(f"{dest} exists; choose another --out or pass --force")
        from bubblebox_cal.cli.options import detection_kwargs

        board = None
        if args.world_board is not None:
            if not args.target:
                raise InputError("--world-board: give --target SPEC (the board of the reference view)")
            from bubblebox_cal.calibration.targets import load_target

            board = load_target(args.target)
        import shutil
        import tempfile

        with tempfile.TemporaryDirectory(prefix="bubblebox-import-") as tmp:
            # default detections file: beside the bundle, once the bundle is written (a refused import writes
            # nothing); detected in a temporary file until then, resumed from the one beside the bundle
            beside = dest.parent / "detections.json"
            det_path = Path(args.detections) if args.detections else Path(tmp) / "detections.json"
            if not args.detections and board is not None and beside.exists():
                shutil.copyfile(beside, det_path)
            doc = import_bundle(cams, args.rig, water_index=args.water_index, operator=args.operator,
                                notes=args.notes, session=args.session, up=args.up,
                                world_from_rig_file=args.world_from_rig,
                                world_board=None if board is None else (
                                    args.world_board, board, args.world_board_mount,
                                    {"out": det_path, **detection_kwargs(args)}))
            f = write_bundle(doc, args.out)
            if not args.detections and board is not None and det_path.exists():
                from bubblebox_core.atomic import atomic_write_bytes

                atomic_write_bytes(beside, det_path.read_bytes())
        emit(args, {"bundle": str(f), "bundle_id": doc["bundle_id"], "sha256": doc["checksum"]["sha256"],
                    "verdict": doc["validation"]["verdict"], "cameras": [c["name"] for c in doc["rig"]["cameras"]],
                    "world": doc["world"]},
             f"wrote {f} ({doc['bundle_id']}, sha {short_id(doc)}), verdict NOT_VALIDATED: run "
             f"`bubblebox-cal validate {f} --session SESSION --target SPEC`")
        return 0
    doc, f = read_bundle(args.bundle)
    if args.bundle_command == "export":
        import sys

        from bubblebox_cal.bundle.exports import export_bundle
        from bubblebox_cal.cli.caustic_check import parse_range

        target = None
        if args.target:
            from bubblebox_cal.calibration.targets import load_target
            from bubblebox_cal.io.calibmar import target_line

            target = target_line(load_target(args.target))
        r = export_bundle(doc, args.format, args.out, z_range=parse_range(args.range),
                          threshold_px=args.threshold_px, approximate=args.approximate, model=args.model,
                          target=target, source=str(f))
        for w in r.warnings:
            print(f"bubblebox-cal bundle export: warning: {w}", file=sys.stderr)
        p = r.provenance
        lines = [f"{f}: bundle {p['bundle_id']} (sha256 {p['sha256'][:12]}, verdict {p['verdict']})"]
        lines += ["  " + c.describe() for c in r.cameras]
        lines += [f"wrote {x}" for x in r.files]
        emit(args, {"bundle": str(f), **r.to_dict()}, "\n".join(lines))
        return 0
    rig_of(doc, str(f))  # what a loader would refuse (e.g. two cameras with one name), show refuses too
    v = doc["validation"]
    lines = [f"{f}: bundle {doc['bundle_id']} (format v{doc['version']}, sha256 {doc['checksum']['sha256']})",
             f"created {doc['created_utc']} by {doc['provenance'].get('operator')} with "
             f"{doc['provenance']['software']['name']} {doc['provenance']['software']['version']} "
             f"({doc['provenance']['method']})",
             f"water at calibration: n = {doc['water']['refractive_index']}",
             f"world frame: {doc['world']['source']}" + (
                 f", up in rig {[round(x, 4) for x in doc['world']['world_from_rig'][2][:3]]}"
                 if doc['world']['world_from_rig'] else " (reconstruct needs --up auto)"),
             f"verdict: {v['verdict']} — {v['reason']}"]
    for c in doc["rig"]["cameras"]:
        h = c.get("housing", {}).get("kind", "none")
        t = c["rig_from_camera"]
        lines.append(f"  {c['name']}: {c['lens']['model']} {c['lens']['width']}x{c['lens']['height']}, "
                     f"housing {h}, position in rig [{t[0][3]:.4f}, {t[1][3]:.4f}, {t[2][3]:.4f}] m")
    emit(args, doc, "\n".join(lines))
    return 0
