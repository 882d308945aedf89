"""`bubblebox-cal reconstruct`: 3D bubbles, rise speeds and flux from a stereo sequence and a bundle."""
from __future__ import annotations

import sys

from bubblebox_core.arg_types import finite_float, nonneg_float, number_in, positive_float

HELP = "reconstruct 3D bubbles, rise speeds and gas flux from a stereo sequence with a calibration bundle"
DESCRIPTION = """SEQUENCE is a session folder or two folders LEFT_DIR RIGHT_DIR of frames matched by file
name (give --fps when frames carry no timestamps). DIR receives bubbles.csv, bubbles.json and summary.json
(docs/reconstruction.md). A bundle not validated is refused unless --allow-unvalidated.

--cameras picks the pair (any two cameras of the bundle) or one camera for monocular mode (fixed
pixel-to-mm ratio at --mono-distance-m, default the corridor centre). Everything vertical (rise speeds, the
flux plane, the size prior, the tracking gates) is in the bundle's world frame (+z up); a bundle without one is
refused unless --up auto (the vertical from the bubbles' mean rise direction, flagged). flux_m3_s counts the
bubbles crossing the plane z = --flux-plane-z-m (world frame) upwards, per second.

examples:
  bubblebox-cal reconstruct bundle.json seq --out result
  bubblebox-cal reconstruct bundle.json seq --cameras cam0,cam2 --out small-baseline
  bubblebox-cal reconstruct bundle.json seq --cameras cam0 --out mono
"""


