"""`bubblebox-cal reconstruct-batch`: every sequence of a cruise with one bundle, on a Dask cluster."""
from __future__ import annotations

from bubblebox_core.arg_types import number_in

HELP = "reconstruct every sequence of a cruise folder with one bundle on a Dask cluster (resumable)"
DESCRIPTION = """CRUISE_DIR holds one session folder per sequence (dive). Each sequence is cut into segments of
--segment-frames frames; the segments run as tasks on Dask distributed: an embedded LocalCluster of --workers
processes by default, or the running scheduler at --scheduler (its workers must see CRUISE_DIR and DIR under the same
path and have bubblebox installed). Each finished segment is stored in DIR/.segments/ by its worker and is never
recomputed (rerun the same command after an interruption); a segment lost with its worker reruns elsewhere.
Tracking then runs once over each sequence's merged observations, so the results are exactly those of
`bubblebox-cal reconstruct` on that sequence: DIR/<sequence>/ receives the same files (bubbles.csv, bubbles.json,
summary.json, plots, report.html), and DIR/cruise-summary.json the per-dive table and the cruise totals, with
cruise-dives.png and DIR/report.html (docs/reconstruction.md, "A cruise on a cluster").

Exit codes: 0 all sequences clean, 1 a sequence raised a data flag, 2 bad input.

examples:
  bubblebox-cal reconstruct-batch cruise/ --bundle bundle.json --out cruise-results
  bubblebox-cal reconstruct-batch cruise/ --bundle bundle.json --out r --scheduler tcp://head-node:8786
"""


def add_arguments(p):
    from bubblebox_cal.cli.reconstruct import add_reconstruction_options

    p.add_argument("cruise_dir", metavar="CRUISE_DIR", help="folder holding one session folder per sequence")
    p.add_argument("--bundle", required=True, help="calibration bundle (.json or a folder holding bundle.json)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one sub-folder per sequence)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="address of a running Dask scheduler; default: an embedded LocalCluster")
    p.add_argument("--workers", type=number_in(int, 1, 4096), default=None,
                   help="processes of the embedded LocalCluster (default: the cores this process may use; ignored with --scheduler)")
    p.add_argument("--segment-frames", type=number_in(int, 1, 10_000_000), default=600,
                   help="frames per task (default 600: 5 s at 120 Hz, ~1 min of CPU at 20 bubbles in view)")
    add_reconstruction_options(p)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import dataclasses
    import sys
    from pathlib import Path

    from bubblebox_cal.cli.reconstruct import bundle_and_options, summary_line, write_result
    from bubblebox_cal.reconstruction import batch, cluster, cruise, uncertainty, vertical
    from bubblebox_cal.reconstruction.outputs import merged_summary
    from bubblebox_cal.reconstruction.pipeline import with_world_fields
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError, require_dask_distributed

    args.workers_embedded, args.workers = args.workers, 1
    rig, unvalidated, options = bundle_and_options(args)
    options = dataclasses.replace(options, workers=1)
    if args.scheduler is None or args.scheduler:
        require_dask_distributed("reconstruct-batch")    # before any work
    if args.scheduler is not None and "://" not in args.scheduler:
        raise InputError(f"--scheduler {args.scheduler!r}: give the scheduler's address, e.g. tcp://host:8786")
    world = vertical.world_frame(rig)   # refuses a bundle without a world frame before any work
    rig_world = rig.in_world(world["world_from_rig"])
    # the error bars' calibration share, in the world frame, as `reconstruct` (reconstruct_bundle) makes it
    calibration = (uncertainty.CalibrationCovariance.from_bundle(rig, world["world_from_rig"], options.cams)
                   if options.error_bars and not options.mono else None)
    out = Path(args.out)
    if out.resolve() == Path(args.cruise_dir).resolve() or Path(args.cruise_dir).resolve() in out.resolve().parents:
        raise InputError(f"--out {out}: inside CRUISE_DIR; give an output folder outside the cruise's data")
    seqs, skipped = batch.find_sequences(args.cruise_dir)
    for d, why in skipped:
        print(f"skipped {d}: {why}", file=sys.stderr)
    ident = batch.rig_identity(rig.info.sha256, world["world_from_rig"], options.cams)
    jobs = [batch.plan_sequence(d, rig_world, ident, options, args.segment_frames) for d in seqs]
    out.mkdir(parents=True, exist_ok=True)
    store = batch.SegmentStore(out)
    total = sum(j.frames for j in jobs)
    bar = None
    if not args.no_progress and not args.json:
        from bubblebox_core.progress import progress_bar
        bar = progress_bar(total, "reconstructing", "frame")

    done = {}

    def sequence_done(job, result):
        result = with_world_fields(result, world)
        data_flags = write_result(result, rig, unvalidated, out / job.name, plots=not args.no_plots)
        s = merged_summary(result)
        done[job.name] = (s, data_flags)
        if bar is not None:
            bar.set_postfix_str(f"{len(done)}/{len(jobs)} sequences written")
        elif not args.json:
            print(summary_line(out / job.name, s))

    try:
        st = cluster.run_segments(jobs, store, rig_world, scheduler=args.scheduler, n_workers=args.workers_embedded,
                                  progress=(lambda n: bar.update(n)) if bar else None, sequence_done=sequence_done,
                                  calibration=calibration)
    finally:
        if bar:
            bar.close()
    if bar is not None:
        for j in jobs:
            print(summary_line(out / j.name, done[j.name][0]))
    bundle = {"path": str(rig.info.path), "bundle_id": rig.info.bundle_id, "verdict": rig.verdict,
              "sha256": rig.info.sha256}
    stats = dataclasses.asdict(st)
    stats["segment_frames"] = args.segment_frames
    rows = [cruise.dive_row(j.name, done[j.name][0], j.name) for j in jobs]
    doc = cruise.cruise_document(rows, bundle=bundle, batch=stats, skipped=skipped)
    cruise.write_cruise(out, doc, plots=not args.no_plots)
    flagged = [j.name for j in jobs if done[j.name][1]]
    t = doc["totals"]
    emit(args, doc, f"{out}: {t['sequences']} sequences, {t['frames']} frames, {t['count']} bubbles, cruise flux "
                    f"{t['flux_ml_min'] or 0:.3f} mL/min; segments: {st.segments_computed} computed, "
                    f"{st.segments_reused} reused of {st.segments_total}"
                    + (f"\n  FLAGGED: {', '.join(flagged)}" if flagged else ""))
    return 1 if flagged else 0
