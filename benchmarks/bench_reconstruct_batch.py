"""`reconstruct-batch` on Dask distributed, this machine: frame-stage throughput of an embedded LocalCluster of 1
and 2 worker processes against the one-process pipeline on the same sequence (wall clock and CPU clock: the
workers' CPU read from each worker process), Dask's own cost per task (no-op tasks through the scheduler), the
client's serial part (tracking the merged observations, storing segments), and the figures the N-node estimate in
docs/benchmarks.md is computed from.

    .venv/bin/python benchmarks/bench_reconstruct_batch.py --bubbles 20 --frames 48 --segment-frames 8
"""
import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bubblebox_cal.bundle import world
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bubblebox_cal.bundle.loader import load_bundle
from bubblebox_cal.reconstruction import batch, cluster, pipeline, vertical
from bubblebox_cal.reconstruction.options import ReconstructionOptions
from bubblebox_cal.simulation.bubbles import random_bubbles, simulate_sequence
from bubblebox_cal.simulation.rig_file import load_rig
from bubblebox_core.session import open_session


def _cpu():
    import psutil

    t = psutil.Process().cpu_times()
    return t.user + t.system


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bubbles", type=int, default=20)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--segment-frames", type=int, default=8)
    ap.add_argument("--noop-tasks", type=int, default=400)
    ap.add_argument("--seed", type=int, default=4)
    a = ap.parse_args()
    from distributed import Client, LocalCluster

    vr = load_rig("bubblebox-flatport")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        seq = d / "cruise" / "dive"
        simulate_sequence(vr.rig("water"), seq, random_bubbles(a.bubbles, seed=a.seed, frames=a.frames),
                          frames=a.frames)
        doc = make_bundle(vr.rig("water"), water=vr.water_index, method="bench: true rig", operator="bench",
                          world=world.section(np.eye(4), "nominal-rig-file"))
        doc = with_validation(doc, {"verdict": "PASS", "reason": "bench", "checks": [],
                                    "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "bench"}})
        rig = load_bundle(write_bundle(doc, d / "bundle.json"))
        opt = ReconstructionOptions()
        print(f"{a.frames} stereo pairs 1024x1024, {a.bubbles} bubbles, segments of {a.segment_frames} frames, "
              f"{len(os.sched_getaffinity(0))} cores, load average {os.getloadavg()[0]:.1f}")

        w0, c0 = time.perf_counter(), time.process_time()
        ref = pipeline.reconstruct_bundle(rig, open_session(seq), opt)
        w1, c1 = time.perf_counter() - w0, time.process_time() - c0
        print(f"one process (reconstruct): {w1:.2f} s wall, {c1:.2f} s CPU -> {a.frames / w1:.2f} pairs/s wall, "
              f"{a.frames / c1:.2f} pairs/s CPU")
        plan_w = rig.in_world(vertical.world_frame(rig)["world_from_rig"])
        ident = batch.rig_identity(rig.info.sha256, rig.world_from_rig, opt.cams)

        for n in (1, 2):
            t0 = time.perf_counter()
            lc = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                              silence_logs=40)
            client = Client(lc)
            client.run(lambda: __import__("bubblebox_cal.reconstruction.batch"))
            start = time.perf_counter() - t0
            job = batch.plan_sequence(seq, plan_w, ident, opt, a.segment_frames)
            store = batch.SegmentStore(d / f"out{n}")
            cpu0 = sum(client.run(_cpu).values())
            cc0 = time.process_time()
            t0 = time.perf_counter()
            st = cluster.run_segments([job], store, plan_w, client=client)
            wall = time.perf_counter() - t0
            cpu = sum(client.run(_cpu).values()) - cpu0
            client_cpu = time.process_time() - cc0
            t0, cc0 = time.perf_counter(), time.process_time()
            res = batch.merge(job, store, plan_w)   # here: the tracking task's cost, measured in this process
            link_w, link_c = time.perf_counter() - t0, time.process_time() - cc0
            same = [r["path_m"] for r in res["rows"]] == [r["path_m"] for r in ref["rows"]]
            print(f"LocalCluster {n} worker(s): start {start:.1f} s; segments + tracking task {wall:.2f} s wall "
                  f"({st.segments_computed} segments) -> {a.frames / wall:.2f} pairs/s wall; workers' CPU "
                  f"{cpu:.2f} s ({a.frames / cpu:.2f} pairs/s CPU), client CPU {client_cpu:.2f} s; merge + "
                  f"tracking {link_w:.3f} s wall / {link_c:.3f} s CPU ({1e3 * link_c / a.frames:.2f} ms CPU per "
                  f"frame); rows identical to one process: {same}")
            if n == 1:
                # Dask's own cost per task: no-op tasks through the scheduler to the one worker
                t0 = time.perf_counter()
                futs = [client.submit(len, [k], pure=False) for k in range(a.noop_tasks)]
                client.gather(futs)
                bulk = (time.perf_counter() - t0) / a.noop_tasks
                t0 = time.perf_counter()
                for k in range(50):
                    client.submit(len, [k], pure=False).result()
                rt = (time.perf_counter() - t0) / 50
                seg_over = wall - cpu   # frame-stage wall not spent computing on the worker
                print(f"scheduler: {1e3 * bulk:.2f} ms per no-op task submitted in bulk, {1e3 * rt:.2f} ms per "
                      f"task round trip (submit, run, result); segment wall - worker CPU = {seg_over:.2f} s over "
                      f"{st.segments_computed} segments = {1e3 * seg_over / st.segments_computed:.0f} ms per segment "
                      "(transfer of results, storing, waiting on the shared CPU)")
            client.close()
            lc.close()


if __name__ == "__main__":
    main()