def add_arguments(p):
    p.add_argument("bundle", help="calibration bundle (.json or a folder holding bundle.json)")
    p.add_argument("sequence", nargs="+", help="session folder, or LEFT_DIR RIGHT_DIR")
    p.add_argument("--out", required=True, help="output folder")
    add_reconstruction_options(p)
    p.add_argument("--workers", type=number_in(int, 1, 512), default=1,
                   help="processes for the per-frame work (default 1; frames are independent up to tracking, "
                        "so N cores give ~N times the frames per second, docs/benchmarks.md)")
    p.add_argument("--up", choices=("auto",), default=None,
                   help="'auto': estimate the vertical from the bubbles' mean rise direction (flagged) where the "
                        "bundle has no world frame; default: the bundle's world frame (refused without one)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_reconstruction_options(p):
    """The options of the pipeline itself (shared with `reconstruct-batch`)."""
    p.add_argument("--fps", type=positive_float, default=None, help="frame rate (Hz) where frames carry no timestamps")
    p.add_argument("--allow-unvalidated", action="store_true",
                   help="accept a NOT_VALIDATED bundle (results are flagged as such)")
    p.add_argument("--cameras", default=None, metavar="A,B|A",
                   help="cameras to use: two names for stereo (any pair of the bundle, e.g. cam0,cam2 for the "
                        "small baseline), one name for monocular mode; default the bundle's first two")
    p.add_argument("--mono-distance-m", type=positive_float, default=None,
                   help="monocular mode: assumed camera-to-bubble distance along the optical axis (m); default "
                        "the camera's distance to the corridor centre")
    p.add_argument("--flux-plane-z-m", type=finite_float, default=0.0,
                   help="height (world frame, m) of the horizontal plane whose crossings give the flux (default 0, "
                        "the corridor centre)")
    p.add_argument("--roi", default="none", metavar="auto|none|X,Y,W,H",
                   help="region of interest per camera: 'auto' (motion heat map, paper §3.1; heat-map PNGs in "
                        "DIR), 'none' (whole image, default) or one rectangle in pixels for every camera")
    p.add_argument("--deblur", choices=("off", "auto", "on"), default="off",
                   help="hybrid deblurring (paper §3.2): PSF estimated blind once, then Wiener deconvolution of "
                        "every frame; 'auto' only where the PSF shows blur (default off)")
    p.add_argument("--shape", choices=("cone", "moments"), default="cone",
                   help="3D size: 'cone' (default: the vertical spheroid tangent to the rays of both contours, the "
                        "intersection of the two viewing cones, sub-pixel edges) or 'moments' (second moments of "
                        "the back-projected silhouettes, ~15 %% faster per sequence)")
    p.add_argument("--no-error-bars", action="store_true",
                   help="skip the per-bubble standard deviations (the *_std columns; docs/reconstruction-outputs.md)")
    p.add_argument("--edge-sigma-px", type=nonneg_float, default=0.0, metavar="PX",
                   help="an extra edge-location uncertainty of the silhouettes (px, persistent over a track) in the "
                        "size error bars, from your own validation (default 0: the size sigma comes from each "
                        "track's data; the cone fit's size bias is not in it, docs/reconstruction-outputs.md)")
    p.add_argument("--backlight-deg",
                   type=number_in(float, 0.0, 89.0, low_open=True, what="--backlight-deg"), default=None, metavar="DEG",
                   help="angular radius of the back-light seen from the bubbles (deg; a diffuser of radius r at "
                        "distance D: atan(r/D)): sizes are corrected for the bright grazing-reflection halo it "
                        "puts on the bubbles' outline (x 1/cos(DEG/2); docs/reconstruction.md). Default: none")


def run(args) -> int:
    from bubblebox_cal.reconstruction import vertical
    from bubblebox_cal.reconstruction.outputs import merged_summary
    from bubblebox_cal.reconstruction.pipeline import reconstruct_bundle
    from bubblebox_core.cli import emit
    from bubblebox_core.session import open_session

    rig, unvalidated, options = bundle_and_options(args)
    if args.up is None:
        vertical.world_frame(rig)   # refuses a bundle without a world frame before any work
    session = open_session(args.sequence)
    n = len(session.synchronized_frames(list(options.cams)))
    bar = None
    if not args.no_progress and not args.json:
        from bubblebox_core.progress import progress_bar
        bar = progress_bar(n, "reconstructing", "frame")
    try:
        result = reconstruct_bundle(rig, session, options, up=args.up or "bundle",
                                    progress=(lambda i: bar.update(1)) if bar else None)
    finally:
        if bar:
            bar.close()
    data_flags = write_result(result, rig, unvalidated, args.out, plots=not args.no_plots)
    s = merged_summary(result)
    emit(args, s, summary_line(args.out, s))
    return 1 if data_flags else 0


def summary_line(out, s) -> str:
    """The one-paragraph text a reconstruction prints (counts, volumes, rise, flux, flags and notes)."""
    flags = "".join(f"\n  FLAG: {f}" for f in s["flags"]) + "".join(f"\n  NOTE: {f}" for f in s.get("notes", []))
    mv = s["mean_volume_m3"]
    return (f"{out}: {s['count']} bubbles ({s['count_stereo']} stereo, {s['count_monocular']} "
            f"monocular), total {s['total_volume_m3'] * 1e6:.4f} mL, mean "
            f"{(mv or 0) * 1e9:.2f} uL, mean rise {s['mean_rise_speed_m_s'] or float('nan'):.3f} m/s, "
            f"flux {s['flux_ml_min']:.3f}{_flux_std(s)} mL/min{flags}")


def _flux_std(s) -> str:
    """' +- X' (1 sigma, mL/min) of the flux where the error bars were computed, ' +- ? (...)' where not."""
    if "flux_m3_s_std" not in s:
        return ""
    v = s["flux_m3_s_std"]
    if v is None or v != v:   # NaN
        return " +- ? (calibration share missing)" if not s["error_bars"]["calibration_available"] else " +- ?"
    return f" +- {v * 6e7:.3f}"


def write_result(result, rig, unvalidated: bool, out, *, plots: bool = True) -> list:
    """The result's folder (`outputs.write_outputs`) with the bundle's identity in summary.json; returns the
    data flags (those raised by the data, not the unvalidated bundle's)."""
    from bubblebox_cal.reconstruction.outputs import write_outputs

    s = result["summary"]
    s["bundle"] = {"path": str(rig.info.path), "bundle_id": rig.info.bundle_id, "verdict": rig.verdict,
                   "sha256": rig.info.sha256}
    s["unvalidated_bundle"] = unvalidated
    data_flags = list(s["flags"])
    if unvalidated:
        s["flags"].append("bundle NOT_VALIDATED: reconstructed with --allow-unvalidated")
    write_outputs(result, out, plots=plots)
    if result.get("preprocessor") is not None and plots:
        result["preprocessor"].save_pngs(out)
    return data_flags


def bundle_and_options(args):
    """(bundle rig, unvalidated, ReconstructionOptions) from the arguments `add_arguments` defines (and
    `reconstruct-batch` shares); bad values raise InputError naming the option and the fix."""
    from bubblebox_cal.bundle.errors import BundleNotValidatedError
    from bubblebox_cal.bundle.format import read_bundle
    from bubblebox_cal.bundle.loader import load_bundle
    from bubblebox_cal.reconstruction.pipeline import ReconstructionOptions
    from bubblebox_core.errors import InputError

    if args.fps is not None and args.fps <= 0:
        raise InputError(f"--fps {args.fps}: give a positive frame rate in Hz")
    try:
        rig = load_bundle(args.bundle, allow_unvalidated=args.allow_unvalidated)
    except BundleNotValidatedError:
        doc, f = read_bundle(args.bundle)
        v = doc["validation"]
        if v["verdict"] == "FAIL":
            raise InputError(f"{f}: bundle {doc['bundle_id']} FAILED validation ({v['reason']}); it is never used "
                             "for reconstruction (--allow-unvalidated does not apply). Recalibrate, or validate "
                             "it again against a better session") from None
        raise InputError(f"{f}: bundle {doc['bundle_id']} is NOT_VALIDATED ({v['reason']}); validate it with "
                         "`bubblebox-cal validate BUNDLE --session SESSION --target SPEC`, or pass "
                         "--allow-unvalidated to reconstruct anyway (results flagged)") from None
    unvalidated = rig.verdict == "NOT_VALIDATED"
    if unvalidated:
        print(f"WARNING: bundle {rig.info.bundle_id} is NOT VALIDATED; results are flagged as unvalidated",
              file=sys.stderr)
    cams = tuple(c.strip() for c in args.cameras.split(",")) if args.cameras else tuple(rig.names[:2])
    if not 1 <= len(cams) <= 2 or len(set(cams)) != len(cams) or not all(cams):
        raise InputError(f"--cameras {args.cameras!r}: give two different camera names (stereo) or one (mono)")
    bad = [c for c in cams if c not in rig.names]
    if bad:
        raise InputError(f"--cameras: {', '.join(bad)} not in the bundle (its cameras: {', '.join(rig.names)})")
    if args.mono_distance_m is not None and (len(cams) != 1 or not args.mono_distance_m > 0):
        raise InputError("--mono-distance-m: give a positive distance (m), with one camera in --cameras")
    roi = {"none": None, "auto": "auto"}.get(args.roi)
    if args.roi not in ("none", "auto"):
        try:
            x, y, w, h = (int(v) for v in args.roi.split(","))
            assert x >= 0 and y >= 0 and w > 0 and h > 0
        except (ValueError, AssertionError):
            raise InputError(f"--roi {args.roi!r}: give auto, none or X,Y,W,H in pixels (W, H > 0)") from None
        roi = {c: (x, y, w, h) for c in cams}
    deblur = {"off": False, "auto": "auto", "on": True}[args.deblur]
    if args.workers < 1:
        raise InputError(f"--workers {args.workers}: give a number of processes >= 1")
    options = ReconstructionOptions(cams=cams, fps=args.fps, mono_distance_m=args.mono_distance_m,
                                    flux_plane_z_m=args.flux_plane_z_m, roi=roi, deblur=deblur,
                                    shape_method=args.shape, workers=args.workers,
                                    error_bars=not getattr(args, "no_error_bars", False),
                                    edge_sigma_px=getattr(args, "edge_sigma_px", 0.0),
                                    backlight_half_angle_deg=getattr(args, "backlight_deg", None))
    return rig, unvalidated, options
