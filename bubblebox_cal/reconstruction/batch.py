"""A cruise in segments: the sequences of a cruise folder, each cut into segments of frames for the frame stage,
the store of finished segments (resume), and the task a cluster worker runs on one segment.

Why the seams are exact: the frame stage (`pipeline.frame_function`) is a function of one frame alone, so a
segment needs no overlap for its frames' observations to be exactly what one process computes. Tracking is not:
the tracker's state at a frame depends on every earlier frame (a track's median volume over its whole life, the
stream's rise-speed prior estimated over the whole sequence, fragments joined across the sequence), so no finite
overlap makes segment-wise tracking exact. The observations of all segments are therefore merged in frame order
and `pipeline.link_frames` tracks them once, with the tracker's own rules, whatever they are: the result is the
one-process `reconstruct`'s by construction (tests/cal/reconstruction/test_reconstruct_batch.py checks it).

No Dask here (`cluster.py` runs these tasks); numpy and the standard library.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
from pathlib import Path

import numpy as np

from bubblebox_cal.reconstruction import pipeline
from bubblebox_core import __version__
from bubblebox_core.atomic import atomic_write_bytes
from bubblebox_core.errors import InputError
from bubblebox_core.session import MANIFEST, open_session

SEGMENT_FORMAT = "bubblebox-batch-segment"
SEGMENT_VERSION = 1
STORE_DIR = ".segments"   # inside the output folder


def find_sequences(cruise_dir) -> tuple[list[Path], list[tuple[Path, str]]]:
    """The sequences of a cruise folder: its sub-folders holding a session manifest (sorted by name), and the
    sub-folders skipped with the reason (named to the user, never dropped silently)."""
    root = Path(cruise_dir)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder; give the cruise folder holding one session folder per sequence")
    if (root / MANIFEST).exists():
        raise InputError(f"{root}: this is one sequence (it holds {MANIFEST}); give the folder above it, or use "
                         "`bubblebox-cal reconstruct BUNDLE SEQUENCE`")
    found, skipped = [], []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if (d / MANIFEST).exists():
            found.append(d)
        else:
            skipped.append((d, f"no {MANIFEST}: not a session folder"))
    if not found:
        raise InputError(f"{root}: no sequence found (no sub-folder holds a {MANIFEST}); give the cruise folder "
                         "holding one session folder per dive or sequence")
    return found, skipped


def cut(frames: list, segment_frames: int) -> list[list]:
    """Consecutive, non-overlapping segments of at most `segment_frames` frames (the last may be shorter)."""
    if segment_frames < 1:
        raise InputError(f"--segment-frames {segment_frames}: give a number of frames >= 1")
    return [list(frames[i:i + segment_frames]) for i in range(0, len(frames), segment_frames)]


def run_key(rig_identity: str, plan: pipeline.FramePlan, session_root) -> str:
    """What a stored segment's observations depend on, hashed: the rig in its world frame (bundle and
    vertical), the pipeline options, the sequence's manifest and frame list, the preprocessing fitted on it,
    and the software version. A new bundle or option never reuses another run's segments."""
    opt = dataclasses.replace(plan.options, workers=1)
    manifest = (Path(session_root) / MANIFEST).read_bytes()
    h = hashlib.sha256()
    pre = plan.preprocessor.to_json() if plan.preprocessor is not None else None
    for part in (rig_identity.encode(), repr(opt).encode(), manifest, repr(plan.frames).encode(),
                 repr(plan.times).encode(), json.dumps(pre, sort_keys=True, default=repr).encode(),
                 repr(plan.rois).encode(), __version__.encode()):
        h.update(hashlib.sha256(part).digest())
    return h.hexdigest()[:20]


@dataclasses.dataclass
class SegmentTask:
    """One segment of one sequence: everything a worker needs (picklable)."""
    sequence: str           # the sequence folder's name
    index: int              # segment number in the sequence
    session_root: str       # path as the workers see it (a shared file system)
    frames: list
    rig: object             # the rig in the world frame (not cached: each worker process keeps its own cache)
    rig_token: str          # rig_identity's hash
    plan: pipeline.FramePlan
    key: str                # run_key

    @property
    def name(self) -> str:
        return f"{self.sequence}[{self.frames[0]}..{self.frames[-1]}]"


_RIGS: dict = {}       # rig_token -> CachedRig, per worker process (its ray cache serves every segment)
_SESSIONS: dict = {}   # session root -> Session


