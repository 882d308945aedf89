"""Correspondence files: per-image 2D pixels and 3D target points, for targets and tools other than ours.

```json
{
  "format": "bubblebox-correspondences", "version": 1,
  "cameras": {"cam0": "cam0.yaml", "cam1": {"lens": {...}, "housing": {...}}},
  "images": [
    {"camera": "cam0", "frame": 0, "pixels": [[u, v], ...], "points": [[x, y, z], ...]},
    {"camera": "cam1", "frame": 0, "pixels": [[u, v], ...], "points": [[x, y, z], ...],
     "image": "cam1/000000.png"}
  ]
}
```
`image` (optional): the image file the pixels come from; the findings (diagnostics) name it.
`points` are in the target's own frame, metres (a 3D target made of several boards at known relative positions
is one target); `pixels` in OpenCV's convention. Images of different cameras with the same `frame` were taken
at the same instant (the target did not move between them). A camera is a path (relative to this file) to a
camera file (any format `load_camera` reads: `*.camera.json`, calibmar, OpenCV, mrcal, OpenPTV `.ori`) or an
inline camera object: the starting values.

Instead of `images`, `"csv": "points.csv"` (relative to this file) gives the correspondences as a plain CSV with a
header row naming at least the columns `camera,frame,u,v,x,y,z` (any order; other columns such as `id` are
ignored; x, y, z in metres in the target frame, u, v in pixels): one row per observed point, rows of the same
camera and frame form one image.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.io.camera_files import load_camera
from bubblebox_core.errors import InputError
from bubblebox_core.jsonio import read_versioned_json

FORMAT = "bubblebox-correspondences"


class CorrespondenceError(InputError):
    """A correspondence file that cannot be used; the message names the file and the field."""


def load_correspondences(path) -> tuple[dict[str, Camera], list[View]]:
    path = Path(path)
    doc = read_versioned_json(path, FORMAT, 1, error=CorrespondenceError, what="correspondence file")
    cams_doc = doc.get("cameras")
    if not isinstance(cams_doc, dict) or not cams_doc:
        raise CorrespondenceError(f"{path}: field 'cameras' must map camera names to camera files or objects")
    cameras = {}
    for name, c in cams_doc.items():
        if not isinstance(c, (str, dict)):
            raise CorrespondenceError(f"{path}: cameras.{name} must be a camera file path or a camera object, "
                                      f"got {type(c).__name__}")
        try:
            if isinstance(c, str):
                cameras[name] = load_camera(path.parent / c)
            else:
                cameras[name] = Camera.from_dict(c, source=f"{path}: cameras.{name}")
        except CorrespondenceError:
            raise
        except Exception as e:  # noqa: BLE001 - re-raised with the file and field named
            raise CorrespondenceError(f"{path}: cameras.{name}: {e}") from None
    views = []
    if "csv" in doc:
        if not isinstance(doc["csv"], str):
            raise CorrespondenceError(f"{path}: field 'csv' must be a file name")
        return cameras, load_csv_views(path.parent / doc["csv"], cameras)
    images = doc.get("images")
    if not isinstance(images, list) or not images:
        raise CorrespondenceError(f"{path}: field 'images' must be a non-empty list (or 'csv' a CSV file)")
    for i, im in enumerate(images):
        where = f"{path}: images[{i}]"
        if not isinstance(im, dict):
            raise CorrespondenceError(f"{where} must be an object {{\"camera\", \"frame\", \"pixels\", "
                                      f"\"points\"}}, got {type(im).__name__}")
        for k in ("camera", "frame", "pixels", "points"):
            if k not in im:
                raise CorrespondenceError(f"{where}: missing field {k!r}")
        if not isinstance(im["camera"], str) or im["camera"] not in cameras:
            raise CorrespondenceError(f"{where}: camera {im['camera']!r} is not in 'cameras' ({list(cameras)})")
        try:
            px = np.asarray(im["pixels"], float).reshape(-1, 2)
            X = np.asarray(im["points"], float).reshape(-1, 3)
        except (TypeError, ValueError, OverflowError):
            raise CorrespondenceError(f"{where}: 'pixels' must be [[u, v], ...] and 'points' [[x, y, z], ...]") from None
        if len(px) != len(X):
            raise CorrespondenceError(f"{where}: {len(px)} pixels but {len(X)} points")
        if not (np.all(np.isfinite(px)) and np.all(np.isfinite(X))):
            raise CorrespondenceError(f"{where}: non-finite pixels or points")
        frame = im["frame"]
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise CorrespondenceError(f"{where}: field 'frame' must be an integer (images of different "
                                      f"cameras with the same frame were taken together), got {frame!r}")
        views.append(View(im["camera"], frame, X, px))
    return cameras, views


def correspondence_labels(path) -> dict:
    """{(camera, frame): "camera/frame (image file)"} for the images of a correspondence file that name their
    `image` (the labels of `outputs.write_outputs`); images without one are left out."""
    doc = read_versioned_json(Path(path), FORMAT, 1, error=CorrespondenceError, what="correspondence file")
    out = {}
    for im in doc.get("images") or []:
        if isinstance(im, dict) and isinstance(im.get("image"), str) and im["image"]:
            out[(im.get("camera"), im.get("frame"))] = f"{im.get('camera')}/{im.get('frame')} ({im['image']})"
    return out


CSV_COLUMNS = ("camera", "frame", "u", "v", "x", "y", "z")


def load_csv_views(path, cameras) -> list[View]:
    """Views from a plain CSV of 2D-3D correspondences (see the module docstring)."""
    import csv

    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise CorrespondenceError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise CorrespondenceError(f"{path}: not a text CSV file") from None
    if not rows:
        raise CorrespondenceError(f"{path}: empty; the first row names the columns {','.join(CSV_COLUMNS)}")
    head = [h.strip().lower() for h in rows[0]]
    missing = [c for c in CSV_COLUMNS if c not in head]
    if missing:
        raise CorrespondenceError(f"{path}: header row lacks columns {missing}; it needs {','.join(CSV_COLUMNS)}")
    col = {c: head.index(c) for c in CSV_COLUMNS}
    groups: dict[tuple[str, int], list] = {}
    for i, row in enumerate(rows[1:], start=2):
        if not any(x.strip() for x in row):
            continue
        try:
            cam = row[col["camera"]].strip()
            frame = int(row[col["frame"]])
            vals = [float(row[col[c]]) for c in ("u", "v", "x", "y", "z")]
        except (IndexError, ValueError):
            raise CorrespondenceError(f"{path}: line {i}: needs camera, an integer frame and numbers u,v,x,y,z") from None
        if not np.all(np.isfinite(vals)):
            raise CorrespondenceError(f"{path}: line {i}: non-finite value")
        if cam not in cameras:
            raise CorrespondenceError(f"{path}: line {i}: camera {cam!r} is not in 'cameras' ({list(cameras)})")
        groups.setdefault((cam, frame), []).append(vals)
    if not groups:
        raise CorrespondenceError(f"{path}: no correspondence rows")
    views = []
    for (cam, frame), vals in groups.items():
        a = np.asarray(vals)
        views.append(View(cam, frame, a[:, 2:5], a[:, 0:2]))
    return views


def correspondences_document(cameras: dict[str, Camera], views: list[View]) -> dict:
    return {"format": FORMAT, "version": 1,
            "cameras": {k: c.to_dict() for k, c in cameras.items()},
            "images": [{"camera": v.camera, "frame": v.frame, "pixels": v.pixels.tolist(),
                        "points": v.object_points.tolist()} for v in views]}
