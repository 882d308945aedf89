"""A cruise on Dask distributed: an embedded `LocalCluster` of processes, or any running scheduler
(`tcp://host:8786`). Each segment (`batch.SegmentTask`) is one task; the worker stores its result atomically in
the output folder (only the path travels back to the client, which checks it is there) and a stored one is never
submitted again; a worker lost mid-segment has its task rerun elsewhere by
the scheduler (tasks are pure: same frames, same result). Once a sequence has all its segments, its tracking
(`batch.merge`: the merged observations tracked once) is one more task, so the dives of a cruise are tracked in
parallel while the other dives' frames are still being computed; it reads the stored segments, so the workers
must see the output folder (as they see the cruise folder) under the same path: the client refuses to go on
when a segment a worker stored is not there.

Dask is optional (the `cluster` extra): `bubblebox_core.errors.require_dask_distributed`.
"""
from __future__ import annotations

import dataclasses
import os
import time

from bubblebox_cal.reconstruction.batch import SegmentStore, SequenceJob, merge, run_segment
from bubblebox_core.errors import InputError, require_dask_distributed


@dataclasses.dataclass
class BatchStats:
    """What a run did: segments reused from the store, computed now, their frames; the cluster."""
    segments_total: int = 0
    segments_reused: int = 0
    segments_computed: int = 0
    frames_computed: int = 0
    workers: int = 0
    scheduler: str | None = None
    wall_s: float = 0.0


def run_segments(jobs: list[SequenceJob], store: SegmentStore, rig_world, *, scheduler: str | None = None,
                 n_workers: int | None = None, progress=None, sequence_done=None,
                 purpose: str = "reconstruct-batch", client=None, calibration=None) -> BatchStats:
    """Compute every segment of `jobs` not yet in `store` (on `client`'s cluster when given, else on the
    scheduler at `scheduler`, else on an embedded LocalCluster of `n_workers` processes), and track each
    sequence once it is complete. `progress(frames)` after each stored segment (and once for the reused ones);
    `sequence_done(job, result)` with each sequence's result (`batch.merge`), in the order they complete.
    With every segment stored already no cluster is started: the sequences are tracked here. `calibration`:
    the bundle's covariance for the error bars, passed to `batch.merge`."""
    t0 = time.monotonic()
    st = BatchStats(segments_total=sum(len(j.tasks) for j in jobs), scheduler=scheduler)
    pending = {}
    for j in jobs:
        todo = [t for t in j.tasks if not store.has(t)]
        st.segments_reused += len(j.tasks) - len(todo)
        if todo:
            pending[j.name] = todo
    if progress and st.segments_reused:
        progress(sum(len(t.frames) for j in jobs for t in j.tasks) - sum(len(t.frames) for ts in pending.values()
                                                                         for t in ts))
    if not pending:
        for j in jobs:
            if sequence_done:
                sequence_done(j, merge(j, store, rig_world, calibration))
        st.wall_s = time.monotonic() - t0
        return st
    distributed = require_dask_distributed(purpose)
    own = client is None
    cluster = None
    if own:
        client, cluster = _connect(distributed, scheduler, n_workers)
    try:
        st.workers = len(client.scheduler_info().get("workers", {}))
        order = {j.name: k for k, j in enumerate(jobs)}
        by_name = {j.name: j for j in jobs}
        segments, links = {}, {}
        ac = distributed.as_completed()

        def track(job):
            fut = client.submit(merge, job, store, rig_world, calibration,
                                key=f"bubblebox-track-{job.tasks[0].key}-{job.name}",
                                pure=False, priority=1 - order[job.name])
            links[fut] = job
            ac.add(fut)

        for j in jobs:
            if j.name not in pending:
                track(j)
        for name, tasks in pending.items():
            for t in tasks:
                fut = client.submit(run_segment, t, store, key=f"bubblebox-segment-{t.key}-{t.sequence}-{t.index}",
                                    pure=False, priority=-order[name])
                segments[fut] = t
                ac.add(fut)
        left = {name: len(ts) for name, ts in pending.items()}
        for fut in ac:
            result = fut.result()     # a task's own error (bad frame, wrong bundle) is raised here
            fut.release()
            if fut in links:
                job = links.pop(fut)
                if sequence_done:
                    sequence_done(job, result)
                continue
            t = segments.pop(fut)
            if not store.has(t):
                raise InputError(f"{store.path(t)}: a worker stored segment {t.name} there, but this machine does not "
                                 "see it; give an --out folder on a file system the workers share with this one")
            st.segments_computed += 1
            st.frames_computed += len(t.frames)
            if progress:
                progress(len(t.frames))
            left[t.sequence] -= 1
            if left[t.sequence] == 0:
                track(by_name[t.sequence])
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    st.wall_s = time.monotonic() - t0
    return st


def _connect(distributed, scheduler, n_workers):
    """(client, LocalCluster or None). The embedded cluster: `n_workers` processes (default: the cores) of one
    thread each, no dashboard."""
    if scheduler:
        try:
            return distributed.Client(scheduler), None   # waits distributed.comm.timeouts.connect (30 s)
        except OSError as e:
            raise InputError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({e}); start one "
                             "(`dask scheduler`) or leave --scheduler out for the embedded cluster") from None
    n = n_workers or len(os.sched_getaffinity(0)) or 1
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=40)
    return distributed.Client(cluster), cluster