def run_segment(task: SegmentTask, store: "SegmentStore | None" = None):
    """[(frame, frame result)] of the segment's frames, in order (runs on a worker); with `store`, the worker
    stores them itself (atomically: on a cluster nothing but the file's path travels back) and returns the
    path."""
    import cv2

    cv2.setNumThreads(1)   # one core per worker process: no OpenCV thread pool competing with the others
    rig = _RIGS.get(task.rig_token)
    if rig is None:
        _RIGS.clear()
        rig = _RIGS[task.rig_token] = pipeline.cached_rig(task.rig)
    session = _SESSIONS.get(task.session_root)
    if session is None:
        if len(_SESSIONS) > 4:
            _SESSIONS.clear()
        session = _SESSIONS[task.session_root] = open_session(task.session_root)
    one = pipeline.frame_function(rig, session, task.plan)
    results = [(f, one(f)) for f in task.frames]
    return results if store is None else str(store.save(task, results))


class SegmentStore:
    """Finished segments on disk: `OUT/.segments/<run key>/<sequence>/<first>-<last>.pkl`, written atomically
    (temp + fsync + rename), so a file that exists is a whole segment; one written by another run (other bundle,
    options, software) is under another key and never read."""

    def __init__(self, out):
        self.root = Path(out) / STORE_DIR

    def path(self, task: SegmentTask) -> Path:
        return self.root / task.key / task.sequence / f"{task.frames[0]:09d}-{task.frames[-1]:09d}.pkl"

    def has(self, task: SegmentTask) -> bool:
        """The segment is stored (its file exists: written whole or not at all; the path holds the run key)."""
        return self.path(task).is_file()

    def load(self, task: SegmentTask):
        """The stored results, or None when the segment is not stored (or its file is not a segment of this
        task: then it is recomputed and replaced)."""
        p = self.path(task)
        try:
            doc = pickle.loads(p.read_bytes())
        except FileNotFoundError:
            return None
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError):
            return None
        if (not isinstance(doc, dict) or doc.get("format") != SEGMENT_FORMAT or doc.get("version") != SEGMENT_VERSION
                or doc.get("key") != task.key or doc.get("frames") != task.frames):
            return None
        return doc["results"]

    def save(self, task: SegmentTask, results) -> Path:
        if [f for f, _ in results] != task.frames:
            raise RuntimeError(f"segment {task.name}: the worker returned other frames than asked")
        doc = {"format": SEGMENT_FORMAT, "version": SEGMENT_VERSION, "key": task.key, "frames": task.frames,
               "sequence": task.sequence, "results": results}
        p = self.path(task)
        p.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_bytes(p, pickle.dumps(doc, protocol=pickle.HIGHEST_PROTOCOL))


@dataclasses.dataclass
class SequenceJob:
    """One sequence of the cruise: its plan (fitted on the client), its segments, and where it is written."""
    name: str
    session_root: Path
    plan: pipeline.FramePlan
    tasks: list

    @property
    def frames(self) -> int:
        return len(self.plan.frames)


def plan_sequence(root, rig_world, rig_identity: str, options, segment_frames: int) -> SequenceJob:
    """The sequence's frame plan (checks, frame times, preprocessing fitted once on the whole sequence) and its
    segments."""
    root = Path(root)
    session = open_session(root)
    plan = pipeline.plan_frames(rig_world, session, options)
    key = run_key(rig_identity, plan, root)
    token = hashlib.sha256(rig_identity.encode()).hexdigest()[:20]
    tasks = [SegmentTask(root.name, i, os.fspath(root.resolve()), seg, rig_world, token, plan, key)
             for i, seg in enumerate(cut(plan.frames, segment_frames))]
    return SequenceJob(root.name, root, plan, tasks)


def merge(job: SequenceJob, store: SegmentStore, rig_world, calibration=None) -> dict:
    """The sequence's result from its stored segments: observations in frame order, tracked once over the whole
    sequence (`pipeline.link_frames`), as `pipeline.reconstruct` returns it (without its per-frame
    "observations", which the output folder does not need: this also runs on a worker and travels back).
    `calibration`: the bundle's covariance in `rig_world`'s frame (`uncertainty.CalibrationCovariance`) for the
    error bars' calibration share, as `reconstruct_bundle` passes it (None: that share is reported missing)."""
    t_of = dict(zip(job.plan.frames, job.plan.times))
    per_frame = []
    for task in job.tasks:
        res = store.load(task)
        if res is None:
            raise pipeline.ReconstructionError(
                f"{store.path(task)}: segment {task.name} is missing or unreadable (damaged storage?); delete the "
                "file and rerun the same command: only that segment is computed again")
        per_frame += [(f, t_of[f], r) for f, r in res]
    result = pipeline.link_frames(pipeline.cached_rig(rig_world), job.plan, per_frame, calibration=calibration)
    result.pop("observations", None)
    return result


def rig_identity(bundle_sha256: str, world_from_rig, cams) -> str:
    """What the workers' rig is: the bundle (its checksum), the world frame it is used in, the cameras."""
    return json.dumps({"bundle_sha256": bundle_sha256, "cams": list(cams),
                       "world_from_rig": np.asarray(world_from_rig, float).tolist()}, sort_keys=True)
