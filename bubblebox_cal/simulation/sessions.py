"""The one writer of simulated sessions (virtual-tank board sessions, bubble sequences).

Images and their per-frame metadata go through `bubblebox_core.session.SessionWriter` (docs/session-format.md),
the ground truth into SESSION/ground_truth/ beside them: whole documents written atomically (`write_truth`),
line-per-frame files appended (`truth_lines`). The ground truth is complete before the manifest says
"complete"; an exception marks the session "aborted".
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path
from typing import Iterator, Sequence

from bubblebox_core.atomic import append_line_durable, atomic_write_json
from bubblebox_core.session import CameraInfo, SessionWriter

GROUND_TRUTH = "ground_truth"


def with_options(options, defaults_type, fields: dict):
    """`options` (or `defaults_type()`) with the keyword `fields` replaced; an unknown name raises TypeError
    naming it and the known ones."""
    known = {f.name for f in dataclasses.fields(defaults_type)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise TypeError(f"{defaults_type.__name__}: unknown option(s) {unknown}; known: {sorted(known)}")
    if options is None:
        return defaults_type(**fields)
    return dataclasses.replace(options, **fields) if fields else options


class SimulatedSession:
    """A simulated session being written to `out`: `cameras` (CameraInfo), `source` and `medium` for the
    manifest, `meta` (JSON-able) in it. `durable`: fsync every file (False: faster, for tests and demos)."""

    def __init__(self, out: str | Path, cameras: Sequence[CameraInfo], *, source: str, medium: str, meta: dict,
                 overwrite: bool = False, durable: bool = True):
        self.root = Path(out)
        self.durable = durable
        self.writer = SessionWriter(self.root, cameras, source=source, medium=medium, meta=meta,
                                    overwrite=overwrite, durable=durable)
        self.truth_dir = self.root / GROUND_TRUTH
        self.truth_dir.mkdir(exist_ok=True)

    def __enter__(self) -> "SimulatedSession":
        return self

    def __exit__(self, exc_type, exc, tb):
        return self.writer.__exit__(exc_type, exc, tb)

    def write_frame(self, camera: str, frame: int, image, **meta) -> Path:
        """One image (lossless PNG) and its metadata line (SI units), as `SessionWriter.write_frame`."""
        return self.writer.write_frame(camera, frame, image, **meta)

    def write_truth(self, name: str, doc, *, indent: int | None = 2) -> Path:
        """ground_truth/`name`: a JSON document, atomically."""
        return atomic_write_json(self.truth_dir / name, doc, durable=self.durable, indent=indent)

    @contextlib.contextmanager
    def truth_lines(self, name: str) -> Iterator:
        """ground_truth/`name` opened for appending; the context value appends one JSON record as a line."""
        with open(self.truth_dir / name, "a", encoding="utf-8") as f:
            yield lambda record: append_line_durable(f, json.dumps(record), durable=self.durable)
